"""Render request: camera, lamps, deformation. Shared by the render service and the simulator's truth."""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, field_validator, model_validator

MAX_PIXELS = 2048 * 2048


def _finite(v: list[float]) -> list[float]:
    if not all(math.isfinite(x) for x in v):
        raise ValueError("values must be finite numbers (no NaN or infinity)")
    return v


Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
MAX_COORD_MM = 1e6  # camera and lamp coordinates: within a kilometre (squares stay far from overflow)
BoundedVec3 = Annotated[list[Annotated[float, Field(ge=-MAX_COORD_MM, le=MAX_COORD_MM)]],
                        Field(min_length=3, max_length=3)]


def _nonzero(v: list[float]) -> list[float]:
    if math.hypot(*v) < 1e-9:
        raise ValueError("an axis needs a direction: its length must not be zero")
    return v


# deformation axes: any length (they are normalised) but bounded and not zero, so products stay finite
Axis = Annotated[BoundedVec3, AfterValidator(_nonzero)]
Factor = Annotated[float, Field(ge=-1000, le=1000)]
# colours: no negative light, and small enough that intensity × colour stays a float32 image
Colour = Annotated[list[Annotated[float, Field(ge=0, le=1000)]], Field(min_length=3, max_length=3)]
Unit3 = Annotated[list[Annotated[float, Field(ge=0, le=1)]], Field(min_length=3, max_length=3)]


class CameraSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    position: BoundedVec3 = Field(..., description="mm, object frame")
    look_at: BoundedVec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    up: BoundedVec3 = Field(default_factory=lambda: [0.0, 1.0, 0.0])
    fov_deg: float = Field(30.0, gt=0, lt=179)
    width: int = Field(512, ge=8, le=4096)
    height: int = Field(512, ge=8, le=4096)

    _fin = field_validator("position", "look_at", "up")(_finite)

    @model_validator(mode="after")
    def _check(self):
        if self.width * self.height > MAX_PIXELS:
            raise ValueError(f"image of {self.width}×{self.height} exceeds {MAX_PIXELS} pixels")
        d = [a - b for a, b in zip(self.look_at, self.position, strict=True)]
        norm = math.sqrt(sum(x * x for x in d))
        if norm < 1e-6:
            raise ValueError("camera position and look_at coincide")
        d = [x / norm for x in d]  # as the camera model does: forward normalised, then forward × up
        cross = [d[1] * self.up[2] - d[2] * self.up[1], d[2] * self.up[0] - d[0] * self.up[2],
                 d[0] * self.up[1] - d[1] * self.up[0]]
        if math.sqrt(sum(x * x for x in cross)) < 1e-9:
            raise ValueError("camera 'up' is parallel to the viewing direction")
        return self


class LightSpec(BaseModel):
    """A point lamp (``position``) or a distant lamp (``direction``, from the object towards the lamp).

    Intensity 1.0 is the dome's lamp as it lit the object during capture (for a point lamp: at the
    dome's lamp distance)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    position: BoundedVec3 | None = None
    direction: BoundedVec3 | None = None
    intensity: float = Field(1.0, ge=0, le=1000)
    color: Colour = Field(default_factory=lambda: [1.0, 1.0, 1.0])

    @model_validator(mode="after")
    def _one_kind(self):
        if (self.position is None) == (self.direction is None):
            raise ValueError("a light needs exactly one of 'position' (point lamp) or 'direction' (distant)")
        for v in (self.position, self.direction, self.color):
            if v is not None:
                _finite(v)
        if self.direction is not None and math.sqrt(sum(x * x for x in self.direction)) < 1e-9:
            raise ValueError("light direction must not be the zero vector")
        if not math.isfinite(self.intensity):
            raise ValueError("intensity must be finite")
        return self


class _Op(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class Bend(_Op):
    """Bend about ``axis`` through the object's centre by the total angle over its length."""

    op: Literal["bend"]
    angle_deg: float = Field(..., ge=-360, le=360)
    axis: Axis = Field(default_factory=lambda: [1.0, 0.0, 0.0])


class Twist(_Op):
    """Turn about ``axis`` by an angle growing linearly along it (total ``angle_deg`` over the length)."""

    op: Literal["twist"]
    angle_deg: float = Field(..., ge=-1080, le=1080)
    axis: Axis = Field(default_factory=lambda: [0.0, 1.0, 0.0])


class Taper(_Op):
    """Scale the cross-section linearly along ``axis`` from 1 at one end to ``factor`` at the other."""

    op: Literal["taper"]
    factor: float = Field(..., gt=0, le=10)
    axis: Axis = Field(default_factory=lambda: [0.0, 1.0, 0.0])


class Scale(_Op):
    op: Literal["scale"]
    factor: Annotated[list[Factor], Field(min_length=3, max_length=3)] | Factor = 1.0


class Vertices(_Op):
    """Replace vertex positions (object frame, mm) for the stored topology."""

    op: Literal["vertices"]
    positions: list[BoundedVec3] = Field(..., max_length=2_000_000)


DeformOp = Annotated[Bend | Twist | Taper | Scale | Vertices, Field(discriminator="op")]


class RenderOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    interpolation: Literal["shepard", "barycentric", "nearest"] = Field(
        "shepard", description="how residual coefficients are interpolated between captured directions: "
        "'shepard' (continuous k-nearest weights, default), 'barycentric' (Delaunay in 4-D, Shepard outside "
        "the hull), 'nearest' (nearest captured sample); see docs/render.md")
    model_only: bool = Field(False, description="Phong alone, without the residual eigen-textures")
    patch_borders: bool = Field(False, description="debug view: draw patch borders")
    shadows: bool = Field(True, description="synthesise cast shadows for the deformed pose")
    pixel_filter_px: float | None = Field(
        None, ge=0.0, le=8.0, description="standard deviation (pixels) of the Gaussian pixel filter applied to "
        "the shaded image (anti-aliasing of silhouettes and texture; 0: point samples at pixel centres). "
        "Default (null): 0.6 px, or two of the store's texels where they cover more pixels (a close-up shows "
        "the store's noise, not detail, below that scale; see docs/render.md)")


class RenderRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    camera: CameraSpec
    lights: list[LightSpec] = Field(..., min_length=1, max_length=16)
    falloff: Literal["inverse", "inverse_square", "none"] = "inverse"
    deformation: list[DeformOp] = Field(default_factory=list, max_length=32)
    background: Unit3 = Field(default_factory=lambda: [0.0, 0.0, 0.0], description="RGB in [0, 1]")
    options: RenderOptions = Field(default_factory=RenderOptions)
