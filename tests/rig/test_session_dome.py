"""A capture session on the simulated dome (`lightdome sim dome` in a subprocess, its triggered camera):
every stored image shows the pose stored as measured, also though the rig moves on while the dome is still
rendering, and frames whose readout is lost are exposed again."""

from __future__ import annotations

import contextlib
import os

import numpy as np
import zarr
from fastapi.testclient import TestClient

from lightdome.hardware.sim_devices import SimDomeWorld
from lightdome.models.rig_config import RigConfig
from lightdome.rig.app import RigSettings, create_app
from lightdome.rig.capture import SAMPLE_SIM_CONFIG
from lightdome.rig.controller import RigController
from lightdome.sim.scenes import load_scene
from lightdome.sim.truth import TruthRenderer
from lightdome.stack import commands
from tests.conftest import ready_process, wait_for
from tests.rig.conftest import AUTH, TOKEN

W, H = 64, 48


@contextlib.contextmanager
def _dome(base, cfg: RigConfig):
    ready = base / "dome.json"
    cfg_path = base / "rig.json"
    cfg_path.write_text(cfg.model_dump_json())
    env = {k: v for k, v in os.environ.items() if k != "LIGHTDOME_TOKEN"}  # world controls without a token
    argv = commands.argv(commands.dome(scene="can", config=cfg_path, port=0, ready_file=ready, time_scale=0,
                                       width=W, height=H, seed=3))
    with ready_process(argv, ready, env, "lightdome sim dome") as (_, info):
        yield info["url"]


def test_session_on_the_triggered_dome_camera_stores_each_frame_at_its_measured_pose(short_dir):
    data = RigConfig.load(SAMPLE_SIM_CONFIG).model_dump(mode="json")
    data["serial"]["port"] = str(short_dir / "dxl")
    data["time_scale"] = 0.0
    with _dome(short_dir, RigConfig.model_validate(data)) as url:
        data["camera"]["url"] = url
        data["scanner"]["kind"] = "none"
        ctl = RigController(RigConfig.model_validate(data), short_dir / "data", monitor_interval_s=0.2)
        with TestClient(create_app(RigSettings(token=TOKEN), controller=ctl)) as client, \
                SimDomeWorld(url) as world:
            # the dome numbers its frames: 0, 1 are the plates. Lose the readout of the second plate and of
            # the second session frame: each trigger succeeds, the fetch fails, the frame is exposed again.
            world.set_camera_faults(lose_frames=[1, 4])
            r = client.post("/v1/sessions", json={"name": "dome", "plan": "tiny-8"}, headers=AUTH)
            assert r.status_code == 201, r.text
            info = wait_for(lambda: (s := client.get("/v1/sessions/dome").json())["state"] == "finished" and s,
                            120, what="the session to finish")
            assert info["exit_status"] == "success", info["reason"]
            assert world.status()["frames"] == 2 + 8 + 2  # plates, frames, and the two exposed again

    g = zarr.open_group(str(short_dir / "data" / "dome.zarr"), mode="r")
    assert np.asarray(g["written"][:]).all() and np.isfinite(np.asarray(g["backgrounds_lambda"][:])).all()
    measured = np.asarray(g["poses/measured"][:])
    images = np.asarray(g["images"][:]).astype(float)
    truth = TruthRenderer(load_scene("can").with_resolution(W, H))
    for i in range(len(measured)):
        at = truth.render_pose(*measured[i])
        obj = at.labels == 1
        err = np.abs(images[i][obj] - np.clip(at.linear[obj], 0, 255)).mean()
        nxt = truth.render_pose(*measured[(i + 1) % len(measured)]).linear  # where the rig went next
        err_next = np.abs(images[i][obj] - np.clip(nxt[obj], 0, 255)).mean()
        assert err < 4.0 < err_next, (i, err, err_next)  # sensor noise only, not another view



def test_a_session_on_the_dome_records_its_scans_truth_and_a_job_scores_the_alignment_from_it(short_dir):
    """The dome's scanner knows its true transform (``KnowsScanTruth``): the session keeps it in the
    capture's attribute ``scan_truth``; a job given no scan file takes the scan and that truth from the
    capture and scores its alignment against it."""
    from lightdome.hardware.protocols import KnowsScanTruth
    from lightdome.hardware.sim_devices import SimDomeScanner
    from lightdome.models.jobs import PipelineParams
    from lightdome.pipeline import stages
    from lightdome.stores.capture import CaptureStore

    data = RigConfig.load(SAMPLE_SIM_CONFIG).model_dump(mode="json")
    data["serial"]["port"] = str(short_dir / "dxl")
    data["time_scale"] = 0.0
    with _dome(short_dir, RigConfig.model_validate(data)) as url:
        data["camera"]["url"] = url
        data["scanner"].update(kind="sim", url=url)
        ctl = RigController(RigConfig.model_validate(data), short_dir / "data", monitor_interval_s=0.2)
        with TestClient(create_app(RigSettings(token=TOKEN), controller=ctl)) as client, \
                SimDomeScanner(url) as scanner:
            assert isinstance(scanner, KnowsScanTruth)
            r = client.post("/v1/sessions", json={"name": "scanned", "plan": "tiny-8"}, headers=AUTH)
            assert r.status_code == 201, r.text
            info = wait_for(lambda: (s := client.get("/v1/sessions/scanned").json())["state"] == "finished"
                            and s, 120, what="the session to finish")
            assert info["exit_status"] == "success", info["reason"]
            truth = scanner.scan_truth()
    cap = CaptureStore.open(info["store"])
    assert cap.scan().startswith(b"ply") and cap.attrs["scan_truth"] == truth
    assert np.asarray(truth["object_from_scan"]).shape == (4, 4)
    # the job's first stages, up to the alignment, on the capture's own scan
    spec = {"capture": info["store"], "scan": None, "out": str(short_dir / "o.zarr"),
            "params": PipelineParams(n_patches=16, voxel_resolution=32, min_alignment_iou=0.0,
                                     truth_frames=2).model_dump()}
    for stage in (stages.prepare, stages.silhouettes, stages.carve, stages.align):
        stage(spec)
    al = stages.open_out(spec).attrs["stages"]["align"]
    assert {"rotation_error_deg", "translation_error_mm", "surface_rms_mm"} <= al.keys()
