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
