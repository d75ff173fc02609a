"""``lightdome sim dome``: the whole physical world in one process.

* the servo emulator (``lightdome.sim.servos.emulator.ServoEmulator``) on a pty link, in-process, with its
  control socket at ``<link>.ctl``;
* an HTTP server (127.0.0.1 by default) for the simulated camera and range scanner and the world's state:
  the camera renders the scene at the servos' *present* positions (ticks → degrees through the rig
  configuration), adds noise and saturation and takes its exposure time (scaled by ``time_scale``).

The camera behaves like a triggered machine-vision camera: ``POST /v1/camera/trigger`` reads the present
positions at exposure start, hands the frame to the camera's readout thread (render, noise: the image is
"read out" in the background) and answers when the exposure *ends*; ``GET /v1/camera/frames/{index}`` then
gives the image once it is read out. So the rig may move on while the image is still being made, as on
hardware, and render time never adds to the exposure. ``POST /v1/camera/capture`` is trigger + fetch in one
call (older clients). The last ``FRAME_BUFFER`` frames stay fetchable (a camera's frame buffer).

Endpoints (token = ``Authorization: Bearer`` when the dome has a token):

=====================================  =====  ===========================================================
``GET  /healthz``                             ``{"ok": true, "scene": ..., "emulator": bool}``
``GET  /v1/camera/info``                      intrinsics/extrinsics (CameraInfo fields), exposure, lamp
``PUT  /v1/camera/exposure``           token  ``{"exposure_ms": 20}``
``POST /v1/camera/trigger``            token  expose one frame; answers at exposure end with its
                                              metadata (``FrameMeta`` JSON, ``index`` to fetch it by);
                                              503 when the frame is dropped (fault injection), or with
                                              ``Retry-After`` when 8 frames wait for readout
``GET  /v1/camera/frames/{index}``            the triggered frame once read out: ``?format=png|npy``,
                                              ``&timeout_s=``; metadata in ``X-Lightdome-Frame``; 404 not
                                              in the buffer, 503 readout lost (fault), 504 not ready
``POST /v1/camera/capture``            token  trigger + fetch in one call: ``?format=png`` (default) or
                                              ``npy``; metadata as JSON in the ``X-Lightdome-Frame``
                                              header; 503 when the frame is dropped (fault injection)
``GET  /v1/world``                            object present, faults, exposure, present angles
``PUT  /v1/world/object``              token  ``{"present": false}`` removes the object (plates)
``PUT  /v1/world/lamp``                token  ``{"on": false}`` switches the lamp off (dark frames)
``PUT  /v1/world/time_scale``          token  ``{"time_scale": 20}``: the world's (exposures) and the servo
                                              emulator's (moves) time scale at once; 0 = instant
``PUT  /v1/faults/camera``             token  ``{"drop_next": 2, "drop_probability": 0.1, "lose_frames": [5]}``
``DELETE /v1/faults``                  token  clear camera faults
``POST /v1/scanner/scan``              token  the scan PLY (``application/octet-stream``)
``GET  /v1/scanner/truth``                    the scanner's true transform, for scoring
=====================================  =====  ===========================================================
"""

from __future__ import annotations

import asyncio
import collections
import io
import json
import logging
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from pathlib import Path
from typing import Literal

import numpy as np
from fastapi import Depends, FastAPI, HTTPException, Query, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, ConfigDict, Field

from lightdome.common.observability import instrument
from lightdome.common.security import install_guard, token_dependency
from lightdome.common.settings import KEEP_ALIVE_S, ServiceSettings
from lightdome.models.api import document_errors, error_responses
from lightdome.models.dome import CameraInfo, DomeHealth, ExposureState, ScanTruth, TimeScaleRequest
from lightdome.models.rig_config import RigConfig, TimeScale
from lightdome.models.scene import Scene

log = logging.getLogger(__name__)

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


class ExposureRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    exposure_ms: float = Field(..., gt=0, le=10000)


class ObjectRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    present: bool


class LampRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    on: bool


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


# ---- the HTTP app ------------------------------------------------------------------------------------

class _WorldCollector:
    """The world's frame counters, read at scrape time (zero until the world exists)."""

    def __init__(self, world):
        self.world = world

    def describe(self):
        return []

    def collect(self):
        from prometheus_client.core import CounterMetricFamily

        w = self.world()
        yield CounterMetricFamily("lightdome_dome_frames_triggered", "camera exposures triggered",
                                  value=w.frames if w else 0)
        yield CounterMetricFamily("lightdome_dome_frames_rendered", "frames rendered and read out",
                                  value=w.frames_rendered if w else 0)


def create_app(settings: DomeSettings | None = None, world: DomeWorld | None = None) -> FastAPI:
    """The dome's HTTP app. Without ``world`` it builds one from ``settings`` (no emulator) on first use."""
    settings = settings or DomeSettings()
    app = FastAPI(title="lightdome simulated dome", version="1",
                  description="Camera, range scanner and world state of the simulated dome.")
    install_guard(app, settings)  # Host, token, Origin and body size, before any body is read
    document_errors(app, 409, 503)  # every status a route can answer, in the OpenAPI
    auth = token_dependency(settings.token)
    state: dict = {"world": world}

    def get_world() -> DomeWorld:
        if state["world"] is None:
            rig = RigConfig.load(settings.rig_config) if settings.rig_config else None
            state["world"] = DomeWorld(settings.scene, rig, time_scale=settings.time_scale,
                                       width=settings.width, height=settings.height, seed=settings.seed)
        return state["world"]

    app.state.get_world = get_world
    instrument(app, "dome").register(_WorldCollector(lambda: state["world"]))

    @app.get("/healthz", tags=["health"], response_model=DomeHealth)
    def healthz() -> DomeHealth:
        w = get_world()
        return DomeHealth(ok=True, scene=w.scene.name, emulator=w.positions is not None)

    @app.get("/v1/camera/info", tags=["camera"], response_model=CameraInfo)
    def camera_info() -> CameraInfo:
        return CameraInfo.model_validate(get_world().camera_info())

    @app.put("/v1/camera/exposure", tags=["camera"], dependencies=[Depends(auth)], response_model=ExposureState,
             responses=error_responses(401, 422))
    def set_exposure(body: ExposureRequest) -> ExposureState:
        w = get_world()
        w.exposure_ms = body.exposure_ms
        return ExposureState(exposure_ms=w.exposure_ms)

    def formats():  # a fresh Query per endpoint
        return Query("png", pattern="^(png|npy)$", description="png (8-bit RGB) or npy (uint8 H×W×3 array)")

    image_responses = {"content": {"image/png": {}, "application/octet-stream": {}},
                       "description": "the frame; metadata in the X-Lightdome-Frame header"}

    @app.post("/v1/camera/trigger", tags=["camera"], dependencies=[Depends(auth)],
              responses={503: {"description": "the frame was dropped, or the readout queue is full "
                                              "(Retry-After): trigger again"}})
    async def trigger() -> FrameMeta:
        """Expose one frame; answers when the exposure ends. Fetch the image with GET /v1/camera/frames/{index}."""
        # async: the exposure is a timer on the event loop, so the answer does not wait for a worker thread
        # to wake up and get the GIL back from the readout (which renders meanwhile)
        w = state["world"] or await run_in_threadpool(get_world)
        try:
            exposing = w.begin_exposure()
        except CameraBusy as exc:
            raise HTTPException(503, str(exc), headers={"Retry-After": "1"}) from exc
        left = w.exposure_left_s(exposing)
        if left > 0:
            await asyncio.sleep(left)
        try:
            return w.end_exposure(exposing)
        except DroppedFrame as exc:
            raise HTTPException(503, str(exc), headers={"Retry-After": "0"}) from exc

    @app.get("/v1/camera/frames/{index}", tags=["camera"], response_class=Response,
             responses={200: image_responses, 404: {"description": "not in the camera's frame buffer"},
                        503: {"description": "the readout was lost; expose again"},
                        504: {"description": "not read out within timeout_s"}})
    def fetch(index: int, format: str = formats(),
              timeout_s: float = Query(30.0, gt=0, le=300, description="how long to wait for the readout")
              ) -> Response:
        try:
            image, meta = get_world().fetch(index, timeout_s)
        except FrameNotFound as exc:
            raise HTTPException(404, str(exc)) from exc
        except DroppedFrame as exc:
            raise HTTPException(503, str(exc)) from exc
        except TimeoutError as exc:
            raise HTTPException(504, str(exc)) from exc
        return _image_response(image, meta, format)

    @app.post("/v1/camera/capture", tags=["camera"], response_class=Response, dependencies=[Depends(auth)],
              responses={200: image_responses, 503: {"description": "the frame was dropped; retry"}})
    def capture(format: str = formats()) -> Response:
        """Trigger and fetch in one call: answers with the image once it is read out."""
        w = get_world()
        try:
            image, meta = w.capture()
        except CameraBusy as exc:
            raise HTTPException(503, str(exc), headers={"Retry-After": "1"}) from exc
        except DroppedFrame as exc:
            raise HTTPException(503, str(exc), headers={"Retry-After": "0"}) from exc
        return _image_response(image, meta, format)

    @app.get("/v1/world", tags=["world"], response_model=WorldStatus)
    def world_status() -> WorldStatus:
        return get_world().status()

    @app.put("/v1/world/object", tags=["world"], dependencies=[Depends(auth)], response_model=WorldStatus,
             responses=error_responses(401, 422))
    def set_object(body: ObjectRequest) -> WorldStatus:
        w = get_world()
        w.object_present = body.present
        return w.status()

    @app.put("/v1/world/lamp", tags=["world"], dependencies=[Depends(auth)], response_model=WorldStatus,
             responses=error_responses(401, 422))
    def set_lamp(body: LampRequest) -> WorldStatus:
        w = get_world()
        w.lamp_on = body.on
        return w.status()

    @app.put("/v1/world/time_scale", tags=["world"], dependencies=[Depends(auth)], response_model=WorldStatus,
             responses=error_responses(401, 422, e422="not a number from 0 to 1000, or a malformed body"))
    def set_time_scale(body: TimeScaleRequest) -> WorldStatus:
        """Virtual seconds per real second for the camera's exposures and the servo emulator's moves (one
        value for both; 0 = instant). The rig service forwards its PUT /v1/rig/time_scale here."""
        w = get_world()
        w.set_time_scale(body.time_scale)
        return w.status()

    @app.put("/v1/faults/camera", tags=["faults"], dependencies=[Depends(auth)], response_model=WorldStatus,
             responses=error_responses(401, 422))
    def set_camera_faults(body: CameraFaults) -> WorldStatus:
        w = get_world()
        w.faults = body
        return w.status()

    @app.delete("/v1/faults", tags=["faults"], dependencies=[Depends(auth)], response_model=WorldStatus,
                responses=error_responses(401))
    def clear_faults() -> WorldStatus:
        w = get_world()
        w.faults = CameraFaults()
        return w.status()

    @app.post("/v1/scanner/scan", tags=["scanner"], response_class=Response, dependencies=[Depends(auth)],
              responses={200: {"content": {"application/octet-stream": {}}, "description": "PLY mesh, mm"}})
    def scan() -> Response:
        data, _ = get_world().scan()
        return Response(data, media_type="application/octet-stream")

    @app.get("/v1/scanner/truth", tags=["scanner"], response_model=ScanTruth)
    def scan_truth() -> ScanTruth:
        return ScanTruth.model_validate(get_world().scan()[1])

    return app


def _image_response(image: np.ndarray, meta: FrameMeta, format: str) -> Response:
    headers = {"X-Lightdome-Frame": meta.model_dump_json()}
    if format == "npy":
        buf = io.BytesIO()
        np.save(buf, image, allow_pickle=False)
        return Response(buf.getvalue(), media_type="application/octet-stream", headers=headers)
    import cv2

    ok, png = cv2.imencode(".png", image[..., ::-1])
    if not ok:
        raise HTTPException(500, "PNG encoding failed")
    return Response(png.tobytes(), media_type="image/png", headers=headers)


def run_dome(settings: DomeSettings, ready_file: str | None = None) -> None:
    """Start the emulator and serve the dome until SIGINT/SIGTERM; then stop the emulator."""
    import signal
    import socket

    import uvicorn

    from lightdome.sim.servos.control import default_control_path
    from lightdome.sim.servos.emulator import ServoEmulator

    def _exit(signum, frame):
        raise SystemExit(0)

    # A signal before uvicorn runs, or the one uvicorn re-raises after its graceful shutdown, becomes an
    # orderly exit, so that the emulator is stopped and its link removed (an inherited SIG_IGN too).
    signal.signal(signal.SIGTERM, _exit)
    signal.signal(signal.SIGINT, _exit)
    rig = RigConfig.load(settings.rig_config) if settings.rig_config else None
    world = DomeWorld(settings.scene, rig, time_scale=settings.time_scale, width=settings.width,
                      height=settings.height, seed=settings.seed, link=settings.link,
                      renderer=settings.renderer)
    ids = [world.rig.axes[a].id for a in AXIS_NAMES]
    emulator = ServoEmulator(ids=ids, time_scale=settings.time_scale)
    world.positions = emulator.present_positions
    world.emulator = emulator
    # Build meshes and textures, and render once (Open3D sets up its thread pool on the first raycast,
    # ~0.5 s holding the GIL), before announcing readiness: the first frame then costs what any frame does.
    world.renderer.render_pose(0.0, 0.0, 0.0, 0.0, width=8, height=8)
    try:
        emulator.start(settings.link, default_control_path(settings.link))
        # proto=IPPROTO_TCP matters: asyncio sets TCP_NODELAY on accepted connections only when the socket
        # says it is TCP; without it Nagle + delayed ACK add ~40 ms to every camera request.
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            sock.bind((settings.host, settings.port))
        except OSError as exc:
            raise SystemExit(f"error: cannot listen on {settings.host}:{settings.port}: {exc}") from exc
        sock.listen(64)
        host, port = sock.getsockname()[:2]
        url = f"http://{host}:{port}"
        info = {"url": url, "link": str(settings.link), "control": str(default_control_path(settings.link)),
                "scene": world.scene.name}
        if ready_file:
            tmp = Path(f"{ready_file}.tmp")
            tmp.write_text(json.dumps(info))
            tmp.replace(ready_file)
        print(f"lightdome sim dome: {json.dumps(info)}", flush=True)
        app = create_app(settings, world)
        server = uvicorn.Server(uvicorn.Config(app, log_level="warning", timeout_keep_alive=KEEP_ALIVE_S))
        server.run(sockets=[sock])
    except SystemExit as exc:
        if exc.code not in (0, None):
            raise
    finally:
        world.close()
        emulator.stop()
