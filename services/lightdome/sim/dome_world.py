"""The simulated dome's world and its settings (``lightdome sim dome`` serves it: ``lightdome.sim.dome``).

* ``DomeSettings``: the dome process's settings;
* the world's models: ``CameraFaults`` (injected camera faults), ``FrameMeta`` (one frame's metadata, the
  ``X-Lightdome-Frame`` header), ``WorldStatus`` (``GET /v1/world``);
* ``DomeWorld``: scene, camera exposure and its readout thread (frame buffer, ``DroppedFrame``,
  ``FrameNotFound``, ``CameraBusy``), lamp, object, faults and the servos it reads present angles from.
"""

from __future__ import annotations

import collections
import os
import shlex
import sys
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from lightdome.common.settings import ServiceSettings
from lightdome.models.rig_config import RigConfig, TimeScale
from lightdome.models.scene import Scene

AXIS_NAMES = ("alpha", "beta", "gamma", "lambda")


# ---- contract ----------------------------------------------------------------------------------------

class DomeSettings(ServiceSettings):
    port: int = Field(8765, ge=0, le=65535, description="the rig configuration's default camera.url port")
    scene: str = Field("can", description="built-in scene name or scene file")
    rig_config: str | None = Field(None, description="rig configuration file (axes, ticks ↔ degrees)")
    link: str = Field("/tmp/lightdome-servos", description="pty link of the servo emulator")
    time_scale: TimeScale = Field(1.0, description="virtual time per real time (0: instant; else 0.01 to 1000)")
    width: int | None = Field(None, ge=8, le=4096, description="override the scene camera's width")
    height: int | None = Field(None, ge=8, le=4096, description="override the scene camera's height")
    seed: int | None = Field(None, description="camera noise seed (None: fresh noise)")
    renderer: Literal["raycast", "mitsuba"] = Field(
        "raycast", description="the camera's renderer: the Open3D ray caster or Mitsuba 3 "
                               "(lightdome.sim.mitsuba_truth)")
    truth_command: list[str] = Field(default_factory=lambda: shlex.split(os.environ.get(
        "LIGHTDOME_TRUTH_COMMAND", "")) or [sys.executable, "-m", "lightdome", "sim", "truth"],
        description="argv prefix of the ground-truth renderer of POST /v1/truth (env LIGHTDOME_TRUTH_COMMAND)")
    truth_timeout_s: float = Field(120.0, gt=0, description="longest a POST /v1/truth render may take")


class CameraFaults(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    drop_next: int = Field(0, ge=0, le=10000, description="drop this many frames from now on")
    drop_probability: float = Field(0.0, ge=0, le=1, description="drop each later frame with this chance")
    lose_frames: list[int] = Field(default_factory=list, max_length=1000,
                                   description="frame numbers (the dome's counter, `index`) whose readout is "
                                               "lost: the trigger succeeds, fetching the image fails")


class FrameMeta(BaseModel):
    """Metadata of one captured frame (the ``X-Lightdome-Frame`` header)."""

    index: int
    timestamp: float = Field(..., description="unix seconds at exposure start")
    exposure_ms: float
    angles_deg: dict[str, float] = Field(..., description="present α, β, γ, λ the image was rendered at")
    angles_end_deg: dict[str, float] = Field(..., description="present angles at exposure end")
    ticks: dict[str, int]
    object_present: bool
    lamp_on: bool
    scene: str
    width: int
    height: int


class WorldStatus(BaseModel):
    scene: str
    object_present: bool
    lamp_on: bool
    exposure_ms: float
    camera_faults: CameraFaults
    angles_deg: dict[str, float]
    emulator: bool
    link: str | None
    time_scale: float = Field(..., description="virtual seconds per real second of the camera (0: instant)")
    emulator_time_scale: float | None = Field(None, description="the servo emulator's clock, which times "
                                              "the moves (None: no emulator in this process)")
    frames: int


# ---- the world ---------------------------------------------------------------------------------------

class DroppedFrame(RuntimeError):
    """The camera did not take the frame, or lost its image (retry the exposure)."""


class FrameNotFound(KeyError):
    """No such frame in the camera's buffer (never triggered, or pushed out by later frames)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "frame not found"


FRAME_BUFFER = 8  # frames kept for fetching; older ones are dropped from the buffer
MAX_PENDING_READOUTS = FRAME_BUFFER  # triggers whose image is not yet read out; more get CameraBusy (503)


class CameraBusy(RuntimeError):
    """The readout queue is full: the trigger is refused (not counted); retry after the readout catches up."""


class DomeWorld:
    """The simulated world's state: scene, camera settings, faults, and the servos it reads angles from.

    ``positions`` is a callable returning ``{servo id: ticks}`` (the emulator's ``present_positions``);
    without one the rig stands at the centre ticks (all angles as the rig configuration's offsets).
    """

    def __init__(self, scene: Scene | str, rig: RigConfig | None = None, positions=None,
                 time_scale: float = 1.0, width: int | None = None, height: int | None = None,
                 seed: int | None = None, link: str | None = None, renderer: str = "raycast"):
        from lightdome.sim.scenes import load_scene
        from lightdome.sim.truth import RENDERERS

        if renderer not in RENDERERS:
            raise ValueError(f"unknown renderer {renderer!r}: use one of {', '.join(RENDERERS)}")
        self.renderer_kind = renderer

        s = load_scene(scene)
        if width or height:
            s = s.with_resolution(width or s.camera.width, height or s.camera.height)
        self.scene = s
        self.rig = rig or RigConfig(camera_distance_mm=s.camera.distance_mm,
                                    lamp_distance_mm=s.lamp.distance_mm)
        self.positions = positions
        self.time_scale = float(time_scale)
        self.emulator = None  # the in-process ServoEmulator (run_dome sets it): its clock follows time_scale
        self.link = link
        self.exposure_ms = s.camera.exposure_ms
        self.object_present = True
        self.lamp_on = True
        self.faults = CameraFaults()
        self.frames = 0
        self.frames_rendered = 0  # read out (rendered + sensor noise) and handed over; for /metrics
        self.rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._renderer = None
        self._scan = None
        self._readout: ThreadPoolExecutor | None = None
        self._buffer: collections.OrderedDict[int, tuple[Future, FrameMeta]] = collections.OrderedDict()
        self._pending = 0  # frames submitted to the readout and not read out yet (bounded: CameraBusy)

    @property
    def renderer(self):
        if self._renderer is None:
            from lightdome.sim.truth import new_renderer

            self._renderer = new_renderer(self.scene, self.renderer_kind)
        return self._renderer

    def ticks(self) -> dict[str, int]:
        pos = self.positions() if self.positions is not None else {}
        return {name: int(pos.get(self.rig.axes[name].id, 2048)) for name in AXIS_NAMES}

    def angles(self, ticks: dict[str, int] | None = None) -> dict[str, float]:
        t = ticks if ticks is not None else self.ticks()
        return {name: float(self.rig.axes[name].ticks_to_deg(t[name])) for name in AXIS_NAMES}

    def camera_info(self) -> dict:
        cam = self.renderer.camera().to_dict()
        return {**cam, "model": f"lightdome-sim ({self.scene.name})", "exposure_ms": self.exposure_ms,
                "lamp": {"distance_mm": self.scene.lamp.distance_mm, "intensity": self.scene.lamp.intensity,
                         "falloff": self.scene.lamp.falloff},
                "platform": self.scene.platform.described(),
                "scene": self.scene.name, "scene_json": self.scene.model_dump(mode="json")}

    def set_time_scale(self, time_scale: float) -> None:
        """The world's time scale (exposures) and the servo emulator's (moves), together."""
        if not time_scale >= 0:
            raise ValueError("time_scale must be >= 0")
        with self._lock:
            if self.emulator is not None:
                self.emulator.set_time_scale(time_scale)
            self.time_scale = float(time_scale)

    def _sleep(self, seconds: float) -> None:
        if self.time_scale > 0 and seconds > 0:
            time.sleep(seconds / self.time_scale)

    @property
    def readout(self) -> ThreadPoolExecutor:
        """The camera's readout: one thread that renders triggered frames in order, in the background."""
        if self._readout is None:
            self._readout = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dome-readout")
        return self._readout

    def trigger(self) -> FrameMeta:
        """Expose one frame and return its metadata when the exposure ends; the image is read out behind.

        The present angles are read at exposure start and the frame is rendered at them (on the readout
        thread, starting at once), so servos that move after the exposure do not change it. Raises
        :class:`DroppedFrame` when a fault drops the frame (it is not taken; expose again).
        """
        exposing = self.begin_exposure()
        self._sleep(self.exposure_left_s(exposing) * self.time_scale)
        return self.end_exposure(exposing)

    def begin_exposure(self) -> dict:
        """First half of :meth:`trigger` (quick): read the present angles, start the readout."""
        with self._lock:
            if self._pending >= MAX_PENDING_READOUTS:
                raise CameraBusy(f"the camera has {self._pending} frames waiting for readout (at most "
                                 f"{MAX_PENDING_READOUTS}); trigger again once they are read out")
            exposure = self.exposure_ms
            present = self.object_present
            lamp_on = self.lamp_on
            drop = self.faults.drop_next > 0 or (self.faults.drop_probability > 0 and
                                                 self.rng.random() < self.faults.drop_probability)
            if self.faults.drop_next > 0:
                self.faults = self.faults.model_copy(update={"drop_next": self.faults.drop_next - 1})
            index = self.frames
            lose = index in self.faults.lose_frames
            self.frames += 1
            if not drop:
                self._pending += 1  # reserved here, under the lock, so concurrent triggers cannot overshoot
        t0 = time.time()
        started = time.monotonic()
        ticks = self.ticks()
        ang = self.angles(ticks)
        job = None
        if not drop:  # rendering goes on beside the exposure and after it
            try:
                job = self.readout.submit(self._read_out, ang, present, lamp_on, exposure, lose, index)
            except RuntimeError:  # the readout is shut down (the dome is closing)
                self._read_out_done(None)
                raise
            job.add_done_callback(self._read_out_done)
        return {"index": index, "t0": t0, "started": started, "exposure": exposure, "ticks": ticks, "ang": ang,
                "present": present, "lamp_on": lamp_on, "drop": drop, "job": job}

    def exposure_left_s(self, exposing: dict) -> float:
        """Real seconds until the exposure begun by :meth:`begin_exposure` ends (0 at time scale 0)."""
        if self.time_scale <= 0:
            return 0.0
        return max(0.0, exposing["exposure"] / 1000.0 / self.time_scale - (time.monotonic() - exposing["started"]))

    def end_exposure(self, exposing: dict) -> FrameMeta:
        """Second half of :meth:`trigger`, at exposure end: the frame's metadata; the frame is buffered."""
        end = self.angles()
        index = exposing["index"]
        if exposing["drop"]:
            raise DroppedFrame(f"frame {index} dropped (injected camera fault)")
        cam = self.scene.camera
        meta = FrameMeta(index=index, timestamp=exposing["t0"], exposure_ms=exposing["exposure"],
                         angles_deg=exposing["ang"], angles_end_deg=end, ticks=exposing["ticks"],
                         object_present=exposing["present"], lamp_on=exposing["lamp_on"], scene=self.scene.name,
                         width=cam.width, height=cam.height)
        with self._lock:
            self._buffer[index] = (exposing["job"], meta)
            while len(self._buffer) > FRAME_BUFFER:
                self._buffer.popitem(last=False)
        return meta

    def _read_out_done(self, _job) -> None:
        with self._lock:
            self._pending -= 1

    def _read_out(self, ang: dict[str, float], present: bool, lamp_on: bool, exposure: float, lose: bool,
                  index: int) -> np.ndarray:
        from lightdome.sim.sensor import expose

        img = self.renderer.render_pose(ang["alpha"], ang["beta"], ang["gamma"], ang["lambda"],
                                        object_present=present, exposure_ms=exposure, lamp_on=lamp_on)
        if lose:
            raise DroppedFrame(f"frame {index}: readout lost (injected camera fault)")
        with self._lock:
            self.frames_rendered += 1
            return expose(img.linear, self.scene.camera, self.rng)

    def fetch(self, index: int, timeout_s: float | None = 60.0) -> tuple[np.ndarray, FrameMeta]:
        """The image of triggered frame ``index``, waiting up to ``timeout_s`` for its readout.

        Raises :class:`FrameNotFound` (not in the buffer), :class:`DroppedFrame` (readout lost) or
        ``TimeoutError`` (not read out in time).
        """
        with self._lock:
            entry = self._buffer.get(index)
        if entry is None:
            raise FrameNotFound(f"frame {index} is not in the camera's buffer (the last {FRAME_BUFFER} "
                                f"triggered frames are kept)")
        job, meta = entry
        try:
            image = job.result(timeout=timeout_s)
        except FutureTimeout:
            raise TimeoutError(f"frame {index} not read out within {timeout_s} s") from None
        return image, meta

    def capture(self) -> tuple[np.ndarray, FrameMeta]:
        """Expose one frame and wait for its image: trigger, then fetch."""
        meta = self.trigger()
        return self.fetch(meta.index)

    def close(self) -> None:
        if self._readout is not None:
            self._readout.shutdown(wait=True, cancel_futures=True)
            self._readout = None

    def scan(self) -> tuple[bytes, dict]:
        if self._scan is None:
            from lightdome.sim.scan import scan_ply

            self._scan = scan_ply(self.scene)
        return self._scan

    def status(self) -> WorldStatus:
        return WorldStatus(scene=self.scene.name, object_present=self.object_present, lamp_on=self.lamp_on,
                           exposure_ms=self.exposure_ms, camera_faults=self.faults, angles_deg=self.angles(),
                           emulator=self.positions is not None, link=self.link, time_scale=self.time_scale,
                           emulator_time_scale=(self.emulator.clock.time_scale if self.emulator is not None
                                                else None),
                           frames=self.frames)

