"""Pure maths of the render service: patch grids, frames after deformation, Phong and texel lookup.

Everything here is numpy; the render service (``lightdome.render``) wires it to the store, pyrender and
the ray caster.

Patch grid
    The texels of patch p form an S×S grid; texel (i, j) has centre ``texel_position[p, i, j]``. A least
    squares affine fit ``x ≈ o + i·du + j·dv`` of those centres gives each patch a parametrisation that is
    independent of how the pipeline chose its uv origin and axes: a surface point x maps to the
    continuous grid coordinate (i, j) = G·(x − o), with G the pseudo-inverse of [du dv].
Frames after deformation
    Tangent vectors follow the deformation's Jacobian J, estimated per patch from the grid fits of the
    undeformed and deformed texel centres (J maps du, dv and their unit normal to the deformed ones). The
    patch frame's t is mapped by J and made orthogonal to the new normal; the normal is mapped by J's
    inverse transpose. A rigid motion of the mesh therefore turns the frames exactly with it.
"""

from __future__ import annotations

import numpy as np

from .conventions import normalize


def fit_patch_grids(texel_position: np.ndarray, texel_ok: np.ndarray):
    """Affine grid fit per patch: ``x ≈ o + i·du + j·dv``.

    ``texel_position`` (P, S, S, 3), ``texel_ok`` (P, S, S) bool (texels on the surface). Returns
    ``o, du, dv`` (P, 3) each; patches with fewer than 3 good texels get a degenerate (zero) fit.
    """
    P, S, _, _ = texel_position.shape
    ii, jj = np.meshgrid(np.arange(S, dtype=float), np.arange(S, dtype=float), indexing="ij")
    A = np.stack([np.ones(S * S), ii.ravel(), jj.ravel()], axis=1)  # (T, 3)
    X = texel_position.reshape(P, S * S, 3).astype(np.float64)
    W = texel_ok.reshape(P, S * S).astype(np.float64)
    AtWA = np.einsum("pt,ta,tb->pab", W, A, A)  # (P, 3, 3)
    AtWX = np.einsum("pt,ta,ptc->pac", W, A, X)  # (P, 3, 3)
    good = W.sum(axis=1) >= 3
    AtWA[~good] = np.eye(3)
    coef = np.linalg.solve(AtWA + 1e-9 * np.eye(3), AtWX)
    coef[~good] = 0.0
    return coef[:, 0], coef[:, 1], coef[:, 2]


def grid_inverse(du: np.ndarray, dv: np.ndarray) -> np.ndarray:
    """(P, 2, 3) pseudo-inverse G of [du dv]: grid coordinates (i, j) = G·(x − o)."""
    B = np.stack([du, dv], axis=-1)  # (P, 3, 2)
    BtB = np.einsum("pka,pkb->pab", B, B) + 1e-12 * np.eye(2)
    return np.linalg.solve(BtB, np.swapaxes(B, 1, 2))


def minimal_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(…, 3, 3) smallest rotation(s) taking unit vector(s) a to b (identity where a = -b or degenerate)."""
    a = normalize(a)
    b = normalize(b)
    v = np.cross(a, b)
    c = np.sum(a * b, axis=-1)
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -v[..., 2], v[..., 1]
    K[..., 1, 0], K[..., 1, 2] = v[..., 2], -v[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -v[..., 1], v[..., 0]
    scale = np.where(1.0 + c > 1e-9, 1.0 / np.maximum(1.0 + c, 1e-9), 0.0)[..., None, None]
    return np.eye(3) + np.where(scale > 0, K, 0.0) + (K @ K) * scale


def deformation_jacobian(du, dv, du2, dv2) -> np.ndarray:
    """(P, 3, 3) linear map taking (du, dv, m) to (du2, dv2, m2), m the unit normals of the grids."""
    m = normalize(np.cross(du, dv))
    m2 = normalize(np.cross(du2, dv2))
    A = np.stack([du, dv, m], axis=-1)
    B = np.stack([du2, dv2, m2], axis=-1)
    ok = np.abs(np.linalg.det(A)) > 1e-12
    A[~ok] = np.eye(3)
    B[~ok] = np.eye(3)
    return B @ np.linalg.inv(A)


def normal_map(jac: np.ndarray) -> np.ndarray:
    """(…, 3, 3) cofactor matrices det(J)·J⁻ᵀ: how normals transform under J (defined for singular J)."""
    c0, c1, c2 = jac[..., :, 0], jac[..., :, 1], jac[..., :, 2]
    return np.stack([np.cross(c1, c2), np.cross(c2, c0), np.cross(c0, c1)], axis=-1)  # as columns


def deformed_frames(frame: np.ndarray, jac: np.ndarray) -> np.ndarray:
    """Patch frames (P, 3, 3) with rows t, b, n after deformation.

    ``frame`` stored rows (t, b, n); ``jac`` (P, 3, 3) the deformation Jacobian: tangents map by J,
    normals by its cofactor matrix det(J)·J⁻ᵀ (exact for rigid motions, where both are the rotation, and
    defined even where J is singular, e.g. a scale of 0 along an axis).
    """
    n2 = np.einsum("pij,pj->pi", normal_map(jac), frame[:, 2])
    flat = np.linalg.norm(n2, axis=-1) < 1e-12
    n2[flat] = frame[flat, 2]  # a patch squashed to a line or point: keep its normal
    n2 = normalize(n2)
    t2 = np.einsum("pij,pj->pi", jac, frame[:, 0])
    t2 = t2 - np.sum(t2 * n2, axis=-1, keepdims=True) * n2
    bad = np.linalg.norm(t2, axis=-1) < 1e-9
    if bad.any():  # t mapped onto the normal (degenerate fit): keep any tangent
        alt = np.where(np.abs(n2[bad, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
        t2[bad] = alt - np.sum(alt * n2[bad], axis=-1, keepdims=True) * n2[bad]
    t2 = normalize(t2)
    b2 = np.cross(n2, t2)
    return np.stack([t2, b2, n2], axis=-2)


def local_to_angles(local: np.ndarray) -> np.ndarray:
    """(…, 3) local unit vectors → (…, 2) (θ, φ) in degrees, φ in [-180, 180)."""
    theta = np.degrees(np.arccos(np.clip(local[..., 2], -1.0, 1.0)))
    phi = np.degrees(np.arctan2(local[..., 1], local[..., 0]))
    phi = np.where(phi >= 180.0, phi - 360.0, phi)
    return np.stack([theta, phi], axis=-1)


def phong_factors(l_local: np.ndarray, v_local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(max(n·l, 0), max(r·v, 0)) for local unit vectors (n = +z), as the pipeline fitted them."""
    nl = l_local[..., 2]
    rv = -l_local[..., 0] * v_local[..., 0] - l_local[..., 1] * v_local[..., 1] + l_local[..., 2] * v_local[..., 2]
    return np.maximum(nl, 0.0), np.maximum(rv, 0.0)


def bilinear_taps(ij: np.ndarray, S: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Four bilinear taps of continuous grid coordinates ``ij`` (N, 2) on an S×S grid (clamped).

    Returns integer rows (N, 4), columns (N, 4) and weights (N, 4).
    """
    x = np.clip(ij[:, 0], 0.0, S - 1.0)
    y = np.clip(ij[:, 1], 0.0, S - 1.0)
    i0 = np.minimum(np.floor(x).astype(np.int64), S - 2 if S > 1 else 0)
    j0 = np.minimum(np.floor(y).astype(np.int64), S - 2 if S > 1 else 0)
    fx, fy = x - i0, y - j0
    i1 = np.minimum(i0 + 1, S - 1)
    j1 = np.minimum(j0 + 1, S - 1)
    rows = np.stack([i0, i1, i0, i1], axis=1)
    cols = np.stack([j0, j0, j1, j1], axis=1)
    w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
    return rows, cols, w


def ray_triangle_bary(origin: np.ndarray, dirs: np.ndarray, v0: np.ndarray, v1: np.ndarray,
                      v2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Barycentric coordinates (N, 3) and distance t (N,) of rays hitting the planes of triangles.

    Möller–Trumbore without the inside test (the rasteriser already decided the triangle). ``origin``
    (3,), ``dirs`` (N, 3), triangle corners (N, 3).
    """
    e1, e2 = v1 - v0, v2 - v0
    pvec = np.cross(dirs, e2)
    det = np.sum(e1 * pvec, axis=1)
    det = np.where(np.abs(det) < 1e-20, 1e-20, det)
    tvec = origin[None] - v0
    u = np.sum(tvec * pvec, axis=1) / det
    qvec = np.cross(tvec, e1)
    v = np.sum(dirs * qvec, axis=1) / det
    t = np.sum(e2 * qvec, axis=1) / det
    return np.stack([1.0 - u - v, u, v], axis=1), t


def falloff_weight(distance: np.ndarray, reference: float, falloff: str) -> np.ndarray:
    """The paper's distance weight d_i: 1 at the dome's lamp distance ``reference``."""
    if falloff == "none":
        return np.ones_like(distance)
    r = reference / np.maximum(distance, 1e-9)
    return r if falloff == "inverse" else r * r
