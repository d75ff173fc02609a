"""PUT /v1/rig/time_scale against the real simulated dome (`lightdome sim dome` in a subprocess, its servo
emulator in-process there) and the real rig app on top: one call changes the rig configuration's, the dome
world's and the servo emulator's time scale, which shows in how long exposures and moves take."""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from lightdome.hardware.sim_devices import EmulatorClient, SimDomeCamera, SimDomeWorld, default_control_path
from lightdome.models.rig_config import RigConfig
from lightdome.rig.app import RigSettings, create_app
from lightdome.rig.capture import SAMPLE_SIM_CONFIG
from lightdome.rig.controller import RigController
from lightdome.stack import commands
from tests.conftest import ready_process, wait_for
from tests.rig.conftest import AUTH, TOKEN

W, H = 32, 24


class Stack:
    def __init__(self, client: TestClient, url: str, link: Path):
        self.client, self.url, self.link = client, url, link

    def put(self, body, auth: bool = True):
        return self.client.put("/v1/rig/time_scale", json=body, headers=AUTH if auth else {})

    def world(self) -> dict:
        with SimDomeWorld(self.url) as w:
            return w.status()


@pytest.fixture(scope="module")
def stack():
    base = Path(tempfile.mkdtemp(prefix="ldts-", dir="/tmp"))  # unix socket paths must stay short
    try:
        data = RigConfig.load(SAMPLE_SIM_CONFIG).model_dump(mode="json")
        data["serial"]["port"] = str(base / "dxl")
        data["time_scale"] = 1.0
        data["scanner"]["kind"] = "none"
        cfg_path, ready = base / "rig.json", base / "dome.json"
        cfg_path.write_text(RigConfig.model_validate(data).model_dump_json())
        env = {k: v for k, v in os.environ.items() if k != "LIGHTDOME_TOKEN"}  # world controls without a token
        argv = commands.argv(commands.dome(scene="can", config=cfg_path, port=0, ready_file=ready, time_scale=1,
                                           width=W, height=H, seed=3))
        with ready_process(argv, ready, env, "lightdome sim dome") as (_, info):
            data["camera"]["url"] = info["url"]
            ctl = RigController(RigConfig.model_validate(data), base / "data", monitor_interval_s=0.2)
            with TestClient(create_app(RigSettings(token=TOKEN), controller=ctl)) as client:
                yield Stack(client, info["url"], base / "dxl")
    finally:
        shutil.rmtree(base, ignore_errors=True)


def _exposure_s(url: str) -> float:
    with SimDomeCamera(url) as cam:
        t0 = time.monotonic()
        cam.trigger()
        return time.monotonic() - t0


def _jog_s(stack: Stack, alpha: float) -> float:
    t0 = time.monotonic()
    r = stack.client.post("/v1/jog", json={"pose": {"alpha": alpha}}, headers=AUTH)
    assert r.status_code == 200, r.text
    return time.monotonic() - t0


def test_the_rig_sets_the_time_scale_of_the_dome_and_its_servo_emulator(stack):
    stack.put({"time_scale": 1})
    with SimDomeCamera(stack.url) as cam:
        cam.set_exposure(400)
    slow_exposure, slow_move = _exposure_s(stack.url), _jog_s(stack, 60)

    r = stack.put({"time_scale": 20})
    assert r.status_code == 200, r.text
    assert r.json()["config"]["time_scale"] == 20
    assert stack.client.get("/v1/rig").json()["config"]["time_scale"] == 20
    world = stack.world()
    assert world["time_scale"] == 20 and world["emulator_time_scale"] == 20
    with EmulatorClient(default_control_path(stack.link)) as emu:
        assert emu.state()["time_scale"] == 20
    fast_exposure, fast_move = _exposure_s(stack.url), _jog_s(stack, 0)
    assert slow_exposure > 0.35 and fast_exposure < 0.15, (slow_exposure, fast_exposure)
    assert fast_move < slow_move / 3, (slow_move, fast_move)

    r = stack.put({"time_scale": 0})  # instant
    assert r.status_code == 200, r.text
    assert stack.world()["time_scale"] == 0 and stack.world()["emulator_time_scale"] == 0
    assert _exposure_s(stack.url) < 0.1


def test_the_time_scale_needs_the_token_and_a_number_from_0_to_1000(stack):
    before = stack.client.get("/v1/rig").json()["config"]["time_scale"]
    assert stack.put({"time_scale": 5}, auth=False).status_code == 401
    for body, words in [({"time_scale": -1}, "greater than or equal to 0.01"),
                        ({"time_scale": 1e-300}, "greater than or equal to 0.01"),  # an exposure for ever
                        ({"time_scale": 1001}, "less than or equal to 1000"),
                        ({"time_scale": "fast"}, "valid number"),
                        ({"time_scale": 5, "extra": 1}, "Extra inputs"),
                        ({}, "Field required")]:
        r = stack.put(body)
        assert r.status_code == 422, (body, r.text)
        assert words in str(r.json()["detail"]), (body, r.json())
    assert stack.client.get("/v1/rig").json()["config"]["time_scale"] == before
    assert stack.world()["time_scale"] == before


def test_the_time_scale_is_refused_while_a_session_is_active(stack):
    assert stack.put({"time_scale": 1}).status_code == 200  # a tiny-8 session takes seconds at real time
    r = stack.client.post("/v1/sessions", json={"name": "ts", "plan": "tiny-8"}, headers=AUTH)
    assert r.status_code == 201, r.text
    try:
        r = stack.put({"time_scale": 50})
        assert r.status_code == 409, r.text
        assert "while session 'ts'" in r.json()["detail"] and "abort" in r.json()["detail"]
        assert stack.world()["time_scale"] == 1 and stack.world()["emulator_time_scale"] == 1
        assert stack.client.get("/v1/rig").json()["config"]["time_scale"] == 1
    finally:
        stack.client.post("/v1/sessions/ts/abort", headers=AUTH)
        wait_for(lambda: stack.client.get("/v1/sessions/ts").json()["state"] == "finished", 60,
                 what="the session to stop")
    assert stack.put({"time_scale": 50}).status_code == 200  # once it has finished


def test_a_rig_without_the_simulated_dome_has_no_time_scale(rig):
    r = rig.client.put("/v1/rig/time_scale", json={"time_scale": 5}, headers=AUTH)
    assert r.status_code == 409
    assert r.json()["detail"].startswith("the time scale exists only on the simulated dome")
    assert rig.client.get("/v1/rig").json()["config"]["time_scale"] == 20
