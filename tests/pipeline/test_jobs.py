"""Jobs on real Redis with real ``lightdome worker`` subprocesses: end to end, a worker's main process
SIGKILLed mid-chord, lease renewal, bad input, and the job API."""

from __future__ import annotations

import os
import shutil
import signal
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import zarr
from fastapi.testclient import TestClient

from lightdome.models.jobs import JobRequest, PipelineParams
from lightdome.pipeline import stages
from lightdome.pipeline.board import open_board
from lightdome.pipeline.settings import PipelineSettings
from tests.conftest import wait_for
from tests.pipeline.conftest import SMALL, assert_same_arrays, digest


def _spec(cap: dict, out: Path, **params) -> dict:
    return JobRequest(capture=cap["capture"], scan=cap["scan"], out=str(out),
                      params=PipelineParams(**{**SMALL, **params})).model_dump()


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def _blocks_reported(board, job: str) -> Counter:
    return Counter(e["block"] for e in board.events(job) if e["kind"] == "block")


@pytest.mark.slow
def test_worker_main_process_killed_mid_chord_job_finishes_and_equals_an_unkilled_run(
        synth_capture, workers, redis_url, key_prefix, tmp_path):
    from lightdome.pipeline.tasks import make_celery, submit

    settings = PipelineSettings(redis_url=redis_url, prefix=key_prefix)
    app = make_celery(settings)
    board = open_board(settings.board_url, key_prefix)
    before = digest(synth_capture["capture"])
    (w0,) = workers(1)
    killed = submit(app, board, _spec(synth_capture, tmp_path / "killed.zarr", fault_delay_s=1.0))
    wait_for(lambda: board.get(killed)["blocks_done"] >= 1, 120, what="the first block of the chord")
    os.kill(w0.proc.pid, signal.SIGKILL)  # the main process only, as an OOM killer would
    w0.proc.wait(10)
    assert board.get(killed)["blocks_done"] < board.get(killed)["n_blocks"]
    # its pool child must not go on beside the redelivered copy (Celery sets PDEATHSIG)
    wait_for(lambda: not _group_alive(w0.proc.pid), 30, what="the pool child to die with its parent")
    # The survivors' visibility timeout (4 s) is shorter than each block of the plain job (5 s): their
    # renewed leases must keep those tasks from being redelivered while they run, and the dead worker's
    # task still comes back (4 s after its last renewal).
    workers(2, visibility_timeout=4)
    plain = submit(app, board, _spec(synth_capture, tmp_path / "plain.zarr", fault_delay_s=5.0))
    for job in (killed, plain):
        wait_for(lambda j=job: board.get(j)["state"] in ("succeeded", "failed"), 180, what=f"job {job}")
        assert board.get(job)["state"] == "succeeded", board.get(job)["error"]
    assert_same_arrays(str(tmp_path / "killed.zarr"), str(tmp_path / "plain.zarr"))
    assert digest(synth_capture["capture"]) == before  # the capture is only read
    kinds = {e["kind"] for e in board.events(killed)}
    assert {"state", "stage", "block"} <= kinds
    n = board.get(plain)["n_blocks"]
    assert _blocks_reported(board, plain) == Counter(range(n)), "a live worker's block was redelivered"
    assert not [e for e in board.events(plain) if "redelivered" in e["message"]]


def test_a_lease_renews_only_messages_still_unacknowledged(redis_url, key_prefix):
    import redis

    from lightdome.pipeline.leases import UNACKED_INDEX, LeaseKeeper

    r = redis.Redis.from_url(redis_url)
    index = f"{key_prefix}:{UNACKED_INDEX}"
    r.zadd(index, {"held": 1.0, "other": 1.0})
    keeper = LeaseKeeper(redis_url, f"{key_prefix}:", interval=1)
    try:
        keeper.hold("held")
        keeper.hold("acked")  # acknowledged before the first renewal: kombu removed it from the index
        keeper.renew()
        assert r.zscore(index, "held") > 1.0 and r.zscore(index, "other") == 1.0
        assert r.zscore(index, "acked") is None, "a renewal re-added an acknowledged message"
        assert keeper.held() == {"held"}
    finally:
        keeper.stop()
        r.delete(index)


def test_bad_input_fails_with_a_clear_reason_and_leaves_the_capture(synth_capture, tmp_path):
    cap = tmp_path / "cap.zarr"
    shutil.copytree(synth_capture["capture"], cap)
    scan = synth_capture["scan"]
    before = digest(str(cap))
    # a scan that is not a mesh, and an empty one
    notmesh = tmp_path / "notmesh.ply"
    notmesh.write_text("this is not a PLY file\n")
    empty = tmp_path / "empty.ply"
    empty.write_text("ply\nformat ascii 1.0\nelement vertex 0\nelement face 0\nproperty list uchar int "
                     "vertex_indices\nend_header\n")
    for bad in (notmesh, empty, tmp_path / "missing.ply"):
        with pytest.raises(stages.JobInputError, match="scan"):
            stages.prepare({"capture": str(cap), "scan": str(bad), "out": str(tmp_path / "o.zarr"),
                            "params": PipelineParams().model_dump()})
    # no scan file, and a capture that holds no scan of its own
    with pytest.raises(stages.JobInputError, match="holds no range scan"):
        stages.prepare({"capture": str(cap), "scan": None, "out": str(tmp_path / "o.zarr"),
                        "params": PipelineParams().model_dump()})
    # a scan of another scene
    other = tmp_path / "other.ply"
    shutil.copy(scan, other)
    (tmp_path / "other.truth.json").write_text('{"object_from_scan": [[1,0,0,0],[0,1,0,0],[0,0,1,0],'
                                               '[0,0,0,1]], "scene": "dog"}')
    with pytest.raises(stages.JobInputError, match="scene"):
        stages.prepare({"capture": str(cap), "scan": str(other), "out": str(tmp_path / "o.zarr"),
                        "params": PipelineParams().model_dump()})
    assert digest(str(cap)) == before
    # a capture with missing frames
    g = zarr.open_group(str(cap), mode="r+")
    g["written"][3] = False
    with pytest.raises(stages.JobInputError, match="missing frame"):
        stages.prepare({"capture": str(cap), "scan": scan, "out": str(tmp_path / "o.zarr"),
                        "params": PipelineParams().model_dump()})


def test_a_job_without_a_scan_file_takes_the_captures_own_scan_and_its_truth(synth_capture, packed_store,
                                                                             tmp_path):
    """``scan`` null: the range scan the session took (the capture's ``scan_ply``) and its truth (the
    capture's attribute ``scan_truth``) give the store the same scan given as a file with its sidecar does
    (``packed_store``: the same capture, without the scan array, and the same params)."""
    import json

    from lightdome.stores.btf import BTFStore
    from lightdome.stores.capture import CaptureStore

    cap = tmp_path / "cap.zarr"
    shutil.copytree(synth_capture["capture"], cap)
    scan = Path(synth_capture["scan"]).read_bytes()
    truth = json.loads(Path(synth_capture["truth"]).read_text())
    CaptureStore.open(str(cap), mode="r+").write_scan(scan, truth)
    assert CaptureStore.open(str(cap)).attrs["scan_truth"] == truth
    own, given = tmp_path / "own.zarr", packed_store
    stages.run_inline(JobRequest(capture=str(cap), scan=None, out=str(own),
                                 params=PipelineParams(**SMALL)).model_dump())
    assert_same_arrays(str(own), str(given))
    a, b = BTFStore.open(str(own)).quality["alignment"], BTFStore.open(str(given)).quality["alignment"]
    for key in ("rotation_error_deg", "translation_error_mm", "surface_rms_mm"):  # scored against the truth
        assert a[key] == pytest.approx(b[key]), key
    assert a["rotation_error_deg"] < 5.0
    assert BTFStore.open(str(own)).attrs["provenance"]["scan"] is None  # the capture's own


def test_job_api_submit_status_cancel_retry_and_events(synth_capture, redis_url, key_prefix, tmp_path):
    import redis

    settings = PipelineSettings(redis_url=redis_url, prefix=key_prefix, token="s3cret")
    from lightdome.pipeline.api import create_app

    client = TestClient(create_app(settings))
    auth = {"Authorization": "Bearer s3cret"}
    body = {"capture": synth_capture["capture"], "scan": synth_capture["scan"], "out": str(tmp_path / "o.zarr")}
    try:
        assert client.get("/healthz").json()["ok"] is True
        assert client.post("/v1/jobs", json=body).status_code == 401
        r = client.post("/v1/jobs", json={**body, "params": {"patch_size": 1}}, headers=auth)
        assert r.status_code == 422 and "patch_size" in r.text
        r = client.post("/v1/jobs", json={**body, "capture": str(tmp_path / "nope.zarr")}, headers=auth)
        assert r.status_code == 400 and "not a zarr store" in r.json()["detail"]
        r = client.post("/v1/jobs", json=body, headers=auth)  # no worker: it stays queued
        assert r.status_code == 202, r.text
        job = r.json()
        # no n_patches: chosen from the capture's camera and the scan's area before the job is queued
        n = job["request"]["params"]["n_patches"]
        assert n == expected_patch_count(synth_capture) and job["state"] == "queued"
        assert job["n_blocks"] == -(-n // 32)  # ceil(n_patches / block_size 32, the default)
        assert client.get(f"/v1/jobs/{job['id']}").json()["id"] == job["id"]
        assert [j["id"] for j in client.get("/v1/jobs").json()["jobs"]] == [job["id"]]
        assert client.get("/v1/jobs/unknown").status_code == 404
        assert client.post(f"/v1/jobs/{job['id']}/retry", headers=auth).status_code == 409
        assert client.post(f"/v1/jobs/{job['id']}/cancel").status_code == 401
        r = client.post(f"/v1/jobs/{job['id']}/cancel", headers=auth)
        assert r.json()["state"] == "cancelled"
        with client.stream("GET", f"/v1/jobs/{job['id']}/events") as s:
            text = "".join(s.iter_text())
        assert "event: state" in text and "cancelled" in text
        r = client.post(f"/v1/jobs/{job['id']}/retry", headers=auth)
        assert r.status_code == 202 and r.json()["state"] == "queued" and r.json()["attempt"] == 2
    finally:
        r = redis.Redis.from_url(redis_url)
        keys = list(r.scan_iter(f"{key_prefix}*"))
        if keys:
            r.delete(*keys)


def test_a_stage_redelivered_after_the_job_moved_on_is_skipped_and_stops_its_chain(synth_capture, redis_url,
                                                                                   key_prefix, tmp_path):
    # A worker that dies between finishing a stage and its late ack gets the stage redelivered while the
    # job is already further on: rerunning prepare would recreate the store under the running stages.
    from lightdome.pipeline.tasks import make_celery

    settings = PipelineSettings(redis_url=redis_url, prefix=key_prefix)
    app = make_celery(settings)
    board = open_board(settings.board_url, key_prefix)
    spec = _spec(synth_capture, tmp_path / "moved-on.zarr")
    board.create("job-moved-on", spec, stages.n_blocks_of(spec["params"]))
    board.stage_started("job-moved-on", "carve")
    task = app.tasks["lightdome.pipeline.stage"]
    res = task.apply(args=(spec, "job-moved-on", settings.board_url, key_prefix, "prepare"))
    assert res.get() == {"stage": "prepare", "skipped": True}
    assert not (tmp_path / "moved-on.zarr").exists()
    assert board.get("job-moved-on")["stage"] == "carve"
    # the same stage for a job that has not reached it yet does run
    board.create("job-fresh", spec, stages.n_blocks_of(spec["params"]))
    res = task.apply(args=(spec, "job-fresh", settings.board_url, key_prefix, "prepare"))
    assert res.get()["seconds"] >= 0 and (tmp_path / "moved-on.zarr").is_dir()


def expected_patch_count(cap: dict) -> int:
    """The documented rule: surface area · 2 / (S · pixel width on the object)², S = 14."""
    import open3d as o3d

    from lightdome.core.camera import PinholeCamera
    from lightdome.stores.capture import CaptureStore

    cam = PinholeCamera.from_dict(CaptureStore.open(cap["capture"], mode="r").attrs["camera"])
    mesh = o3d.io.read_triangle_mesh(cap["scan"])
    pixel_mm = float(np.linalg.norm(cam.position)) / cam.fx
    return round(mesh.get_surface_area() * 2 / (14 * pixel_mm) ** 2)


def test_patch_count_follows_the_capture_resolution():
    """Twice the resolution, four times the texels: the patch count scales with the pixels on the object."""
    from lightdome.core.camera import PinholeCamera
    from lightdome.pipeline.sizing import auto_patch_count

    small = PinholeCamera.dome(600.0, 320, 240, 20.0).to_dict()
    large = PinholeCamera.dome(600.0, 640, 480, 20.0).to_dict()
    n_small, n_large = auto_patch_count(small, 34_300.0, 14), auto_patch_count(large, 34_300.0, 14)
    assert n_large == 1801 and abs(n_large / n_small - 4) < 0.01  # the simulated can at 640×480: 1,801
    assert auto_patch_count(large, 1.0, 14) == 16  # never fewer than 16 patches


def test_blocks_shrink_with_the_frames_so_a_block_s_observations_stay_bounded(synth_capture):
    """Up to about 1,100 frames of 14² patches a block holds 32 patches; beyond, fewer, so that its
    observations of every frame (what the per-patch PCA needs at once) stay within the budget."""
    from lightdome.models.jobs import PipelineParams
    from lightdome.pipeline import sizing

    assert sizing.auto_block_size(72, 14) == sizing.auto_block_size(1080, 14) == 32
    for frames in (2016, 5000, 22801):
        b = sizing.auto_block_size(frames, 14)
        assert 1 <= b < 32
        assert b * frames * 14 ** 2 * sizing.BLOCK_BYTES_PER_OBSERVATION <= sizing.BLOCK_MEMORY_BYTES
        assert (b + 1) * frames * 14 ** 2 * sizing.BLOCK_BYTES_PER_OBSERVATION > sizing.BLOCK_MEMORY_BYTES
    assert sizing.auto_block_size(10 ** 7, 14) == 1  # never none
    # a job that names neither gets both from the capture; one that names the block size keeps it
    base = {"capture": synth_capture["capture"], "scan": synth_capture["scan"], "out": "/unused.zarr"}
    spec = sizing.resolve({**base, "params": PipelineParams().model_dump()})
    assert spec["params"]["block_size"] == 32 and spec["params"]["n_patches"] >= 16
    kept = sizing.resolve({**base, "params": PipelineParams(block_size=5, n_patches=40).model_dump()})
    assert (kept["params"]["block_size"], kept["params"]["n_patches"]) == (5, 40)


def test_a_stale_task_that_fails_after_the_job_finished_leaves_the_job_and_its_store(tmp_path, monkeypatch):
    """A worker cut off from the network whose block was redelivered, and the job finished meanwhile: its
    copy failing later (when the network returns) must neither fail the job nor mark the store, which on
    object storage is ``out`` itself. And an unreachable object store is transient: retried, not fatal."""
    from botocore.exceptions import EndpointConnectionError

    from lightdome.pipeline import tasks

    settings = PipelineSettings(redis_url=None, data_dir=str(tmp_path / "broker"), prefix="ldstale")
    app = tasks.make_celery(settings)
    board = open_board(settings.board_url, settings.prefix)
    spec = stages.with_work_path(JobRequest(capture="s3://b/c.zarr", scan="s3://b/s.ply", out="s3://b/o.zarr",
                                            params=PipelineParams(**SMALL)).model_dump(), "stale")
    marked, opened = [], []
    monkeypatch.setattr(tasks.stages, "mark_work", lambda *a, **k: marked.append(a))

    def unreachable(_spec):
        opened.append(1)
        raise EndpointConnectionError(endpoint_url="http://s3.lab:9000/b/o.zarr/zarr.json")
    monkeypatch.setattr(tasks.stages, "open_out", unreachable)
    block = app.tasks["lightdome.pipeline.block"]
    board.create("stale", spec, 4)
    board.succeeded("stale")
    block.apply(args=(spec, "stale", settings.board_url, settings.prefix, 0))
    assert board.get("stale")["state"] == "succeeded" and not marked
    # the same error for a job still running: retried (eagerly here) MAX_RETRIES times, then the job fails
    opened.clear()
    board.create("running", spec, 4)
    block.apply(args=(spec, "running", settings.board_url, settings.prefix, 0))
    assert len(opened) == 1 + tasks.MAX_RETRIES
    rec = board.get("running")
    assert rec["state"] == "failed" and f"after {tasks.MAX_RETRIES} retries" in rec["error"], rec
    assert len(marked) == 1
