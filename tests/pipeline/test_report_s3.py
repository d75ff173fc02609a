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


def _tree(fs, root: str) -> dict[str, bytes]:
    return {f[len(root):]: fs.cat_file(f) for f in fs.find(root)}


def test_a_job_installs_its_store_on_s3_only_when_complete_and_replaces_only_when_asked(
        inline_store, synth_capture, s3_endpoint, monkeypatch, redis_url, key_prefix):
    """Object storage has no rename: a job writes ``<out>.partial-<job>`` there too and its install copies
    the finished store to ``out`` (``zarr.json`` last); an existing store is replaced only with
    ``replace: true``, and the job API refuses an S3 out that holds a store or a capture, as on disk."""
    import fsspec
    import s3fs
    from fastapi.testclient import TestClient

    from lightdome.pipeline.api import create_app
    from lightdome.pipeline.settings import PipelineSettings

    opts = {"key": "test", "secret": "test", "client_kwargs": {"endpoint_url": s3_endpoint}}
    monkeypatch.setitem(fsspec.config.conf, "s3", opts)
    fs = s3fs.S3FileSystem(**opts)
    fs.mkdir("ldinstall")
    spec = {"capture": "s3://ldinstall/cap.zarr", "scan": "s3://ldinstall/scan.ply",
            "out": "s3://ldinstall/obj.zarr", "params": {}}
    first = stages.with_work_path(spec, "job1")
    assert first["work"] == "s3://ldinstall/obj.zarr.partial-job1"
    fs.put(inline_store, "ldinstall/obj.zarr.partial-job1", recursive=True)
    expected = _tree(fs, "ldinstall/obj.zarr.partial-job1")
    assert stages.install(first) == spec["out"]
    assert _tree(fs, "ldinstall/obj.zarr") == expected
    assert not fs.exists("ldinstall/obj.zarr.partial-job1")

    # a second store for the same object: kept beside it unless the job asked to replace
    second = stages.with_work_path(spec, "job2")
    fs.put(inline_store, "ldinstall/obj.zarr.partial-job2", recursive=True)
    fs.pipe_file("ldinstall/obj.zarr.partial-job2/marker", b"the second store")
    with pytest.raises(stages.JobInputError, match="replace"):
        stages.install(second)
    assert _tree(fs, "ldinstall/obj.zarr") == expected and fs.exists("ldinstall/obj.zarr.partial-job2/marker")
    stages.install({**second, "replace": True})
    assert fs.cat_file("ldinstall/obj.zarr/marker") == b"the second store"
    assert not fs.exists("ldinstall/obj.zarr.partial-job2")

    # the job API: 409 for an S3 out that holds a store, 400 for one that holds a capture
    fs.put(synth_capture["capture"], "ldinstall/cap.zarr", recursive=True)
    fs.put(synth_capture["scan"], "ldinstall/scan.ply")
    client = TestClient(create_app(PipelineSettings(redis_url=redis_url, prefix=key_prefix, token="t")))
    auth = {"Authorization": "Bearer t"}
    r = client.post("/v1/jobs", json={**spec, "params": {"n_patches": 8}}, headers=auth)
    assert r.status_code == 409 and "replace" in r.json()["detail"], r.text
    r = client.post("/v1/jobs", json={**spec, "out": "s3://ldinstall/cap.zarr", "replace": True}, headers=auth)
    assert r.status_code == 400 and "capture store" in r.json()["detail"], r.text

    # the scan is read from S3 too, and `lightdome process` refuses the same outs before any work
    import typer

    from lightdome.pipeline.cli import _check_out

    assert len(stages.load_scan("s3://ldinstall/scan.ply").triangles) > 0
    with pytest.raises(stages.JobInputError, match="does not exist"):
        stages.load_scan("s3://ldinstall/missing.ply")
    for out, replace in (("s3://ldinstall/obj.zarr", False), ("s3://ldinstall/cap.zarr", True)):
        with pytest.raises(typer.Exit):
            _check_out(spec["capture"], out, replace)
    _check_out(spec["capture"], "s3://ldinstall/obj.zarr", True)
    _check_out(spec["capture"], "s3://ldinstall/new.zarr", False)
