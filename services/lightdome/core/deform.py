"""Deformations of an object, shared by the render service (stored mesh) and the simulator (true shape).

All operations act on points in the object frame (mm) and are parametrised by a *reference box*: the
axis-aligned bounding box of the **undeformed** object (``bbox_min``, ``bbox_max``). Every operation of a
list uses that same reference box (it is not recomputed between operations), so a request means the same
thing whatever was applied before, and the stored mesh and the true shape (whose boxes agree to within
the scan error) deform alike.

Operations are plain dicts as produced by ``RenderRequest.model_dump()["deformation"]``:

``{"op": "bend", "angle_deg": A, "axis": [ax, ay, az]}``
    Bend about ``axis`` through the box centre ``c``. The *length direction* ℓ is the box edge direction
    (x, y or z) most orthogonal to the axis weighted by extent (see :func:`bend_length_direction`),
    projected orthogonal to the axis; the length L is the box extent along ℓ. The centre line
    ``c + s·ℓ`` is wound onto a circular arc of the same length, its tangent turning about ``axis`` by
    ``A·s/L`` (so the two ends differ by ``A``). Components along ``axis`` and arc lengths along the
    centre line are preserved; ``A = 0`` is the identity.
``{"op": "twist", "angle_deg": A, "axis": [...]}``
    Rotate about the line ``c + t·axis`` by ``A·t/L`` (L: box extent along ``axis``), so the ends turn by
    ±A/2 and the centre stays. Distances to the axis are preserved.
``{"op": "taper", "factor": f, "axis": [...]}``
    Scale the cross-section about the axis line by ``1 + (f−1)·s``, s ∈ [0, 1] running from the box's low
    end along ``axis`` to its high end.
``{"op": "scale", "factor": k | [kx, ky, kz]}``
    Scale about the box centre.
``{"op": "vertices", "positions": [[x, y, z], ...]}``
    Replace the points (same count, same order); later operations apply to the new positions.

Angles in degrees at this boundary. Pure numpy.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

__all__ = ["deform_points", "reference_bbox", "bend_length_direction", "face_normals", "vertex_normals",
           "face_tangents", "vertex_tangents", "KNOWN_OPS"]

KNOWN_OPS = ("bend", "twist", "taper", "scale", "vertices")


def reference_bbox(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box (min, max) of the undeformed points: the reference of :func:`deform_points`."""
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    return p.min(axis=0), p.max(axis=0)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float).reshape(3)
    n = np.linalg.norm(v)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"deformation axis must be a non-zero finite vector, got {v.tolist()}")
    return v / n


def _extent_along(axis: np.ndarray, ext: np.ndarray) -> float:
    """Width of the box (edge lengths ``ext``) measured along the unit vector ``axis``."""
    return float(np.sum(np.abs(axis) * ext))


def bend_length_direction(axis, bbox_min, bbox_max) -> tuple[np.ndarray, float]:
    """Length direction ℓ (unit, ⟂ axis) and length L of a bend about ``axis`` for the reference box.

    Each box edge direction e_k is projected orthogonal to the axis; the one with the largest
    ``extent_k · |projection|`` wins (a can standing on Y, bent about X, bends along Y).
    """
    a = _unit(axis)
    ext = np.asarray(bbox_max, float) - np.asarray(bbox_min, float)
    best, best_score = None, -1.0
    for k in range(3):
        e = np.eye(3)[k]
        proj = e - (e @ a) * a
        score = ext[k] * np.linalg.norm(proj)
        if score > best_score + 1e-12:
            best, best_score = proj, score
    if best is None or np.linalg.norm(best) < 1e-9:
        raise ValueError("cannot find a bend length direction orthogonal to the axis")
    ell = best / np.linalg.norm(best)
    length = _extent_along(ell, ext)
    return ell, max(length, 1e-9)


def _rotate_about(v: np.ndarray, axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues rotation of vectors ``v`` (N, 3) about unit ``axis`` by per-point ``angle`` (N,) rad."""
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    k = axis[None, :]
    return v * c + np.cross(k, v) * s + k * (v @ axis)[:, None] * (1.0 - c)


def _bend(p, c, op, bmin, bmax):
    a = _unit(op.get("axis", (1.0, 0.0, 0.0)))
    angle = np.deg2rad(float(op["angle_deg"]))
    ell, length = bend_length_direction(a, bmin, bmax)
    n = np.cross(a, ell)  # rotating ℓ about a by +θ moves it towards n
    d = p - c
    s, w, q = d @ ell, d @ n, d @ a
    k = angle / length  # curvature of the centre line
    theta = k * s
    # centre line point: (sin θ / k) ℓ + ((1 − cos θ)/k) n, written stably for k → 0
    sinc = np.sinc(theta / np.pi)  # sin θ / θ
    cosc = np.where(np.abs(theta) > 1e-6, (1.0 - np.cos(theta)) / np.where(theta == 0, 1, theta), theta / 2)
    along = s * sinc
    across = s * cosc
    ct, st = np.cos(theta), np.sin(theta)
    # the offset w·n, rotated with the tangent: w (cos θ n − sin θ ℓ)
    return (c + q[:, None] * a + (along - w * st)[:, None] * ell + (across + w * ct)[:, None] * n)


def _twist(p, c, op, bmin, bmax):
    a = _unit(op.get("axis", (0.0, 1.0, 0.0)))
    length = max(_extent_along(a, bmax - bmin), 1e-9)
    d = p - c
    t = d @ a
    angle = np.deg2rad(float(op["angle_deg"])) * t / length
    return c + _rotate_about(d, a, angle)


def _taper(p, c, op, bmin, bmax):
    a = _unit(op.get("axis", (0.0, 1.0, 0.0)))
    f = float(op["factor"])
    length = max(_extent_along(a, bmax - bmin), 1e-9)
    d = p - c
    t = d @ a
    s = t / length + 0.5  # 0 at the low end, 1 at the high end
    scale = 1.0 + (f - 1.0) * s
    along = t[:, None] * a
    return c + along + (d - along) * scale[:, None]


def _scale(p, c, op, bmin, bmax):
    k = np.broadcast_to(np.asarray(op.get("factor", 1.0), dtype=float), (3,))
    return c + (p - c) * k


def _vertices(p, c, op, bmin, bmax):
    new = np.asarray(op["positions"], dtype=float).reshape(-1, 3)
    if new.shape != p.shape:
        raise ValueError(f"'vertices' gives {new.shape[0]} positions but the mesh has {p.shape[0]} vertices")
    return new.copy()


_OPS = {"bend": _bend, "twist": _twist, "taper": _taper, "scale": _scale, "vertices": _vertices}


def deform_points(points: np.ndarray, ops: Iterable[Mapping], bbox_min, bbox_max) -> np.ndarray:
    """Apply the deformation operations ``ops`` in order to ``points`` (N, 3), object frame, mm.

    ``bbox_min``/``bbox_max`` is the reference box of the undeformed object (:func:`reference_bbox`).
    Returns a new (N, 3) float64 array. Raises ``ValueError`` for an unknown operation, a zero axis or a
    wrong vertex count.
    """
    p = np.array(points, dtype=float).reshape(-1, 3)
    bmin = np.asarray(bbox_min, dtype=float).reshape(3)
    bmax = np.asarray(bbox_max, dtype=float).reshape(3)
    c = 0.5 * (bmin + bmax)
    for op in ops or ():
        if hasattr(op, "model_dump"):  # accept pydantic models too
            op = op.model_dump()
        name = op.get("op")
        if name not in _OPS:
            raise ValueError(f"unknown deformation operation {name!r}; known: {', '.join(KNOWN_OPS)}")
        p = _OPS[name](p, c, op, bmin, bmax)
    return p


# ---- normals and tangents of a (deformed) triangle mesh ---------------------------------------------

def face_normals(vertices: np.ndarray, faces: np.ndarray, normalize: bool = True) -> np.ndarray:
    """Face normals (F, 3) by the right-hand rule; area-weighted (length 2·area) if not normalised."""
    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    if normalize:
        n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    return n


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) of a mesh; recompute after every deformation."""
    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    fn = face_normals(v, f, normalize=False)
    corner = f.ravel()  # every face's normal goes to its three corners (bincount: ~10× np.add.at)
    out = np.stack([np.bincount(corner, weights=np.repeat(fn[:, c], 3), minlength=len(v)) for c in range(3)],
                   axis=1)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-30)


def face_tangents(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Per-face ∂p/∂u (F, 3), the texture-u direction on the surface (not normalised).

    ``uv`` is per vertex (V, 2) or per face corner (F, 3, 2), the latter for meshes with texture seams.

    This is what makes a material "stay defined under deformation": the patch frame's t axis follows
    the texture u direction of the deformed surface.
    """
    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    uv = np.asarray(uv, float)
    cuv = uv if uv.ndim == 3 else uv[f]  # (F, 3, 2) per-corner uv (unwrapped across seams)
    e1, e2 = v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]
    d1, d2 = cuv[:, 1] - cuv[:, 0], cuv[:, 2] - cuv[:, 0]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    det = np.where(np.abs(det) < 1e-20, 1e-20, det)
    # [e1 e2] = [Pu Pv] [d1 d2]  ->  Pu = (e1 d2v − e2 d1v) / det
    return (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) / det[:, None]


def vertex_tangents(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Unit texture-u tangents per vertex (V, 3): face tangents averaged with area weights."""
    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    ft = face_tangents(v, f, uv)
    area = 0.5 * np.linalg.norm(face_normals(v, f, normalize=False), axis=1)
    ftn = ft / np.maximum(np.linalg.norm(ft, axis=1, keepdims=True), 1e-30) * area[:, None]
    out = np.zeros_like(v)
    for k in range(3):
        np.add.at(out, f[:, k], ftn)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-30)
