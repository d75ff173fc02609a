"""Issue 16, "nothing lost": a request never destroys a store. Jobs write ``<out>.partial-<job>`` and
install it only on success; replacing needs ``replace: true``; a capture is never an out; failed and
cancelled jobs leave the earlier store as it was; a damaged capture fails with one line naming it."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from lightdome.models.jobs import PipelineParams
from lightdome.pipeline import sizing, stages
from lightdome.pipeline.settings import PipelineSettings
from lightdome.render.btfdata import StoreCache
from lightdome.stores.btf import BTFStore
from lightdome.stores.capture import CaptureStore
from lightdome.stores.damage import DamagedStore
from tests.conftest import REPO, wait_for
from tests.pipeline.conftest import SMALL, digest


@pytest.fixture
def data(synth_capture, inline_store, tmp_path):
    """A data folder as `lightdome up` lays it out: captures/cap.zarr, objects/good.zarr (finished),
    objects/scan.ply."""
    root = tmp_path / "data"
    (root / "captures").mkdir(parents=True)
    (root / "objects").mkdir()
    shutil.copytree(synth_capture["capture"], root / "captures" / "cap.zarr")
    shutil.copytree(inline_store, root / "objects" / "good.zarr")
    shutil.copy(synth_capture["scan"], root / "objects" / "scan.ply")
    return root


def _api(data, redis_url, key_prefix):
    from lightdome.pipeline.api import create_app

    settings = PipelineSettings(redis_url=redis_url, prefix=key_prefix, token="t", data_root=str(data),
                                objects_dir=str(data / "objects"), captures_dir=str(data / "captures"))
    return TestClient(create_app(settings)), {"Authorization": "Bearer t"}


def _clean(redis_url, key_prefix):
    import redis

    r = redis.Redis.from_url(redis_url)
    keys = list(r.scan_iter(f"{key_prefix}*"))
    if keys:
        r.delete(*keys)


def test_job_api_refuses_every_out_that_would_destroy_a_store(data, redis_url, key_prefix):
    client, auth = _api(data, redis_url, key_prefix)
    cap, good = data / "captures" / "cap.zarr", data / "objects" / "good.zarr"
    shutil.copytree(cap, data / "objects" / "other-capture.zarr")  # a capture that sits among the objects
    before = {p: digest(p) for p in (cap, good, data / "objects" / "other-capture.zarr")}
    body = {"capture": str(cap), "scan": str(data / "objects" / "scan.ply"), "params": SMALL}
    try:
        for out, code, words in (
                ("new.zarr", 400, "relative path"),
                (str(data.parent / "elsewhere.zarr"), 400, "outside the data root"),
                (str(data / "loose.zarr"), 400, "outside the objects folder"),
                (str(cap), 400, "captures folder"),
                (str(data / "captures" / "x.zarr"), 400, "captures folder"),
                (str(data / "objects" / "other-capture.zarr"), 400, "capture store"),
                (str(good / "inner.zarr"), 400, "inside the zarr store"),
                (str(good), 409, "replace"),
        ):
            for replace in ((False, True) if code == 400 else (False,)):
                r = client.post("/v1/jobs", json={**body, "out": out, "replace": replace}, headers=auth)
                assert r.status_code == code and words in r.json()["detail"], (out, replace, r.text)
        r = client.post("/v1/jobs", json={**body, "out": str(good), "replace": True}, headers=auth)
        assert r.status_code == 202, r.text  # no worker: it stays queued
        job = r.json()
        assert job["request"]["replace"] is True
        r = client.post("/v1/jobs", json={**body, "out": str(good), "replace": True}, headers=auth)
        assert r.status_code == 409 and job["id"] in r.json()["detail"]  # one job per object at a time
        assert client.post(f"/v1/jobs/{job['id']}/cancel", headers=auth).json()["state"] == "cancelled"
        assert {p: digest(p) for p in before} == before
        assert BTFStore.open(str(good)).attrs["status"] == "success"
        assert StoreCache(data / "objects").list_ids() == ["good", "other-capture"]
    finally:
        _clean(redis_url, key_prefix)


def test_a_job_without_a_scan_file_needs_a_capture_that_holds_a_scan(data, redis_url, key_prefix):
    """``scan`` null: the job takes the capture's own range scan; 400 where the capture holds none."""
    client, auth = _api(data, redis_url, key_prefix)
    cap = data / "captures" / "cap.zarr"
    body = {"capture": str(cap), "scan": None, "out": str(data / "objects" / "new.zarr")}
    try:
        for b in (body, {k: v for k, v in body.items() if k != "scan"}):  # null, or left out
            r = client.post("/v1/jobs", json=b, headers=auth)
            assert r.status_code == 400 and "holds no range scan" in r.json()["detail"], r.text
        CaptureStore.open(str(cap), mode="r+").write_scan((data / "objects" / "scan.ply").read_bytes())
        r = client.post("/v1/jobs", json={**body, "out": str(data / "objects" / "good.zarr")}, headers=auth)
        assert r.status_code == 409 and "replace" in r.json()["detail"]  # the same refusals as with a file
        r = client.post("/v1/jobs", json=body, headers=auth)  # no worker: it stays queued
        assert r.status_code == 202, r.text
        job = r.json()
        # the patch count is chosen from the capture's own scan, as from the same scan given as a file
        assert job["request"]["scan"] is None
        with_file = sizing.resolve({"capture": str(cap), "scan": str(data / "objects" / "scan.ply"),
                                    "params": PipelineParams().model_dump()})
        assert job["request"]["params"]["n_patches"] == with_file["params"]["n_patches"]
        assert client.post(f"/v1/jobs/{job['id']}/cancel", headers=auth).json()["state"] == "cancelled"
    finally:
        _clean(redis_url, key_prefix)



@pytest.mark.slow
def test_replacing_a_store_keeps_the_old_one_until_the_new_one_is_complete(data, workers, redis_url,
                                                                          key_prefix):
    client, auth = _api(data, redis_url, key_prefix)
    good = data / "objects" / "good.zarr"
    before = digest(good)
    body = {"capture": str(data / "captures" / "cap.zarr"), "scan": str(data / "objects" / "scan.ply"),
            "out": str(good), "replace": True, "params": {**SMALL, "fault_delay_s": 1.0}}
    workers(1)
    try:
        job = client.post("/v1/jobs", json=body, headers=auth).json()
        partial = Path(f"{good}.partial-{job['id']}")
        wait_for(lambda: client.get(f"/v1/jobs/{job['id']}").json()["blocks_done"] >= 1, 120, what="a block")
        assert digest(good) == before and partial.is_dir()  # the job writes beside the object
        assert StoreCache(data / "objects").list_ids() == ["good"]  # the partial store is no object
        assert client.post(f"/v1/jobs/{job['id']}/cancel", headers=auth).status_code == 200
        assert BTFStore.open(str(partial)).attrs["status"] == "cancelled"
        assert digest(good) == before and BTFStore.open(str(good)).attrs["status"] == "success"
        # the retry goes on in the same partial store and installs it when it succeeds
        assert client.post(f"/v1/jobs/{job['id']}/retry", headers=auth).status_code == 202
        wait_for(lambda: client.get(f"/v1/jobs/{job['id']}").json()["state"] in ("succeeded", "failed"), 240,
                 what="the retried job")
        st = client.get(f"/v1/jobs/{job['id']}").json()
        assert st["state"] == "succeeded", st["error"]
        new = BTFStore.open(str(good))
        assert new.attrs["status"] == "success" and new.provenance["job"] == job["id"]
        assert sorted(p.name for p in good.parent.iterdir()) == ["good.zarr", "scan.ply"]
    finally:
        _clean(redis_url, key_prefix)


def _truncate(chunk: Path) -> None:
    chunk.write_bytes(chunk.read_bytes()[:20])


def test_a_damaged_capture_fails_naming_array_and_chunk_and_leaves_no_running_store(data):
    cap = data / "captures" / "cap.zarr"
    _truncate(cap / "images" / "c" / "2" / "0" / "0" / "0")
    out = data / "objects" / "fresh.zarr"
    spec = stages.with_work_path({"capture": str(cap), "scan": str(data / "objects" / "scan.ply"),
                                  "out": str(out), "params": {**stages_params(), **SMALL}}, "t1")
    with pytest.raises(DamagedStore, match=r"array 'images' chunk \(2, 0, 0, 0\)"):
        stages.run_inline(spec)
    assert not out.exists()
    assert BTFStore.open(spec["work"]).attrs["status"] == "failed"
    # the command line: one line, non-zero, nothing left running
    env = {**os.environ, "PYTHONPATH": str(REPO / "services")}
    good = data / "objects" / "good.zarr"
    before = digest(good)
    p = subprocess.run([sys.executable, "-m", "lightdome", "process", str(cap), "--out", str(good),
                        "--eager", "--n-patches", "48"], capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 2 and "--replace" in p.stderr  # an existing store needs --replace
    p = subprocess.run([sys.executable, "-m", "lightdome", "process", str(cap), "--out", str(good), "--replace",
                        "--scan", str(data / "objects" / "scan.ply"), "--eager", "--params", '{"n_patches": 48, "block_size": 12, "voxel_resolution": 48}'],
                       capture_output=True, text=True, env=env, timeout=300)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr
    assert len(lines) == 1 and "'images' chunk (2, 0, 0, 0)" in lines[0] and "cap.zarr" in lines[0], p.stderr
    assert digest(good) == before
    leftovers = [q for q in good.parent.iterdir() if ".partial-" in q.name]
    assert leftovers and all(BTFStore.open(str(q)).attrs["status"] == "failed" for q in leftovers)
    assert not [q for q in data.rglob("zarr.json")
                if (json.loads(q.read_text()).get("attributes") or {}).get("status") == "running"]
    # a missing array is named, not a bare KeyError
    shutil.rmtree(cap / "written")
    p = subprocess.run([sys.executable, "-m", "lightdome", "process", str(cap), "--out", str(out),
                        "--scan", str(data / "objects" / "scan.ply"), "--eager", "--n-patches", "48"],
                       capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 1 and "array 'written' is missing" in p.stderr and "Traceback" not in p.stderr, p.stderr


def stages_params() -> dict:
    from lightdome.models.jobs import PipelineParams

    return PipelineParams().model_dump()


def test_of_jobs_racing_for_one_object_exactly_one_is_accepted(data, redis_url, key_prefix):
    """Six submissions for the same new object at the same moment (and six retries of two cancelled jobs):
    the check that no job writes the object and the job's record are one step, so exactly one wins."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    client, auth = _api(data, redis_url, key_prefix)
    body = {"capture": str(data / "captures" / "cap.zarr"), "scan": str(data / "objects" / "scan.ply"),
            "out": str(data / "objects" / "new.zarr"), "params": SMALL}
    n = 6
    start = threading.Barrier(n)

    def post(path, json=None):
        start.wait()
        return client.post(path, json=json, headers=auth)

    try:
        with ThreadPoolExecutor(n) as pool:
            answers = list(pool.map(lambda _: post("/v1/jobs", body), range(n)))
        codes = sorted(r.status_code for r in answers)
        assert codes == [202] + [409] * (n - 1), [r.text for r in answers]
        winner = next(r.json() for r in answers if r.status_code == 202)
        assert all(winner["id"] in r.json()["detail"] for r in answers if r.status_code == 409)
        assert [j["id"] for j in client.get("/v1/jobs").json()["jobs"]] == [winner["id"]]

        # a second job for the object once the first is cancelled; then both are retried at once
        assert client.post(f"/v1/jobs/{winner['id']}/cancel", headers=auth).status_code == 200
        second = client.post("/v1/jobs", json=body, headers=auth).json()
        assert client.post(f"/v1/jobs/{second['id']}/cancel", headers=auth).status_code == 200
        with ThreadPoolExecutor(n) as pool:
            answers = list(pool.map(lambda i: post(f"/v1/jobs/{(winner, second)[i % 2]['id']}/retry"),
                                    range(n)))
        assert sorted(r.status_code for r in answers) == [202] + [409] * (n - 1), [r.text for r in answers]
        states = sorted(j["state"] for j in client.get("/v1/jobs").json()["jobs"])
        assert states == ["cancelled", "queued"]
    finally:
        _clean(redis_url, key_prefix)


def test_a_store_out_of_reach_is_neither_damaged_nor_bad_input(monkeypatch):
    """An object store that cannot be reached for now (a worker cut off from S3) raises its own error, which
    the tasks retry, where a codec error is still a damaged store that fails the job with its chunk."""
    from botocore.exceptions import EndpointConnectionError

    from lightdome.pipeline import tasks
    from lightdome.stores import damage
    from lightdome.stores.capture import CaptureStore

    away = EndpointConnectionError(endpoint_url="http://s3.lab:9000/b/c.zarr/zarr.json")

    class Array:
        shape, chunks = (2,), (1,)

        def __init__(self, exc):
            self.exc = exc

        def __getitem__(self, sel):
            raise self.exc
    with pytest.raises(EndpointConnectionError):
        damage.read({"images": Array(away)}, "images", "s3://b/c.zarr")
    with pytest.raises(DamagedStore, match="chunk"):
        damage.read({"images": Array(RuntimeError("Zstd decompression error"))}, "images", "s3://b/c.zarr")

    def unreachable(cls, url, mode="r+"):
        raise away
    monkeypatch.setattr(CaptureStore, "open", classmethod(unreachable))
    with pytest.raises(EndpointConnectionError):
        stages.open_capture("s3://b/c.zarr")
    assert isinstance(away, tasks.TRANSIENT)


def test_a_block_that_lost_its_message_never_writes_over_fill(synth_capture, tmp_path):
    """A block task whose worker was cut off from Redis while it computed (its message went to another
    worker, whose copy finished, and fill ran) must not write its block over what fill wrote: it looks again
    just before writing, in the store and on the board."""
    import numpy as np

    from lightdome.models.jobs import JobRequest, PipelineParams
    from lightdome.pipeline import sizing
    from tests.pipeline.conftest import store_arrays

    out = str(tmp_path / "obj.zarr")
    # a tight PCA tolerance gives every patch eigen-textures, so fill has samples to fill from neighbours
    spec = JobRequest(capture=synth_capture["capture"], scan=synth_capture["scan"], out=out,
                      params=PipelineParams(**SMALL, pack=False, pca_tolerance=1e-4)).model_dump()
    ctx = stages.StageContext.of(sizing.resolve(spec))
    for fn in stages.SEQUENTIAL.values():
        fn(ctx)
    nb = int(stages.open_out(ctx).attrs["n_blocks"])
    for b in range(nb):
        assert not stages.run_block(ctx, b).get("skipped")
    stages.fill(ctx)
    after_fill = store_arrays(out)
    assert after_fill["samples/filled"].any(), "fill filled nothing: this test would not see it undone"

    # the stale copy: its first look (before computing) found the block not yet done
    late = stages.run_block(ctx, 0)
    assert late == {"block": 0, "patches": 0, "skipped": True, "reason": stages.BLOCK_ALREADY_WRITTEN}
    # the board's word decides when the store has no record of the block (a retry reset it, say)
    stages.open_out(ctx).group["blocks/done"][0] = False
    moved_on = stages.run_block(ctx, 0, may_write=lambda: False)
    assert moved_on["skipped"] and moved_on["reason"] == stages.BLOCK_JOB_MOVED_ON
    now = store_arrays(out)
    for name, value in after_fill.items():
        if name != "blocks/done":
            np.testing.assert_array_equal(now[name], value, err_msg=name)


def test_a_late_block_never_moves_the_board_back(redis_url, key_prefix):
    from lightdome.pipeline.board import open_board
    from lightdome.pipeline.tasks import _may_write_block

    board = open_board(redis_url, key_prefix)
    try:
        board.create("j1", {"out": "/x.zarr"}, 2)
        spec = {"attempt": board.get("j1").get("attempt", 1)}
        board.stage_started("j1", "blocks")
        assert _may_write_block(board.get("j1"), spec)
        board.block_done("j1", 0)
        board.block_done("j1", 1)
        board.stage_started("j1", "fill")
        board.block_done("j1", 1)  # a late duplicate's report
        rec = board.get("j1")
        assert rec["stage"] == "fill" and rec["blocks_done"] == 2
        assert not _may_write_block(rec, spec)
        assert not _may_write_block(rec, {"attempt": spec["attempt"] + 1})
        assert not _may_write_block(None, spec)
    finally:
        _clean(redis_url, key_prefix)
