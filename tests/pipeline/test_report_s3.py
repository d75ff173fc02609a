"""The quality report sizes a store through fsspec: a store on S3 (moto's server) reports the same bytes and
compression ratio as the same store on disk (``os.walk`` gave ``None`` there)."""

from __future__ import annotations

import shutil
import subprocess
import sys

import httpx
import pytest

from lightdome.pipeline import stages
from lightdome.stores.btf import BTFStore
from tests.conftest import stop_process, wait_for
from tests.web.conftest import free_port


@pytest.fixture(scope="module")
def s3_endpoint():
    pytest.importorskip("moto")
    pytest.importorskip("s3fs")
    exe = shutil.which("moto_server", path=str(sys.executable.rsplit("/", 1)[0])) or "moto_server"
    port = free_port()
    proc = subprocess.Popen([exe, "-H", "127.0.0.1", "-p", str(port)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_for(lambda: httpx.get(url, timeout=1).status_code < 500, 60, what="moto S3 server")
        yield url
    finally:
        stop_process(proc)


def test_report_sizes_a_store_on_s3_like_on_disk(inline_store, s3_endpoint, monkeypatch):
    import fsspec
    import s3fs

    opts = {"key": "test", "secret": "test", "client_kwargs": {"endpoint_url": s3_endpoint}}
    monkeypatch.setitem(fsspec.config.conf, "s3", opts)  # what FSSPEC_S3_* variables give a service
    fs = s3fs.S3FileSystem(**opts)
    fs.mkdir("ldreport")
    fs.put(inline_store, "ldreport/btf.zarr", recursive=True)
    local = stages.quality_report(BTFStore.open(inline_store))
    remote = stages.quality_report(BTFStore.open("s3://ldreport/btf.zarr"))
    assert local["store_data_bytes"] > 0 and local["compression_ratio"] is not None
    assert remote["store_data_bytes"] == local["store_data_bytes"]
    assert remote["compression_ratio"] == local["compression_ratio"]
