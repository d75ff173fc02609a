"""Answers of the web gateway's own endpoints that the dashboard reads (docs/dashboard.md); the gateway
keeps ``GatewayHealth``, ``GatewayConfig`` and its request bodies beside its code."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field


class AuthCheck(BaseModel):
    """GET /api/auth/check: 200 when the bearer token is right, or when none is needed."""

    ok: Literal[True] = True
    token_required: bool


class ResidualHistogram(BaseModel):
    edges: list[float]
    counts: list[int]
    what: str


class IndexLayout(BaseModel):
    """Patches on a square grid in index order (the store has no usable patch centres)."""

    kind: Literal["index"]
    cols: int
    rows: int
    positions: list[list[int]] = Field(..., description="(column, row) per patch")


class CylindricalLayout(BaseModel):
    """Patches on an unwrapped texture layout: u = azimuth about +Y, v = height (top at 0)."""

    kind: Literal["cylindrical"]
    uv: list[list[float]] = Field(..., description="(u, v) in [0, 1] per patch")


class HemisphereCounts(BaseModel):
    theta_edges: list[float] = Field(..., description="degrees from the patch normal")
    phi_edges: list[float] = Field(..., description="degrees from the patch's t axis")
    counts: list[list[int]] = Field(..., description="valid samples per (θ, φ) bin")


class Coverage(BaseModel):
    light: HemisphereCounts
    view: HemisphereCounts


class QualityPictures(BaseModel):
    """GET /api/quality/{object}: per-patch data of a BTF store for the quality pictures. A part whose
    arrays the store lacks is left out (not null)."""

    status: str | None = Field(None, description="the store's attrs.status")
    residual_histogram: ResidualHistogram | None = None
    rank_per_patch: list[int] | None = None
    patch_layout: IndexLayout | CylindricalLayout | None = Field(None, discriminator="kind")
    coverage: Coverage | None = None
