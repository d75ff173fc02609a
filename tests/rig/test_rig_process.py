"""The rig service as its own process (``lightdome rig``): SSE progress, SIGKILL and resume, capture CLI."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import httpx
import numpy as np
import zarr

from lightdome.sim.servos.testing import spawn_emulator
from lightdome.stack import commands
from lightdome.stack.commands import free_port
from tests.conftest import wait_for
from tests.rig.conftest import AUTH, TOKEN, sim_config


def _start_rig(cfg_path, data_dir, port, log):
    with open(log, "ab") as fh:
        return subprocess.Popen(commands.argv(commands.rig(config=cfg_path, data_dir=data_dir, port=port,
                                                           token=TOKEN)),
                                stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT)


def _healthy(url):
    try:
        return httpx.get(url + "/healthz", timeout=2).json()["ok"]
    except httpx.HTTPError:
        return False


def test_sse_progress_and_a_killed_rig_leaves_a_store_a_restarted_one_resumes(short_dir):
    data_dir = short_dir / "data"
    with spawn_emulator(short_dir / "dxl", time_scale=4) as emu:
        cfg = short_dir / "rig.json"
        cfg.write_text(sim_config(emu.link, 4).model_dump_json())
        port = free_port()
        url = f"http://127.0.0.1:{port}"
        proc = _start_rig(cfg, data_dir, port, short_dir / "rig.log")
        try:
            wait_for(lambda: _healthy(url), 60, what="the rig service")
            r = httpx.post(url + "/v1/sessions", json={"name": "crash", "plan": "small-24"}, headers=AUTH)
            assert r.status_code == 201, r.text
            # live progress over server-sent events
            frames = []
            with httpx.stream("GET", url + "/v1/events", params={"since": 0}, timeout=30) as s:
                event = None
                for line in s.iter_lines():
                    if line.startswith("event:"):
                        event = line.split(":", 1)[1].strip()
                    elif line.startswith("data:") and event == "progress":
                        p = json.loads(line.split(":", 1)[1])
                        frames.append(p["frame"])
                        assert p["total"] == 24 and p["eta_s"] is not None
                        if p["frame"] >= 4:
                            assert p["pose"] is not None
                            break
            assert frames == sorted(frames) and frames[-1] >= 4
            old_token = httpx.get(url + "/v1/status").json()["token"]
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)

        g = zarr.open_group(str(data_dir / "crash.zarr"), mode="r")
        written = np.asarray(g["written"][:])
        assert g.attrs["status"] == "running"  # nobody had a chance to say otherwise
        assert 4 <= written.sum() < 24
        stamps = np.asarray(g["timestamps"][:])[written]

        proc = _start_rig(cfg, data_dir, port, short_dir / "rig.log")
        try:
            wait_for(lambda: _healthy(url), 60, what="the restarted rig service")
            info = httpx.get(url + "/v1/sessions/crash").json()
            assert info["exit_status"] == "fail" and "interrupted" in info["reason"]
            # a token from before the restart is of another epoch: the client gets everything again
            st = httpx.get(url + "/v1/status", params={"since": old_token}).json()
            assert set(st["changed"]) == {"servos", "session", "sessions", "estop"}
            assert st["token"].split("-")[0] != old_token.split("-")[0]
            assert "crash" in [s["name"] for s in st["sessions"]]
            with httpx.stream("GET", url + "/v1/events", headers={"Last-Event-ID": old_token}, timeout=30) as s:
                first_id = next(line for line in s.iter_lines() if line.startswith("id:"))
            assert first_id.split(":", 1)[1].strip() == st["token"].split("-")[0] + "-2"  # the log from its start
            assert info["progress"]["frame"] == written.sum()
            assert httpx.post(url + "/v1/sessions/crash/resume", headers=AUTH).status_code == 200
            info = wait_for(lambda: (i := httpx.get(url + "/v1/sessions/crash").json())["state"] == "finished"
                            and i, 60, what="the resumed session")
            assert info["exit_status"] == "success", info["reason"]
            # `lightdome capture --rig URL` drives a running rig; the store lands in the rig's data dir
            r = subprocess.run([sys.executable, "-m", "lightdome", "capture", "--rig", url, "--token", TOKEN,
                                "--plan", "tiny-8", "--out", "viarig.zarr", "--quiet"],
                               capture_output=True, text=True, timeout=120, cwd=short_dir)
            assert r.returncode == 0, r.stdout + r.stderr
            assert str(data_dir / "viarig.zarr") in r.stdout
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(20)
        g = zarr.open_group(str(data_dir / "crash.zarr"), mode="r")
        assert np.asarray(g["written"][:]).all()
        assert np.array_equal(np.asarray(g["timestamps"][:])[written], stamps)  # never overwritten


def test_capture_command_runs_a_whole_session(short_dir):
    out = short_dir / "out" / "cap.zarr"
    env = dict(os.environ, LIGHTDOME_TOKEN="")
    r = subprocess.run([sys.executable, "-m", "lightdome", "capture", "--scene", "synthetic", "--plan", "tiny-8",
                        "--out", str(out), "--time-scale", "0", "--drop-rate", "0.05", "--quiet"],
                       capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "success; 8/8 frames" in r.stdout
    g = zarr.open_group(str(out), mode="r")
    assert g.attrs["status"] == "success" and np.asarray(g["written"][:]).all()
    assert g.attrs["plan"]["name"] == "tiny-8" and g.attrs["camera"]["width"] == 64
    # a second run onto the same store is refused rather than overwriting it
    r = subprocess.run([sys.executable, "-m", "lightdome", "capture", "--plan", "tiny-8", "--out", str(out),
                        "--quiet"], capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 2 and "already exists" in r.stderr


def test_capture_on_the_simulated_dome_stores_frames_plates_scene_and_scan(short_dir):
    out = short_dir / "can.zarr"
    r = subprocess.run([sys.executable, "-m", "lightdome", "capture", "--scene", "can", "--plan", "tiny-8",
                        "--out", str(out), "--time-scale", "0", "--quiet"],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    g = zarr.open_group(str(out), mode="r")
    assert g.attrs["status"] == "success" and g.attrs["scene_name"] == "can"
    assert g.attrs["scene"]["name"] == "can" and g.attrs["lamp"]["distance_mm"] > 0
    assert g.attrs["platform"]["disc_radius_mm"] == 24.0  # reported by the dome, for processing
    images = np.asarray(g["images"][:]).astype(int)
    plates = np.asarray(g["backgrounds"][:]).astype(int)
    lams = np.asarray(g["backgrounds_lambda"][:])
    assert sorted(lams.tolist()) == [30.0, 60.0]
    measured = np.asarray(g["poses/measured"][:])
    for i in range(8):
        plate = plates[int(np.argmin(np.abs(lams - measured[i, 3])))]
        changed = (np.abs(images[i] - plate).max(axis=-1) > 30).mean()
        assert 0.02 < changed < 0.9  # the object is in the frame and not on the plate
    assert bytes(np.asarray(g["scan_ply"][:16]).tobytes()).startswith(b"ply")
    # the dome's scanner knows where the scan really lies: recorded with it, for scoring the alignment
    assert np.asarray(g.attrs["scan_truth"]["object_from_scan"]).shape == (4, 4)
