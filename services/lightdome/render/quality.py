"""``GET /v1/objects/{id}/quality``: data for the dashboard's quality pictures, read from a BTF store
(docs/stores.md) through :class:`~lightdome.stores.btf.BTFStore`.

The job's quality report (``attrs.quality``) holds averages; the pictures need per-patch values:
a histogram of the per-patch RMS residual error, the PCA rank of each patch placed on a texture layout,
and how densely the captured samples cover the local view and light hemispheres. All of it comes from
arrays every BTF store has; a part whose arrays the store lacks is left out. An array that cannot be read
raises :class:`~lightdome.stores.damage.DamagedStore` naming the store and the array.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import BaseModel, Field

from lightdome.stores.btf import BTFStore

THETA_EDGES = list(range(0, 91, 10))  # degrees from the patch normal
PHI_EDGES = list(range(-180, 181, 15))  # degrees from the patch's t axis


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
    """GET /v1/objects/{id}/quality: per-patch data of a BTF store for the quality pictures. A part whose
    arrays the store lacks is left out (not null)."""

    status: str | None = Field(None, description="the store's attrs.status")
    residual_histogram: ResidualHistogram | None = None
    rank_per_patch: list[int] | None = None
    patch_layout: IndexLayout | CylindricalLayout | None = Field(None, discriminator="kind")
    coverage: Coverage | None = None


def _array(store: BTFStore, name: str) -> np.ndarray | None:
    """``name`` as a numpy array (quantised arrays as their values), None where the store has none."""
    return np.asarray(store._a(name)) if store.has(name) else None


def _coverage(theta: np.ndarray, phi: np.ndarray) -> dict:
    phi = (np.asarray(phi, float) + 180.0) % 360.0 - 180.0
    counts, _, _ = np.histogram2d(np.clip(theta, 0, 90), phi, bins=[THETA_EDGES, PHI_EDGES])
    return {"theta_edges": THETA_EDGES, "phi_edges": PHI_EDGES, "counts": counts.astype(int).tolist()}


def _layout(centres: np.ndarray | None, n: int) -> dict:
    """Patch positions on an unwrapped (cylindrical) texture layout: u = azimuth about +Y, v = height.

    Objects of the dome turn about +Y (docs/conventions), so this keeps neighbouring patches together.
    Without centres the patches go on a square grid in index order."""
    if centres is None or len(centres) != n or not np.isfinite(centres).all():
        cols = max(1, math.ceil(math.sqrt(n)))
        return {"cols": cols, "rows": max(1, math.ceil(n / cols)),
                "positions": [[i % cols, i // cols] for i in range(n)], "kind": "index"}
    az = (np.arctan2(centres[:, 0], centres[:, 2]) + np.pi) / (2 * np.pi)
    y = centres[:, 1]
    span = float(y.max() - y.min()) or 1.0
    v = 1.0 - (y - y.min()) / span  # top of the object at the top of the picture
    return {"uv": np.stack([np.clip(az, 0, 1), np.clip(v, 0, 1)], 1).round(4).tolist(), "kind": "cylindrical"}


def quality_pictures(store: BTFStore | str) -> dict:
    """Residual histogram, rank per patch with layout, and hemisphere coverage of one BTF store (or its
    URL); :class:`~lightdome.stores.btf.NotABTFStore` or ``DamagedStore`` where it cannot be read."""
    g = store if isinstance(store, BTFStore) else BTFStore.open(str(store))
    out: dict = {"status": g.attrs.get("status")}
    rank = _array(g, "pca/rank")
    n_valid = _array(g, "quality/n_valid_samples")
    used = n_valid > 0 if n_valid is not None else None
    rms = _array(g, "quality/rms_error")
    if rms is not None:
        vals = rms[used] if used is not None else rms
        vals = vals[np.isfinite(vals)]
        top = float(max(1.0, np.ceil(vals.max()))) if vals.size else 1.0
        counts, edges = np.histogram(vals, bins=20, range=(0.0, top))
        out["residual_histogram"] = {"edges": np.asarray(edges, float).round(3).tolist(), "counts": counts.tolist(),
                                     "what": "RMS residual error per patch, 8-bit units"}
    if rank is not None:
        out["rank_per_patch"] = rank.astype(int).tolist()
        out["patch_layout"] = _layout(_array(g, "patches/centre"), len(rank))
    dirs, valid = _array(g, "samples/dirs"), _array(g, "samples/valid")
    if dirs is not None and valid is not None:
        d = dirs[valid.astype(bool)]
        out["coverage"] = {"light": _coverage(d[:, 0], d[:, 1]), "view": _coverage(d[:, 2], d[:, 3])}
    return out
