"""Capture session contracts: requests, states, progress events and the rig service's API bodies."""

from __future__ import annotations

from enum import StrEnum
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from lightdome.models.plan import CapturePlan, PlanEstimate
from lightdome.models.rig_config import RigConfig

# Same rule as lightdome.common.security.NAME_PATTERN (models may not import common): names become paths.
SESSION_NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$"



class SessionState(StrEnum):
    """running → (pausing → paused → running)* → (aborting →) finished. The values are the JSON strings."""

    IDLE = "idle"
    RUNNING = "running"
    PAUSING = "pausing"
    PAUSED = "paused"
    ABORTING = "aborting"
    FINISHED = "finished"


class RigState(StrEnum):
    """What the rig as a whole can do now (``GET /v1/rig``)."""

    READY = "ready"          # torque on, no session: jog, home and start are open
    CAPTURING = "capturing"  # a session is active (paused included)
    ESTOPPED = "estopped"    # emergency stop latched until torque on (POST /v1/torque {"on": true})
    FAULT = "fault"          # a servo reports a hardware error (POST /v1/reboot)


ExitStatus = Literal["success", "abort", "fail"]
AxisName = Literal["alpha", "beta", "gamma", "lambda"]


class StartSession(BaseModel):
    """POST /v1/sessions: start a capture into ``<data_dir>/<name>.zarr``."""

    model_config = ConfigDict(extra="forbid")
    name: str = Field(..., pattern=SESSION_NAME_PATTERN,
                      description="session name (1-64 letters, digits, '.', '_', '-'); the store is "
                                  "<data_dir>/<name>.zarr")
    plan: str | CapturePlan = Field(..., description="a built-in plan name or an inline plan")
    exposure_ms: float | None = Field(None, gt=0, le=60_000)

    @field_validator("name")
    @classmethod
    def _no_dotdot(cls, v: str) -> str:
        if ".." in v:
            raise ValueError("session name must not contain '..'")
        return v


class PlanRequest(BaseModel):
    """POST /v1/plans/estimate."""

    model_config = ConfigDict(extra="forbid")
    plan: str | CapturePlan


class Progress(BaseModel):
    frame: int = Field(..., description="frames written so far")
    total: int
    backgrounds_done: int = 0
    backgrounds_total: int = 0
    pose: dict[str, float] | None = Field(None, description="measured pose of the latest frame, degrees")
    eta_s: float | None = Field(None, description="modelled time to finish (scaled by the time scale)")
    elapsed_s: float = 0.0
    move_s: float = Field(0.0, description="wall time spent in servo moves so far")
    camera_s: float = Field(0.0, description="wall time spent waiting for the camera so far")
    latest_frame: int | None = None
    thumbnail_url: str | None = Field(None, description="path of the latest frame's thumbnail (PNG)")


class SessionInfo(BaseModel):
    name: str
    state: SessionState
    exit_status: ExitStatus | None = None
    reason: str | None = None
    plan: str
    store: str
    progress: Progress
    estimate: PlanEstimate | None = None
    started_at: float | None = None
    finished_at: float | None = None


class ServoInfo(BaseModel):
    axis: AxisName
    id: int
    present_position_deg: float
    goal_position_deg: float
    moving: bool
    torque_enabled: bool
    present_velocity_dps: float
    present_current_ma: float
    temperature_c: float
    voltage_v: float
    hardware_error: int
    hardware_error_names: list[str]
    min_deg: float
    max_deg: float


class JogRequest(BaseModel):
    """POST /v1/jog: move some axes to absolute angles (or by ``relative`` offsets)."""

    model_config = ConfigDict(extra="forbid")
    pose: dict[AxisName, float] = Field(..., min_length=1)
    relative: bool = False


class RebootRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    axes: list[AxisName] | None = Field(None, description="default: the servos with a fault, else all")


class TorqueRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    on: bool


class StatusResponse(BaseModel):
    """GET /v1/status: ``token`` to pass back as ``since``; only sections changed after it are filled."""

    token: str = Field(..., description="'<epoch>-<counter>'; a token of another epoch (the rig service "
                                        "restarted) is answered with everything, like since=0")
    changed: list[str]
    servos: list[ServoInfo] | None = None
    session: SessionInfo | None = None
    sessions: list[SessionInfo] | None = None
    estop: bool | None = None


class Event(BaseModel):
    """One server-sent event on /v1/events: ``type`` is the SSE event name, ``data`` its JSON body."""

    type: Literal["progress", "state", "servos", "fault", "estop"]
    token: str = Field(..., description="the event's change token, '<epoch>-<counter>' (its SSE id)")
    data: dict


# ---- rig service answers (docs/rig.md, HTTP API) ------------------------------------------------------------


class RigHealth(BaseModel):
    """GET /healthz of the rig service."""

    ok: bool = Field(..., description="the controller has started (bus, camera and scanner open)")
    service: Literal["rig"] = "rig"
    estop: bool
    fault: str | None = Field(None, description="the latest servo fault, until a reboot clears it")


class RigInfo(BaseModel):
    """GET /v1/rig."""

    config: RigConfig
    state: RigState = Field(RigState.READY, description="estopped stays until torque is turned on again")
    estop: bool
    fault: str | None = None
    active_session: str | None = Field(None, description="name of the session running now, if any")


class MeasuredPose(BaseModel):
    """POST /v1/jog and /v1/home: the pose the driver read back at the end of the move."""

    measured: dict[AxisName, float] = Field(..., description="degrees per axis")


class EstopState(BaseModel):
    """POST /v1/estop."""

    estop: Literal[True] = True


class TorqueState(BaseModel):
    """POST /v1/torque."""

    torque: bool


class RebootResult(BaseModel):
    """POST /v1/reboot."""

    rebooted: list[AxisName]
