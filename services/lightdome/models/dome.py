"""Answers of the simulated dome's HTTP API that are not its own world models (``lightdome.sim.dome_world``
keeps ``FrameMeta``, ``WorldStatus`` and ``CameraFaults`` beside the code that fills them)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from lightdome.models.rig_config import PlatformConfig, TimeScale
from lightdome.models.scene import Scene


class DomeHealth(BaseModel):
    """GET /healthz of the dome."""

    ok: bool
    scene: str
    emulator: bool = Field(..., description="the servo emulator runs on the dome's link")


class LampInfo(BaseModel):
    distance_mm: float
    intensity: float
    falloff: Literal["inverse", "inverse_square", "none"]


class CameraInfo(BaseModel):
    """GET /v1/camera/info: the pinhole camera (``core.camera.PinholeCamera.to_dict``), lamp and scene."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    R_wc: list[list[float]] = Field(..., description="world-from-camera rotation, 3×3")
    t_wc: list[float] = Field(..., description="camera centre in the world, mm")
    model: str
    exposure_ms: float
    lamp: LampInfo
    platform: PlatformConfig | None = Field(None, description="the platform under the object, as a rig "
                                            "configuration describes it (None: no platform)")
    scene: str
    scene_json: Scene


class ExposureState(BaseModel):
    """PUT /v1/camera/exposure."""

    exposure_ms: float


class TimeScaleRequest(BaseModel):
    """PUT /v1/world/time_scale (the dome) and PUT /v1/rig/time_scale (the rig, which forwards it)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    time_scale: TimeScale = Field(..., description="virtual seconds per real second of the simulated dome "
                                  "(1 = real time, 20 = twenty times faster, 0 = instant; else 0.01 to 1000): "
                                  "the bounds of the rig configuration's time_scale")


class ScanTruth(BaseModel):
    """GET /v1/scanner/truth: the scanner's true transform, what ``<scan>.truth.json`` holds."""

    scan_from_object: list[list[float]] = Field(..., description="4×4, p_scan = R @ p_object + t, mm")
    object_from_scan: list[list[float]]
    convention: str
    noise_mm: float
    n_vertices: int
    n_faces: int
