"""The simulated dome end to end: `lightdome sim dome` in a subprocess, a servo moved with the real
dynamixel-sdk over the emulator's pty, frames and scans through the hardware-protocol clients."""

from __future__ import annotations

import os

import httpx
import numpy as np
import pytest
import yaml
from dynamixel_sdk import COMM_SUCCESS, PacketHandler, PortHandler

from lightdome.hardware.protocols import (
    Camera,
    CameraError,
    HardwareError,
    RangeScanner,
    TriggeredCamera,
    supports_trigger,
)
from lightdome.hardware.sim_devices import SimDomeCamera, SimDomeScanner, SimDomeWorld
from lightdome.models.rig_config import AxisConfig, RigConfig
from lightdome.sim.scenes import load_scene
from lightdome.sim.truth import TruthRenderer
from lightdome.stack import commands
from tests.conftest import ready_process, wait_for

ADDR_TORQUE_ENABLE, ADDR_GOAL_POSITION, ADDR_PRESENT_POSITION = 64, 116, 132
TOKEN = "dome-test-token"
# a rig whose α servo is mounted reversed and 10° off: the dome must convert ticks through it
RIG = RigConfig(axes={"alpha": AxisConfig(id=1, direction=-1, offset_deg=10.0),
                      "beta": AxisConfig(id=2, min_deg=-90, max_deg=90), "gamma": AxisConfig(id=3),
                      "lambda": AxisConfig(id=4, min_deg=-5, max_deg=175)})
W, H = 96, 72


@pytest.fixture
def dome(tmp_path):
    link = tmp_path / "dxl"
    ready = tmp_path / "ready.json"
    config = tmp_path / "rig.yaml"
    config.write_text(yaml.safe_dump(RIG.model_dump(mode="json")))
    env = dict(os.environ, LIGHTDOME_TOKEN=TOKEN)
    argv = commands.argv(commands.dome(scene="can", config=config, link=link, port=0, ready_file=ready,
                                       time_scale=0, width=W, height=H))
    with ready_process(argv, ready, env, "lightdome sim dome") as (proc, info):
        yield info, link
    assert proc.returncode == 0, f"the dome exited with {proc.returncode} on SIGTERM"
    assert not link.is_symlink(), "the dome left its pty link behind"


def _move_alpha(link, ticks: int) -> int:
    port = PortHandler(str(link))
    assert port.openPort()
    try:
        assert port.setBaudRate(1_000_000)
        ph = PacketHandler(2.0)

        def write(fn, address, value):
            # A reply can come late while the dome renders a frame in the same process (the render holds
            # the GIL for a while); these writes are idempotent, so try again as the rig's driver does.
            for _ in range(5):
                res, err = fn(port, 1, address, value)
                if res == COMM_SUCCESS:
                    break
            assert res == COMM_SUCCESS and err == 0

        write(ph.write1ByteTxRx, ADDR_TORQUE_ENABLE, 1)
        write(ph.write4ByteTxRx, ADDR_GOAL_POSITION, ticks)

        def present():
            pos, r, e = ph.read4ByteTxRx(port, 1, ADDR_PRESENT_POSITION)
            return pos if r == COMM_SUCCESS and abs(pos - ticks) <= 2 else None

        return wait_for(present, 20, what="servo 1 to reach its goal")
    finally:
        port.closePort()


def test_dome_captures_at_present_servo_positions(dome):
    info, link = dome
    url = info["url"]
    cam, scanner, world = SimDomeCamera(url, token=TOKEN), SimDomeScanner(url, token=TOKEN), SimDomeWorld(url, token=TOKEN)
    try:
        assert isinstance(cam, Camera) and isinstance(scanner, RangeScanner)
        ci = cam.info()
        assert (ci.width, ci.height) == (W, H)
        present = _move_alpha(link, 2048 + 512)  # 45° of servo travel: α = −45° + 10° on this rig
        frame = cam.capture()
        alpha = frame.meta["angles_deg"]["alpha"]
        assert frame.meta["ticks"]["alpha"] == present
        assert alpha == pytest.approx(RIG.axes["alpha"].ticks_to_deg(present), abs=1e-9)
        assert alpha == pytest.approx(-35.0, abs=0.2)
        assert frame.image.shape == (H, W, 3) and frame.image.dtype == np.uint8

        truth = TruthRenderer(load_scene("can").with_resolution(W, H))
        at_present = truth.render_pose(alpha, 0, 0, 0).linear
        at_zero = truth.render_pose(0, 0, 0, 0).linear
        obj = truth.render_pose(alpha, 0, 0, 0).labels == 1
        err_present = np.abs(frame.image[obj] - np.clip(at_present[obj], 0, 255)).mean()
        err_zero = np.abs(frame.image[obj] - np.clip(at_zero[obj], 0, 255)).mean()
        assert err_present < 4.0 < err_zero  # noise only vs a different view of the can

        # a dropped frame is a CameraError, and the next one comes through
        world.set_camera_faults(drop_next=1)
        with pytest.raises(CameraError, match="dropped"):
            cam.capture()
        assert cam.capture().meta["index"] >= 2

        # exposing, capturing and scanning cost the dome a render: the token, checked before anything runs
        frames_before = world.status()["frames"]
        for method, path in [("POST", "/v1/camera/trigger"), ("POST", "/v1/camera/capture"),
                             ("POST", "/v1/scanner/scan")]:
            assert httpx.request(method, url + path, timeout=10).status_code == 401
        assert world.status()["frames"] == frames_before
        # removing the object gives the background plate; changes need the token
        with pytest.raises(HardwareError, match="401"):
            SimDomeWorld(url, token="wrong").remove_object()
        assert world.remove_object()["object_present"] is False
        plate = cam.capture()
        expect = truth.render_pose(alpha, 0, 0, 0, object_present=False).linear
        assert np.abs(plate.image.astype(float) - expect).mean() < 2.0
        world.restore_object()
        world.set_lamp(False)  # a dark frame: only the self-lit backdrop remains
        dark = cam.capture()
        assert dark.meta["lamp_on"] is False and dark.image[obj].mean() < 3.0
        world.set_lamp(True)

        cam.set_exposure(100.0)  # 2.5× the can's 40 ms default: brighter (where not saturated)
        bright = cam.capture()
        assert bright.exposure_ms == 100.0
        assert bright.image[obj].mean() > 1.5 * frame.image[obj].mean()

        ply = scanner.scan()
        assert ply.startswith(b"ply\n") and b"element face" in ply
        assert np.asarray(scanner.scan_truth()["scan_from_object"]).shape == (4, 4)
    finally:
        cam.close()
        scanner.close()
        world.close()


def test_clients_report_an_absent_dome_as_device_errors():
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        url = f"http://127.0.0.1:{s.getsockname()[1]}"
    with SimDomeCamera(url, timeout=2) as cam, pytest.raises(CameraError, match="did not answer"):
        cam.capture()
    with SimDomeScanner(url, timeout=2) as sc, pytest.raises(HardwareError, match="did not answer"):
        sc.scan()
    with SimDomeWorld(url, timeout=2) as w, pytest.raises(HardwareError):
        w.wait_ready(timeout=0.3)


def test_triggered_frames_are_rendered_at_the_pose_of_their_exposure(dome):
    """trigger() answers at exposure end and the image is fetched later: moving the servos in between does
    not change it; a lost readout is a CameraError on fetch (the trigger succeeded), then the next works."""
    info, link = dome
    url = info["url"]
    with SimDomeCamera(url, token=TOKEN) as cam, SimDomeWorld(url, token=TOKEN) as world:
        assert isinstance(cam, TriggeredCamera) and supports_trigger(cam)
        at = _move_alpha(link, 2048 + 256)  # α = −22.5° + 10°
        exp = cam.trigger()
        assert exp.meta["ticks"]["alpha"] == at
        _move_alpha(link, 2048 - 512)  # the rig moves on before the image is fetched
        frame = cam.fetch(exp)
        assert frame.meta["index"] == exp.index and frame.meta["ticks"]["alpha"] == at
        assert frame.timestamp == exp.timestamp and frame.exposure_ms == exp.exposure_ms

        alpha = RIG.axes["alpha"].ticks_to_deg(at)
        assert frame.meta["angles_deg"]["alpha"] == pytest.approx(alpha, abs=1e-9)
        truth = TruthRenderer(load_scene("can").with_resolution(W, H))
        at_exposure = truth.render_pose(alpha, 0, 0, 0)
        moved_on = truth.render_pose(RIG.axes["alpha"].ticks_to_deg(2048 - 512), 0, 0, 0).linear
        obj = at_exposure.labels == 1
        err_exposure = np.abs(frame.image[obj] - np.clip(at_exposure.linear[obj], 0, 255)).mean()
        err_moved = np.abs(frame.image[obj] - np.clip(moved_on[obj], 0, 255)).mean()
        assert err_exposure < 4.0 < err_moved

        # the readout of a frame is lost: its trigger succeeds, its fetch fails; the next frame comes through
        nxt = world.status()["frames"]
        world.set_camera_faults(lose_frames=[nxt])
        lost = cam.trigger()
        assert lost.index == nxt
        with pytest.raises(CameraError, match="readout lost"):
            cam.fetch(lost)
        assert cam.fetch(cam.trigger()).image.shape == (H, W, 3)
        with pytest.raises(CameraError, match="404"):
            cam.fetch(10_000)  # never triggered


def test_trigger_queue_is_bounded():
    """Triggers faster than the readout: at most MAX_PENDING_READOUTS wait, the next gets 503 + Retry-After,
    and the camera works again once the readout catches up (no restart)."""
    import threading

    from fastapi.testclient import TestClient

    from lightdome.sim.dome import MAX_PENDING_READOUTS, DomeSettings, DomeWorld, create_app

    world = DomeWorld("can", time_scale=0, width=16, height=12, seed=1)
    gate = threading.Event()
    real = world.renderer

    class Slow:
        def __getattr__(self, name):
            return getattr(real, name)

        def render_pose(self, *a, **kw):
            gate.wait(30)
            return real.render_pose(*a, **kw)

    world._renderer = Slow()
    try:
        c = TestClient(create_app(DomeSettings(token=TOKEN), world))
        auth = {"Authorization": f"Bearer {TOKEN}"}
        for _ in range(MAX_PENDING_READOUTS):
            assert c.post("/v1/camera/trigger", headers=auth).status_code == 200
        r = c.post("/v1/camera/trigger", headers=auth)
        assert r.status_code == 503 and r.headers["retry-after"] == "1" and "readout" in r.json()["detail"]
        assert c.post("/v1/camera/capture", headers=auth).status_code == 503
        assert world.frames == MAX_PENDING_READOUTS  # refused triggers are not frames
        gate.set()
        wait_for(lambda: world._pending == 0, 30, what="the readout to catch up")
        r = c.post("/v1/camera/trigger", headers=auth)
        assert r.status_code == 200 and r.json()["index"] == MAX_PENDING_READOUTS
    finally:
        gate.set()
        world.close()


def test_world_time_scale_sets_the_camera_and_the_servo_emulator():
    """PUT /v1/world/time_scale: token, the config's bounds (422 with pydantic's sentence), and one value
    for the world (exposures) and the emulator's clock (moves)."""
    from fastapi.testclient import TestClient

    from lightdome.sim.dome import DomeSettings, DomeWorld, create_app
    from lightdome.sim.servos.emulator import ServoEmulator

    world = DomeWorld("can", time_scale=1, width=16, height=12, seed=1)
    emulator = ServoEmulator(ids=[1, 2, 3, 4], time_scale=1)
    world.positions, world.emulator = emulator.present_positions, emulator
    try:
        c = TestClient(create_app(DomeSettings(token=TOKEN), world))
        auth = {"Authorization": f"Bearer {TOKEN}"}
        assert c.put("/v1/world/time_scale", json={"time_scale": 20}).status_code == 401
        r = c.put("/v1/world/time_scale", json={"time_scale": 1e6}, headers=auth)
        assert r.status_code == 422 and "less than or equal to 1000" in str(r.json()["detail"])
        assert world.time_scale == 1 and emulator.clock.time_scale == 1
        r = c.put("/v1/world/time_scale", json={"time_scale": 20}, headers=auth)
        assert r.status_code == 200, r.text
        assert r.json()["time_scale"] == 20 and r.json()["emulator_time_scale"] == 20
        assert world.time_scale == 20 and emulator.clock.time_scale == 20
        r = c.put("/v1/world/time_scale", json={"time_scale": 0}, headers=auth)
        assert r.json()["time_scale"] == 0 and all(s.instant for s in emulator.servos)
        assert c.get("/v1/world").json()["emulator_time_scale"] == 0
    finally:
        world.close()


TRUTH_REQ = {"camera": {"position": [0, 100, 500], "width": 32, "height": 24},
             "lights": [{"direction": [0.3, 0.5, 1.0]}]}


def test_truth_route_gives_the_simulators_exact_image():
    """POST /v1/truth (the dashboard's "compare with truth", through the gateway's /api/dome/): the PNG of
    `lightdome sim truth` for the request, RGBA with the object's pixels on ?alpha=true."""
    import io

    from fastapi.testclient import TestClient
    from PIL import Image

    from lightdome.models.render_request import RenderRequest
    from lightdome.sim.dome import DomeSettings, create_app
    from lightdome.sim.truth import LABEL_OBJECT

    auth = {"Authorization": f"Bearer {TOKEN}"}
    with TestClient(create_app(DomeSettings(token=TOKEN, scene="can"))) as c:
        r = c.post("/v1/truth?alpha=true", json={"scene": "can", "request": TRUTH_REQ}, headers=auth)
        assert r.status_code == 200 and r.headers["content-type"] == "image/png", r.text
        rgba = np.asarray(Image.open(io.BytesIO(r.content)))
        plain = c.post("/v1/truth", json={"request": TRUTH_REQ}, headers=auth)  # the dome's scene: can
        assert plain.status_code == 200
        rgb = np.asarray(Image.open(io.BytesIO(plain.content)))
        metrics = c.get("/metrics").text
    assert rgba.shape == (24, 32, 4) and rgb.shape == (24, 32, 3)
    assert np.array_equal(rgba[..., :3], rgb)
    truth = TruthRenderer(load_scene("can")).render_request(RenderRequest.model_validate(TRUTH_REQ))
    obj = truth.labels == LABEL_OBJECT
    assert obj.sum() > 20
    assert np.array_equal(rgba[..., 3] == 255, obj) and set(np.unique(rgba[..., 3])) <= {0, 255}
    assert np.array_equal(rgb[obj], truth.image[obj])
    assert "lightdome_dome_truth_seconds_count 2.0" in metrics


def test_truth_route_needs_the_token_and_a_scene_name_never_a_path():
    from fastapi.testclient import TestClient

    from lightdome.sim.dome import DomeSettings, create_app
    from lightdome.sim.scenes import SCENE_FILES

    auth = {"Authorization": f"Bearer {TOKEN}"}
    never = ["/bin/sh", "-c", "echo the renderer must not run >&2; exit 1"]  # checks come first
    with TestClient(create_app(DomeSettings(token=TOKEN, scene="can", truth_command=never))) as c:
        assert c.post("/v1/truth", json={"scene": "can", "request": TRUTH_REQ}).status_code == 401
        r = c.post("/v1/truth", json={"scene": "can", "request": TRUTH_REQ},
                   headers={"Authorization": "Bearer wrong"})
        assert r.status_code == 401
        bad = c.post("/v1/truth", json={"scene": "can", "request": {**TRUTH_REQ, "lights": []}}, headers=auth)
        assert bad.status_code == 422 and "lights" in str(bad.json()["detail"])
        # never a path: a file that exists answers as any unknown name does, a shipped scene file by name only
        for scene in ("../etc/passwd", "pyproject.toml", str(SCENE_FILES / "can-dark.yaml"), "nosuch"):
            r = c.post("/v1/truth", json={"scene": scene, "request": TRUTH_REQ}, headers=auth)
            assert r.status_code == 422, (scene, r.text)
            assert r.json()["detail"].startswith(f"unknown scene {scene!r}: use one of can"), r.text
        r = c.post("/v1/truth", json={"scene": "can-dark", "request": TRUTH_REQ}, headers=auth)
        assert r.status_code == 502 and "the renderer must not run" in r.json()["detail"]


def test_truth_renders_one_at_a_time_and_bounded():
    """A second POST /v1/truth while one runs: 503 with Retry-After; one past truth_timeout_s: 504."""
    import sys
    import threading
    import time

    from fastapi.testclient import TestClient

    from lightdome.sim.dome import DomeSettings, create_app

    auth = {"Authorization": f"Bearer {TOKEN}"}
    slow = [sys.executable, "-c", "import time; time.sleep(30)"]
    with TestClient(create_app(DomeSettings(token=TOKEN, truth_command=slow, truth_timeout_s=2))) as c:
        first: list = []
        t = threading.Thread(target=lambda: first.append(
            c.post("/v1/truth", json={"scene": "can", "request": TRUTH_REQ}, headers=auth)))
        t0 = time.monotonic()
        t.start()
        time.sleep(0.7)
        r = c.post("/v1/truth", json={"scene": "can", "request": TRUTH_REQ}, headers=auth)
        assert r.status_code == 503 and r.headers["retry-after"] == "1", r.text
        t.join(20)
        assert first[0].status_code == 504 and "longer than 2.0 s" in first[0].json()["detail"]
        assert time.monotonic() - t0 < 10  # killed at the timeout, not after the 30 s
