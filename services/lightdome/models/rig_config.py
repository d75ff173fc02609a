"""Rig configuration file (YAML or JSON): serial bus, axis mapping, soft limits, camera, lamp."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, model_validator

TICKS_PER_REV = 4096  # X-series: 0.088° per tick
CENTER_TICK = 2048
VELOCITY_UNIT_RPM = 0.229  # Profile Velocity unit
ACCELERATION_UNIT_RPM2 = 214.577  # Profile Acceleration unit (rev/min²)
UNLIMITED_VELOCITY_RPM = 46.0  # XM430-W350 no-load speed at 12 V, used when Profile Velocity is 0


# 0 (instant) or at least 0.01: a positive scale near 0 would make one exposure or move last for ever
TimeScale = Annotated[Annotated[float, Field(ge=0.01, le=1000)] | Literal[0], Field(
    description="virtual seconds per real second of the simulated dome: 0 (instant) or 0.01 to 1000 "
    "(1 = real time, 20 = twenty times faster)")]


def wall_seconds(modelled_s: float, time_scale: float) -> float:
    """Real seconds that ``modelled_s`` of virtual time take at ``time_scale`` (virtual s per real s; 0 = instant)."""
    return modelled_s / time_scale if time_scale > 0 else 0.0


def profile_move_time_s(delta_ticks: float, profile_velocity: int, profile_acceleration: int) -> float:
    """Duration of a velocity-based trapezoidal profile move (e-Manual: t1 = 64·V/A ms, t2 = 64·Δ/V ms).

    Falls back to a triangular profile when the move is too short to reach the profile velocity.
    """
    d = abs(float(delta_ticks))
    if d == 0:
        return 0.0
    rpm = profile_velocity * VELOCITY_UNIT_RPM if profile_velocity > 0 else UNLIMITED_VELOCITY_RPM
    v = rpm * TICKS_PER_REV / 60.0  # ticks/s
    if profile_acceleration <= 0:
        return d / v
    a = profile_acceleration * ACCELERATION_UNIT_RPM2 * TICKS_PER_REV / 3600.0  # ticks/s²
    t_acc = v / a
    if d >= v * t_acc:  # reaches the profile velocity: accelerate, cruise, decelerate
        return d / v + t_acc
    return 2.0 * math.sqrt(d / a)


class AxisConfig(BaseModel):
    """One rotation axis driven by one servo. angle = direction·(ticks − 2048)·360/4096 + offset."""

    model_config = ConfigDict(extra="forbid")
    id: int = Field(..., ge=0, le=252, description="Dynamixel ID of the servo")
    offset_deg: float = Field(0.0, description="axis angle at the servo's centre tick 2048")
    direction: Literal[1, -1] = Field(1, description="+1 if the servo turns the axis positively")
    min_deg: float = Field(-180.0, description="soft limit, checked before anything is sent")
    max_deg: float = Field(180.0)
    profile_velocity: int = Field(200, ge=0, le=32767, description="units of 0.229 rpm; 0 = unlimited")
    profile_acceleration: int = Field(50, ge=0, le=32767, description="units of 214.577 rev/min²")
    tolerance_deg: float = Field(0.5, gt=0, description="a move is done when |present−goal| ≤ this")

    @model_validator(mode="after")
    def _limits_ordered(self):
        if self.min_deg >= self.max_deg:
            raise ValueError(f"min_deg ({self.min_deg}) must be below max_deg ({self.max_deg})")
        return self

    def deg_to_ticks(self, deg: float) -> int:
        return int(round(CENTER_TICK + self.direction * (deg - self.offset_deg) * TICKS_PER_REV / 360.0))

    def ticks_to_deg(self, ticks: int) -> float:
        return self.direction * (ticks - CENTER_TICK) * 360.0 / TICKS_PER_REV + self.offset_deg

    def move_time_s(self, from_deg: float, to_deg: float) -> float:
        """Modelled duration (real time) of a move of this axis with its configured profile."""
        return profile_move_time_s(abs(to_deg - from_deg) * TICKS_PER_REV / 360.0,
                                   self.profile_velocity, self.profile_acceleration)

    def within_limits(self, deg: float) -> bool:
        return math.isfinite(deg) and self.min_deg <= deg <= self.max_deg


class SerialConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    port: str = Field("/tmp/lightdome-servos", description="serial device (or the emulator's pty link)")
    baud: int = Field(1_000_000, gt=0)
    protocol: Literal[2.0] = 2.0


class CameraConfig(BaseModel):
    """Where frames come from: the simulated dome over HTTP, an OpenCV device, or a synthetic pattern."""

    model_config = ConfigDict(extra="forbid")
    kind: Literal["sim", "opencv", "synthetic"] = Field(
        "sim", description="sim: the `lightdome sim dome` process at `url`; opencv: a local device; "
                           "synthetic: a built-in test pattern with modelled exposure time (no dome needed)")
    url: str = Field("http://127.0.0.1:8310", description="sim: base URL of the simulated dome")
    device: int | str = Field(0, description="opencv: device index or path")
    width: int = Field(64, ge=8, le=8192, description="synthetic/opencv: image width in pixels")
    height: int = Field(48, ge=8, le=8192, description="synthetic/opencv: image height in pixels")
    fov_deg: float = Field(30.0, gt=0, lt=179, description="synthetic/opencv: horizontal field of view")
    exposure_ms: float = Field(50.0, gt=0, le=60_000, description="default exposure time")


class ScannerConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    kind: Literal["sim", "none"] = Field("sim", description="sim: the simulated dome's range scanner")
    url: str = Field("http://127.0.0.1:8310", description="sim: base URL of the simulated dome")


class PlatformConfig(BaseModel):
    """The platform the object stands on: a disc on a post under the object, turning with it (mm).

    Processing treats it as an occluder and a shadow caster in every frame, so that texels it hides (the
    middle of a base) are never-seen holes to fill rather than fits of the disc's own colour. The disc's
    top lies ``gap_mm`` below the object's lowest point, centred on the turntable's axis."""

    model_config = ConfigDict(extra="forbid")
    disc_radius_mm: float = Field(..., ge=0, le=10_000)
    disc_thickness_mm: float = Field(4.0, gt=0, le=10_000)
    post_radius_mm: float = Field(0.0, ge=0, le=10_000)
    post_length_mm: float = Field(0.0, ge=0, le=100_000)
    gap_mm: float = Field(0.0, ge=0, le=10_000, description="space between the object's bottom and the disc")


def _default_axes() -> dict[str, AxisConfig]:
    return {
        "alpha": AxisConfig(id=1, min_deg=-180, max_deg=180),
        "beta": AxisConfig(id=2, min_deg=-90, max_deg=90),
        "gamma": AxisConfig(id=3, min_deg=-180, max_deg=180),
        "lambda": AxisConfig(id=4, min_deg=-5, max_deg=175),
    }


class RigConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = "sim-dome"
    mode: Literal["sim", "hardware"] = "sim"
    serial: SerialConfig = Field(default_factory=SerialConfig)
    axes: dict[Literal["alpha", "beta", "gamma", "lambda"], AxisConfig] = Field(default_factory=_default_axes)
    camera_distance_mm: float = Field(600.0, gt=0)
    lamp_distance_mm: float = Field(800.0, gt=0)
    lamp_intensity: float = Field(1.0, ge=0)
    camera: CameraConfig = Field(default_factory=CameraConfig)
    scanner: ScannerConfig = Field(default_factory=ScannerConfig)
    platform: PlatformConfig | None = Field(
        None, description="the platform under the object (hardware: measure it once); None: unknown, nothing "
        "is treated as hidden by it. In sim mode the simulated dome reports its own.")
    home: dict[Literal["alpha", "beta", "gamma", "lambda"], float] = Field(
        default_factory=lambda: {"alpha": 0.0, "beta": 0.0, "gamma": 0.0, "lambda": 30.0},
        description="pose (degrees) that `home` moves to")
    time_scale: TimeScale = Field(1.0, description="sim only: the dome's virtual seconds per real second (1 = "
                                  "real time, 10 = ten times faster, 0 = instant; else at least 0.01); the "
                                  "driver scales its move timeouts by it")
    move_timeout_margin_s: float = Field(2.0, gt=0, description="extra seconds a move may take beyond its "
                                         "modelled duration before it is a timeout")

    @model_validator(mode="after")
    def _all_axes_unique(self):
        missing = {"alpha", "beta", "gamma", "lambda"} - set(self.axes)
        if missing:
            raise ValueError(f"axes missing from the rig configuration: {sorted(missing)}")
        ids = [a.id for a in self.axes.values()]
        if len(set(ids)) != len(ids):
            raise ValueError(f"two axes share a servo ID: {ids}")
        for axis, deg in self.home.items():
            if not self.axes[axis].within_limits(deg):
                raise ValueError(f"home {axis}={deg}° is outside its soft limits "
                                 f"[{self.axes[axis].min_deg}, {self.axes[axis].max_deg}]")
        return self

    @classmethod
    def load(cls, path: str | Path) -> RigConfig:
        text = Path(path).read_text()
        data = yaml.safe_load(text) if str(path).endswith((".yaml", ".yml")) else __import__("json").loads(text)
        return cls.model_validate(data or {})
