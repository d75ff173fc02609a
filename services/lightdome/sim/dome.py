"""``lightdome sim dome``: the whole physical world in one process.

* the servo emulator (``lightdome.sim.servos.emulator.ServoEmulator``) on a pty link, in-process, with its
  control socket at ``<link>.ctl``;
* an HTTP server (127.0.0.1 by default) for the simulated camera and range scanner and the world's state:
  the camera renders the scene at the servos' *present* positions (ticks → degrees through the rig
  configuration), adds noise and saturation and takes its exposure time (scaled by ``time_scale``).

The world itself (settings, scene, camera exposure and readout, lamp, faults) is
``lightdome.sim.dome_world.DomeWorld``; this module is its HTTP app and the process around it.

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
``POST /v1/truth``                     token  ``{scene?, request: RenderRequest}``: the simulator's exact
                                              PNG (``lightdome sim truth`` in a subprocess, one at a time:
                                              503 + ``Retry-After`` meanwhile); ``?alpha=true`` RGBA;
                                              ``scene`` a built-in name, never a path
                                              (:mod:`lightdome.sim.dome_truth`)
=====================================  =====  ===========================================================
"""

from __future__ import annotations

import asyncio
import io
import json
import logging
from pathlib import Path

import numpy as np
from fastapi import Depends, FastAPI, HTTPException, Query, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, ConfigDict, Field

from lightdome.common.observability import instrument
from lightdome.common.security import install_guard, token_dependency
from lightdome.common.settings import KEEP_ALIVE_S
from lightdome.models.api import document_errors, error_responses
from lightdome.models.dome import CameraInfo, DomeHealth, ExposureState, ScanTruth, TimeScaleRequest
from lightdome.models.rig_config import RigConfig
from lightdome.sim.dome_truth import TruthRequest, add_truth_route
from lightdome.sim.dome_world import (
    AXIS_NAMES,
    MAX_PENDING_READOUTS,
    CameraBusy,
    CameraFaults,
    DomeSettings,
    DomeWorld,
    DroppedFrame,
    FrameMeta,
    FrameNotFound,
    WorldStatus,
)

# the world and its settings live in lightdome.sim.dome_world; these are imported from here too (tests)
__all__ = ["MAX_PENDING_READOUTS", "DomeSettings", "DomeWorld", "TruthRequest", "create_app", "run_dome"]

log = logging.getLogger(__name__)


# ---- the HTTP app's request bodies -------------------------------------------------------------------

class ExposureRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    exposure_ms: float = Field(..., gt=0, le=10000)


class ObjectRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    present: bool


class LampRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    on: bool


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
    registry = instrument(app, "dome")
    registry.register(_WorldCollector(lambda: state["world"]))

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

    add_truth_route(app, settings, auth, registry)  # POST /v1/truth: ground truth for the dashboard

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
