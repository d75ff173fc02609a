"""The rig service's HTTP API (FastAPI), built by :func:`create_app`. Endpoints are listed in docs/rig.md.

Reads are open; everything that moves hardware or changes data needs ``Authorization: Bearer <token>``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json

from fastapi import Depends, FastAPI, Query, Request
from fastapi.responses import JSONResponse, Response
from pydantic import Field
from sse_starlette.sse import EventSourceResponse

from lightdome.common.observability import Delegate, instrument
from lightdome.common.security import install_guard, token_dependency
from lightdome.common.settings import ServiceSettings
from lightdome.hardware.errors import BusError, MoveTimeout, SoftLimitError
from lightdome.hardware.protocols import HardwareError
from lightdome.models.api import document_errors, error_responses
from lightdome.models.dome import TimeScaleRequest
from lightdome.models.plan import BUILTIN_PLANS, CapturePlan, PlanEstimate, builtin_plan, estimate_plan
from lightdome.models.rig_config import RigConfig
from lightdome.models.session import (
    EstopState,
    JogRequest,
    MeasuredPose,
    PlanRequest,
    RebootRequest,
    RebootResult,
    RigHealth,
    RigInfo,
    ServoInfo,
    SessionInfo,
    StartSession,
    StatusResponse,
    TorqueRequest,
    TorqueState,
)
from lightdome.rig.controller import Conflict, NotFound, RigController, Unavailable
from lightdome.rig.feed import TOKEN_PATTERN

NAME_PATH = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$"
MAX_WAIT_S = 30.0
SSE_WAKE_S = 5.0  # an idle event stream looks at its connection this often


class RigSettings(ServiceSettings):
    port: int = Field(8001, ge=0, le=65535)
    config: str | None = Field(None, description="rig configuration file (YAML/JSON); default: built-in sim")
    data_dir: str = Field("data/captures", description="where session stores <name>.zarr are written")


def create_app(settings: RigSettings | None = None, controller: RigController | None = None) -> FastAPI:
    """The rig service. The controller (bus, camera) starts with the app's lifespan, not here, so building
    the app for its OpenAPI document touches no hardware."""
    settings = settings or RigSettings(token=None)
    auth = Depends(token_dependency(settings.token))
    holder: dict[str, RigController] = {}

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        ctl = controller
        if ctl is None:
            cfg = RigConfig.load(settings.config) if settings.config else RigConfig()
            ctl = RigController(cfg, settings.data_dir)
        await asyncio.to_thread(ctl.start)
        holder["ctl"] = ctl
        try:
            yield
        finally:
            await asyncio.to_thread(ctl.stop)

    app = FastAPI(title="lightdome rig", version="1",
                  description="Rig controller: servos, camera, scanner and capture sessions.", lifespan=lifespan)
    install_guard(app, settings)  # Host, token, Origin and body size, before any body is read
    document_errors(app, 409, 503, 504)  # every status a route can answer, in the OpenAPI
    # /metrics: request metrics plus the controller's own (frames, moves, sessions), once it has started
    registry = instrument(app, "rig")
    registry.register(Delegate(lambda: holder["ctl"].metrics.registry if "ctl" in holder else None))

    def ctl() -> RigController:
        return holder["ctl"]

    # ---- errors -> 4xx with a message ----------------------------------------------------------------------
    def _err(status: int):
        async def handler(request: Request, exc: Exception):
            return JSONResponse({"detail": str(exc)}, status_code=status)
        return handler

    app.add_exception_handler(SoftLimitError, _err(422))
    app.add_exception_handler(ValueError, _err(422))
    app.add_exception_handler(NotFound, _err(404))
    app.add_exception_handler(Conflict, _err(409))
    app.add_exception_handler(BusError, _err(503))
    app.add_exception_handler(Unavailable, _err(503))
    app.add_exception_handler(MoveTimeout, _err(504))
    app.add_exception_handler(HardwareError, _err(409))  # servo fault, emergency stop in effect

    # ---- basics ------------------------------------------------------------------------------------------
    @app.get("/healthz", tags=["meta"], response_model=RigHealth)
    def healthz() -> RigHealth:
        c = holder.get("ctl")
        return RigHealth(ok=c is not None, estop=bool(c and c.driver.estopped), fault=c.fault if c else None)

    @app.get("/v1/rig", tags=["rig"], response_model=RigInfo)
    def rig_info() -> RigInfo:
        """The rig configuration (axes, soft limits, home, camera), and whether an emergency stop is on."""
        c = ctl()
        return RigInfo(config=c.config, state=c.rig_state(), estop=c.driver.estopped, fault=c.fault,
                       active_session=c.active.name if c.active else None)

    @app.put("/v1/rig/time_scale", tags=["rig"], dependencies=[auth], response_model=RigInfo,
             responses=error_responses(401, 409, 422, 503,
                                       e409="a session is active, or the rig has no simulated dome (the time "
                                            "scale exists only there)",
                                       e422="not a number from 0 to 1000, or a malformed body",
                                       e503="the simulated dome did not answer"))
    def set_time_scale(body: TimeScaleRequest) -> RigInfo:
        """Sim only: virtual seconds per real second (0 = instant, 1 = real time, 20 = twenty times faster)
        for the whole simulated stack: this rig's configuration, the dome's camera and its servo emulator.
        409 while a session is active (paused too), and on hardware."""
        ctl().set_time_scale(body.time_scale)
        return rig_info()

    # ---- servos --------------------------------------------------------------------------------------------
    @app.get("/v1/servos", tags=["servos"], response_model=list[ServoInfo],
             responses=error_responses(409, 503, e409="a servo fault or emergency stop"))
    def servos() -> list[ServoInfo]:
        """Every servo: present/goal position, moving, torque, temperature, voltage, hardware errors."""
        return ctl().servos(fresh=ctl().active is None)

    move_errors = error_responses(401, 409, 422, 503, 504,
                                  e409="a session is active, a servo fault, emergency stop (clear it with "
                                       "torque on) or torque off",
                                  e422="past a soft limit, or a malformed body", e504="the move timed out")

    @app.post("/v1/jog", tags=["servos"], dependencies=[auth], response_model=MeasuredPose,
              responses=move_errors)
    def jog(req: JogRequest) -> MeasuredPose:
        """Move some axes (degrees, absolute or relative to the commanded pose). 422 past a soft limit, 409
        during a session or while the emergency stop is in effect."""
        return MeasuredPose(measured=ctl().jog(req.pose, relative=req.relative))

    @app.post("/v1/home", tags=["servos"], dependencies=[auth], response_model=MeasuredPose,
              responses=move_errors)
    def home() -> MeasuredPose:
        """Move every axis to the configured home pose. 409 while the emergency stop is in effect."""
        return MeasuredPose(measured=ctl().home())

    @app.post("/v1/estop", tags=["servos"], dependencies=[auth], response_model=EstopState,
              responses=error_responses(401, 503))
    def estop() -> EstopState:
        """Emergency stop: torque off on every servo now; a running session fails. It stays in effect (rig
        state ``estopped``) until torque is turned on with POST /v1/torque."""
        ctl().emergency_stop()
        return EstopState()

    @app.post("/v1/torque", tags=["servos"], dependencies=[auth], response_model=TorqueState,
              responses=error_responses(401, 409, 422, 503))
    def torque(req: TorqueRequest) -> TorqueState:
        """Torque on (this clears an emergency stop) or off on every servo."""
        ctl().set_torque(req.on)
        return TorqueState(torque=req.on)

    @app.post("/v1/reboot", tags=["servos"], dependencies=[auth], response_model=RebootResult,
              responses=error_responses(401, 409, 422, 503))
    def reboot(req: RebootRequest | None = None) -> RebootResult:
        """Reboot servos (default: those with a hardware error), restore profiles and torque."""
        return RebootResult(rebooted=ctl().reboot(req.axes if req else None))

    # ---- plans ---------------------------------------------------------------------------------------------
    @app.get("/v1/plans", tags=["plans"], response_model=dict[str, str])
    def plans() -> dict[str, str]:
        """Built-in plans: name -> description."""
        return {n: p.get("description", "") for n, p in BUILTIN_PLANS.items()}

    @app.get("/v1/plans/{name}", tags=["plans"], response_model=CapturePlan,
             responses=error_responses(404, e404="no built-in plan of that name"))
    def plan(name: str) -> CapturePlan:
        try:
            return builtin_plan(name)
        except KeyError as exc:
            raise NotFound(str(exc.args[0])) from exc

    builtin_estimates: dict[str, PlanEstimate] = {}

    @app.get("/v1/plans/{name}/estimate", tags=["plans"], response_model=PlanEstimate,
             responses=error_responses(404, e404="no built-in plan of that name"))
    def builtin_estimate(name: str) -> PlanEstimate:
        """Frame count and modelled duration of a built-in plan on this rig: computed once, then cached, so it
        needs no token (the dashboard shows it before the first action)."""
        if name not in builtin_estimates:
            c = ctl()
            builtin_estimates[name] = estimate_plan(c.resolve_plan(name), c.config)
        return builtin_estimates[name]

    @app.post("/v1/plans/estimate", tags=["plans"], response_model=PlanEstimate, dependencies=[auth],
              responses=error_responses(401, 404, 422, e404="no built-in plan of that name"))
    def estimate(req: PlanRequest) -> PlanEstimate:
        """Frame count and modelled duration of a plan (built-in name or inline, at most 20,000 poses) on this
        rig. Needs the token: ordering an inline plan costs CPU (linear in the pose count above 400 poses)."""
        c = ctl()
        p = c.resolve_plan(req.plan)
        return estimate_plan(p, c.config)

    # ---- sessions ------------------------------------------------------------------------------------------
    session_action_errors = error_responses(401, 404, 409, 422, e404="no such session",
                                            e409="the session's state does not allow it")
    png_errors = error_responses(404, 422, e404="no such session, or that image is not written yet")
    @app.post("/v1/sessions", tags=["sessions"], status_code=201, dependencies=[auth], response_model=SessionInfo,
              responses=error_responses(401, 404, 409, 422, e404="no built-in plan of that name",
                                        e409="a session is active, or the name exists"))
    def start_session(req: StartSession) -> SessionInfo:
        """Start a capture session (409 if one is active or the name exists)."""
        return ctl().start_session(req.name, req.plan, req.exposure_ms)

    @app.get("/v1/sessions", tags=["sessions"], response_model=list[SessionInfo])
    def list_sessions() -> list[SessionInfo]:
        return ctl().list_sessions()

    @app.get("/v1/sessions/{name}", tags=["sessions"], response_model=SessionInfo,
             responses=error_responses(404, 422, e404="no such session"))
    def get_session(name: str = _name()) -> SessionInfo:
        return ctl().session_info(name)

    @app.post("/v1/sessions/{name}/pause", tags=["sessions"], dependencies=[auth], response_model=SessionInfo,
              responses=session_action_errors)
    def pause(name: str = _name()) -> SessionInfo:
        """Pause after the current frame."""
        return ctl().pause(name)

    @app.post("/v1/sessions/{name}/resume", tags=["sessions"], dependencies=[auth], response_model=SessionInfo,
              responses=session_action_errors)
    def resume(name: str = _name()) -> SessionInfo:
        """Resume a paused session, or continue a failed/aborted/interrupted one from its store."""
        return ctl().resume_session(name)

    @app.post("/v1/sessions/{name}/abort", tags=["sessions"], dependencies=[auth], response_model=SessionInfo,
              responses=session_action_errors)
    def abort(name: str = _name()) -> SessionInfo:
        """Abort after the current frame; written frames stay."""
        return ctl().abort(name)

    @app.get("/v1/sessions/{name}/thumbnail", tags=["sessions"], response_class=Response,
             responses={200: {"content": {"image/png": {}}}, **png_errors})
    def latest_thumbnail(name: str = _name()) -> Response:
        """Latest frame as a small PNG; header X-Frame-Index says which."""
        i, png = ctl().latest_thumbnail(name)
        return Response(png, media_type="image/png", headers={"X-Frame-Index": str(i)})

    @app.get("/v1/sessions/{name}/frames/{index}/image", tags=["sessions"], response_class=Response,
             responses={200: {"content": {"image/png": {}}}, **png_errors})
    def frame_image(index: int, name: str = _name()) -> Response:
        return Response(ctl().frame_png(name, index), media_type="image/png")

    @app.get("/v1/sessions/{name}/frames/{index}/thumbnail", tags=["sessions"], response_class=Response,
             responses={200: {"content": {"image/png": {}}}, **png_errors})
    def frame_thumbnail(index: int, name: str = _name()) -> Response:
        return Response(ctl().frame_png(name, index, thumbnail=True), media_type="image/png")

    @app.get("/v1/sessions/{name}/backgrounds/{index}/image", tags=["sessions"], response_class=Response,
             responses={200: {"content": {"image/png": {}}}, **png_errors})
    def background_image(index: int, name: str = _name()) -> Response:
        return Response(ctl().background_png(name, index), media_type="image/png")

    # ---- live status -----------------------------------------------------------------------------------------
    token_query = {"pattern": TOKEN_PATTERN, "description": "change token of the last status you have "
                   "('<epoch>-<counter>'); '0' or a token of another epoch: everything"}

    @app.get("/v1/status", tags=["status"], response_model=StatusResponse, responses=error_responses(422))
    async def status(since: str = Query("0", **token_query),
                     wait: float = Query(0.0, ge=0, le=MAX_WAIT_S,
                                         description="seconds to wait for a change (long poll)")
                     ) -> StatusResponse:
        """Everything that changed after token ``since`` (all of it for since=0 or a token from before a
        restart). With ``wait`` the call returns as soon as something changes, or after ``wait`` seconds
        with ``changed: []``."""
        c = ctl()
        after = c.feed.counter_of(since)
        if wait:
            await c.feed.wait_async(after, wait)
        counter = c.feed.counter
        changed = c.feed.changed_since(after)
        out = StatusResponse(token=c.feed.token_of(counter), changed=changed)
        if "servos" in changed:
            out.servos = c.servos(fresh=False)
        if "session" in changed:
            s = c.active or (c.sessions[max(c.sessions, key=lambda n: c.sessions[n].started_at)]
                             if c.sessions else None)
            out.session = s.info() if s else None
        if "sessions" in changed:
            out.sessions = c.list_sessions()
        if "estop" in changed:
            out.estop = c.driver.estopped
        return out

    @app.get("/v1/events", tags=["status"], response_class=EventSourceResponse,
             responses={200: {"content": {"text/event-stream": {}},
                              "description": "server-sent events; each one's data is a RigEvent's data"},
                        **error_responses(422)})
    async def events(request: Request, since: str | None = Query(None, **token_query)) -> EventSourceResponse:
        """Server-sent events: ``progress`` (frame i/N, pose, ETA), ``state``, ``servos``, ``fault``,
        ``estop``. Each event's id is its change token; reconnect with Last-Event-ID (or ?since=). A token
        of another epoch (the service restarted) replays the new process's log from its start."""
        c = ctl()
        token = since if since is not None else request.headers.get("last-event-id")
        cursor = c.feed.counter_of(token) if token is not None else c.feed.counter

        async def stream():
            nonlocal cursor
            while not await request.is_disconnected():
                for counter, kind, data in c.feed.events_since(cursor):
                    cursor = counter
                    yield {"event": kind, "id": c.feed.token_of(counter), "data": json.dumps(data)}
                await c.feed.wait_async(cursor, SSE_WAKE_S)

        return EventSourceResponse(stream(), ping=15)

    return app


def _name():
    from fastapi import Path as PathParam

    return PathParam(..., pattern=NAME_PATH, description="session name")

