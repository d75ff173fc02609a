"""Capture sessions end to end over the emulator's pty: drops, faults, pause/resume/abort, estop."""

from __future__ import annotations

import time

import numpy as np
import zarr

from lightdome.core.conventions import AXES
from lightdome.hardware.synthetic_camera import pattern_image
from tests.conftest import wait_for
from tests.rig.conftest import sim_rig


def _store(rig, name):
    return zarr.open_group(str(rig.data_dir / f"{name}.zarr"), mode="r")


def test_24_frame_session_with_dropped_replies_writes_every_frame(short_dir):
    with sim_rig(short_dir, time_scale=20, drop_rate=0.05, seed=7) as rig:
        r = rig.post("/v1/sessions", {"name": "drops", "plan": "small-24"})
        assert r.status_code == 201, r.text
        info = rig.wait_finished("drops")
        assert info["exit_status"] == "success", info["reason"]
        assert info["progress"]["frame"] == 24
        g = _store(rig, "drops")
        assert g.attrs["status"] == "success"
        assert np.asarray(g["written"][:]).all()
        commanded = np.asarray(g["poses/commanded"][:])
        measured = np.asarray(g["poses/measured"][:])
        assert np.all(np.abs(commanded - measured) <= 0.5)
        # frame i was exposed at pose i: the synthetic camera paints the measured pose
        for i in (0, 11, 23):
            want = pattern_image(64, 48, dict(zip(AXES, measured[i], strict=True)))
            assert np.array_equal(np.asarray(g["images"][i]), want)
        # every pose of the plan exactly once
        from lightdome.models.plan import builtin_plan

        planned = sorted(tuple(p.as_list()) for p in builtin_plan("small-24").listed_poses())
        assert sorted(map(tuple, commanded.tolist())) == planned
        assert np.isfinite(np.asarray(g["backgrounds_lambda"][:])).all()
        assert rig.emu.control.state()["stats"]["dropped"] > 0


def test_overload_mid_session_fails_keeps_frames_and_resume_after_reboot_finishes(rig):
    assert rig.post("/v1/sessions", {"name": "fault", "plan": "small-24"}).status_code == 201
    wait_for(lambda: rig.session("fault")["progress"]["frame"] >= 5, 30, what="5 frames")
    rig.emu.control.inject(2, "overload")
    info = rig.wait_finished("fault")
    assert info["exit_status"] == "fail"
    assert "servo 2 (beta)" in info["reason"] and "overload" in info["reason"]
    g = _store(rig, "fault")
    written = np.asarray(g["written"][:])
    assert 5 <= written.sum() < 24
    assert g.attrs["status"] == "fail" and "overload" in g.attrs["reason"]
    before = np.asarray(g["timestamps"][:])[written]

    # the servo is in fault: resuming is refused with the reason until it is rebooted
    r = rig.post("/v1/sessions/fault/resume")
    assert r.status_code == 409 and "overload" in r.json()["detail"]
    servos = {s["axis"]: s for s in rig.client.get("/v1/servos").json()}
    assert servos["beta"]["hardware_error_names"] == ["overload error"]
    assert rig.post("/v1/reboot", {"axes": ["beta"]}).json() == {"rebooted": ["beta"]}
    assert rig.post("/v1/sessions/fault/resume").status_code == 200
    info = rig.wait_finished("fault")
    assert info["exit_status"] == "success", info["reason"]
    g = _store(rig, "fault")
    assert np.asarray(g["written"][:]).all()
    # frames written before the fault were not overwritten
    assert np.array_equal(np.asarray(g["timestamps"][:])[written], before)


def test_pause_resume_and_abort(short_dir):
    with sim_rig(short_dir, time_scale=5) as rig:
        assert rig.post("/v1/sessions", {"name": "pra", "plan": "small-24"}).status_code == 201
        wait_for(lambda: rig.session("pra")["progress"]["frame"] >= 2, 30, what="2 frames")
        r = rig.post("/v1/sessions/pra/pause")
        assert r.status_code == 200 and r.json()["state"] in ("pausing", "paused")
        paused = wait_for(lambda: (s := rig.session("pra"))["state"] == "paused" and s, 30, what="paused")
        n = paused["progress"]["frame"]
        time.sleep(0.5)
        assert rig.session("pra")["progress"]["frame"] == n  # nothing moves while paused
        assert np.asarray(_store(rig, "pra")["written"][:]).sum() == n
        # a second session is refused while this one exists
        r = rig.post("/v1/sessions", {"name": "other", "plan": "tiny-8"})
        assert r.status_code == 409 and "one session per rig" in r.json()["detail"]
        assert rig.post("/v1/sessions/pra/resume").json()["state"] == "running"
        wait_for(lambda: rig.session("pra")["progress"]["frame"] > n, 30, what="progress after resume")
        assert rig.post("/v1/sessions/pra/abort").status_code == 200
        info = rig.wait_finished("pra")
        assert info["exit_status"] == "abort"
        g = _store(rig, "pra")
        assert g.attrs["status"] == "abort"
        assert n < np.asarray(g["written"][:]).sum() < 24
        # listed, and the frames can be fetched by index
        assert "pra" in [s["name"] for s in rig.client.get("/v1/sessions").json()]
        png = rig.client.get("/v1/sessions/pra/frames/0/image")
        assert png.status_code == 200 and png.content[:4] == b"\x89PNG"
        assert rig.client.get("/v1/sessions/pra/thumbnail").headers["x-frame-index"].isdigit()
        assert rig.client.get("/v1/sessions/pra/frames/23/image").status_code == 404
        # and the background plates it took before the frames
        import cv2

        plate = rig.client.get("/v1/sessions/pra/backgrounds/0/image")
        assert plate.status_code == 200 and plate.content[:4] == b"\x89PNG"
        shown = cv2.imdecode(np.frombuffer(plate.content, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
        assert np.array_equal(shown, np.asarray(g["backgrounds"][0]))
        assert rig.client.get("/v1/sessions/pra/backgrounds/99/image").status_code == 404


def test_emergency_stop_fails_the_session_and_turns_torque_off(short_dir):
    with sim_rig(short_dir, time_scale=5) as rig:
        assert rig.post("/v1/sessions", {"name": "stop", "plan": "small-24"}).status_code == 201
        wait_for(lambda: rig.session("stop")["progress"]["frame"] >= 1, 30, what="a frame")
        assert rig.post("/v1/estop").json() == {"estop": True}
        info = rig.wait_finished("stop")
        assert info["exit_status"] == "fail" and "emergency stop" in info["reason"]
        servos = rig.emu.control.state()["servos"]
        assert all(s["torque_enable"] == 0 for s in servos.values())
        r = rig.post("/v1/jog", {"pose": {"alpha": 10}})
        assert r.status_code == 409 and "emergency stop" in r.json()["detail"]
        r = rig.post("/v1/sessions/stop/resume")
        assert r.status_code == 409 and "clear it first" in r.json()["detail"]
        assert rig.post("/v1/torque", {"on": True}).status_code == 200  # clears it
        assert rig.post("/v1/sessions/stop/resume").status_code == 200
        assert rig.wait_finished("stop")["exit_status"] == "success"


class _DroppingCamera:
    """The synthetic camera with the dome's dropped-frame fault: every 3rd exposure raises CameraError."""

    def __init__(self, inner):
        self.inner = inner
        self.calls = 0
        self.object_present = True

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def capture(self):
        from lightdome.hardware.protocols import CameraError

        self.calls += 1
        if self.calls % 3 == 0:
            raise CameraError("frame dropped")
        self.inner.object_present = self.object_present
        return self.inner.capture()


def test_dropped_camera_frames_are_exposed_again(short_dir):
    with sim_rig(short_dir, time_scale=20) as rig:
        rig.ctl.ensure_camera()
        cam = _DroppingCamera(rig.ctl.camera)
        rig.ctl._camera = cam
        assert rig.post("/v1/sessions", {"name": "drop", "plan": "tiny-8"}).status_code == 201
        info = rig.wait_finished("drop")
        assert info["exit_status"] == "success", info["reason"]
        assert cam.calls == 14  # 8 frames + 2 plates = 10 good exposures; tries 3, 6, 9, 12 were lost
        assert np.asarray(_store(rig, "drop")["written"][:]).all()


class _PlainCamera:
    """A camera that, like real hardware, cannot remove the object itself."""

    def __init__(self, inner):
        self._inner = inner

    def info(self):
        return self._inner.info()

    def set_exposure(self, ms):
        self._inner.set_exposure(ms)

    def capture(self):
        return self._inner.capture()

    def close(self):
        pass


def test_without_a_sim_world_the_plates_wait_for_a_person(short_dir):
    with sim_rig(short_dir, time_scale=20) as rig:
        rig.ctl.ensure_camera()
        rig.ctl._camera = _PlainCamera(rig.ctl.camera)
        assert rig.post("/v1/sessions", {"name": "hw", "plan": "tiny-8"}).status_code == 201
        s = wait_for(lambda: (i := rig.session("hw"))["state"] == "paused" and i, 30, what="first pause")
        assert "remove the object" in s["reason"] and s["progress"]["backgrounds_done"] == 0
        assert rig.post("/v1/sessions/hw/resume").status_code == 200
        s = wait_for(lambda: (i := rig.session("hw"))["state"] == "paused" and "put the object back" in
                     (i["reason"] or "") and i, 30, what="second pause")
        assert s["progress"]["backgrounds_done"] == 2 and s["progress"]["frame"] == 0
        assert rig.post("/v1/sessions/hw/resume").status_code == 200
        assert rig.wait_finished("hw")["exit_status"] == "success"
