"""The quality report sizes a store through fsspec: a store on S3 (moto's server) reports the same bytes and
compression ratio as the same store on disk (``os.walk`` gave ``None`` there)."""

from __future__ import annotations

import os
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


def test_a_scan_on_s3_loads_with_its_truth_through_the_worker_s3_endpoint(synth_capture, s3_endpoint, monkeypatch):
    """``--s3-endpoint`` (``use_s3_endpoint``) points s3:// URLs at the server, and a job's scan may be such a
    URL: the mesh and the truth JSON beside it read as from disk (Open3D reads only files)."""
    import fsspec
    import numpy as np
    import s3fs

    from lightdome.pipeline.cli import use_s3_endpoint
    from lightdome.pipeline.stages.truth import scan_truth

    monkeypatch.setitem(fsspec.config.conf, "s3", {})
    monkeypatch.setenv("FSSPEC_S3_ENDPOINT_URL", "restored-after-the-test")
    for var, value in (("AWS_ACCESS_KEY_ID", "test"), ("AWS_SECRET_ACCESS_KEY", "test"),
                       ("AWS_DEFAULT_REGION", "us-east-1")):
        monkeypatch.setenv(var, value)
    use_s3_endpoint(s3_endpoint)
    assert fsspec.config.conf["s3"] == {"endpoint_url": s3_endpoint}
    assert os.environ["FSSPEC_S3_ENDPOINT_URL"] == s3_endpoint  # for the processes a worker starts
    fs = s3fs.S3FileSystem(endpoint_url=s3_endpoint)
    fs.mkdir("ldscan")
    fs.put(synth_capture["scan"], "ldscan/scan.ply")
    fs.put(synth_capture["truth"], "ldscan/scan.truth.json")
    local, remote = stages.load_scan(synth_capture["scan"]), stages.load_scan("s3://ldscan/scan.ply")
    np.testing.assert_array_equal(np.asarray(remote.vertices), np.asarray(local.vertices))
    np.testing.assert_array_equal(np.asarray(remote.triangles), np.asarray(local.triangles))
    t_local, t_remote = scan_truth(synth_capture["scan"]), scan_truth("s3://ldscan/scan.ply")
    np.testing.assert_array_equal(t_remote["T"], t_local["T"])
    assert t_remote["path"] == "s3://ldscan/scan.truth.json"
    with pytest.raises(stages.JobInputError, match="does not exist"):
        stages.load_scan("s3://ldscan/missing.ply")
