"""Scoring against the simulation's truth (simulated captures only): the scan's true transform, the true
silhouettes, the true surface and the alignment's errors modulo the shape's symmetries."""

from __future__ import annotations

import json
from pathlib import Path, PurePosixPath

import numpy as np

from lightdome.pipeline.geometry import icp_point_to_plane, raycast_scene, rotation_angle, transform
from lightdome.stores.capture import CaptureStore

from .common import read_input


def _truth_candidates(scan_path: str) -> list[str]:
    """Where the simulator may have written the scan's truth, beside the PLY (a path or a URL)."""
    scheme, sep, rest = scan_path.rpartition("://")
    p = PurePosixPath(rest) if sep else Path(rest)
    cands = (p.with_suffix(".truth.json"), p.with_suffix(".json"), type(p)(str(p) + ".json"),
             p.parent / (p.stem + "_truth.json"))
    return [f"{scheme}{sep}{c}" for c in cands]


def scan_truth(scan_path: str) -> dict | None:
    """The scan's true scan→object transform where the simulator wrote one beside the PLY (a local path,
    or a URL read through fsspec)."""
    for cand in _truth_candidates(scan_path):
        data = read_input(cand)
        if data is None:
            continue
        try:
            d = json.loads(data)
        except (json.JSONDecodeError, UnicodeDecodeError):
            continue
        for key in ("object_from_scan", "T_object_from_scan", "T_object_scan", "transform", "T", "matrix"):
            if key in d:
                T = np.asarray(d[key], dtype=float)
                if T.shape == (4, 4):
                    return {"T": T, "scene_name": d.get("scene_name") or d.get("scene"), "path": cand}
    return None


def true_masks_for(capture_url: str, cap: CaptureStore, frames: np.ndarray) -> np.ndarray | None:
    """Ground-truth object masks of ``frames`` where the capture is simulated, else None.

    The built-in synthetic capture leaves ``true_masks.npy`` beside the store; a capture of the simulated
    dome carries its scene in the attributes, and the simulator's truth renderer labels the object pixels.
    """
    p = Path(capture_url).parent / "true_masks.npy"
    if p.is_file():
        m = np.load(p)
        return m[frames] if m.shape[0] == cap.n_frames else None
    scene = cap.attrs.get("scene")
    if not isinstance(scene, dict) or "shape" not in scene or "camera" not in scene:
        return None
    try:
        from lightdome.sim.truth import LABEL_OBJECT, TruthRenderer
    except ImportError:
        return None
    try:
        renderer = TruthRenderer(scene)
    except Exception:  # a scene of an older simulator: no truth, no score
        return None
    poses = cap.measured_poses()
    return np.stack([renderer.render_pose(*poses[i]).labels == LABEL_OBJECT for i in frames])


def true_surface(cap: CaptureStore, T_true: np.ndarray, sv: np.ndarray, sf: np.ndarray):
    """The true object surface in the object frame, for scoring: the simulated scene's exact mesh where
    the capture carries its scene, else the scan placed by the true transform."""
    scene = cap.attrs.get("scene")
    if isinstance(scene, dict) and "shape" in scene:
        try:
            from lightdome.sim.scenes import load_scene
            from lightdome.sim.shapes import build_object_mesh

            m = build_object_mesh(load_scene(scene))
            return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64), "scene mesh"
        except Exception:  # a scene of an older simulator: fall back to the scan
            pass
    return transform(T_true, sv), np.asarray(sf, np.int64), "scan at the true transform"


def _surface_samples(v: np.ndarray, f: np.ndarray, n: int, seed: int = 0):
    """n points spread over a mesh by area (deterministic), with their faces' unit normals."""
    rng = np.random.default_rng(seed)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cr = np.cross(b - a, c - a)
    area = np.linalg.norm(cr, axis=1)
    k = rng.choice(len(f), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s1 = np.sqrt(r1)
    pts = (1 - s1)[:, None] * a[k] + (s1 * (1 - r2))[:, None] * b[k] + (s1 * r2)[:, None] * c[k]
    return pts, cr[k] / np.maximum(area[k], 1e-30)[:, None]


def alignment_errors(T: np.ndarray, T_true: np.ndarray, sv: np.ndarray, true_v: np.ndarray,
                     true_f: np.ndarray) -> dict:
    """Error of the estimated scan→object transform ``T`` against the truth, modulo the true shape's
    symmetries (a can's free turn about its axis and its top/bottom flip are not errors).

    With D = T·T_true⁻¹ (where the estimate puts the true object), the nearest transform G that maps the
    true surface onto itself is found by ICP of points of the true surface, moved by D, onto that surface
    (it converges to D itself where D is already a symmetry; it cannot move along a free direction). The
    error is E = D·G⁻¹, less its components along continuous symmetries (directions of rigid motion in
    which the true surface does not change: the near-null space of its point-to-plane Hessian; ICP alone
    would snap a turn of a 128-sided can to its facets): ``rotation_error_deg`` its angle,
    ``translation_error_mm`` the shift of the object centre (the frame's origin). Where ICP does not end on the surface (RMS above 0.05 mm + 0.2 % of
    the size: no symmetry near D), G = identity. ``*_raw`` are the plain errors against T_true.
    ``surface_rms_mm``: RMS distance of the aligned scan's vertices to the true surface
    (``surface_rms_floor_mm``: the same for the scan at the true transform, i.e. the scan's own noise).
    ``axis_error_deg``: angle between the true and estimated principal axis (the one whose second moment
    stands most apart, e.g. a can's axis), sign ignored.
    """
    import open3d as o3d

    D = T @ np.linalg.inv(T_true)
    size = float(np.linalg.norm(true_v.max(0) - true_v.min(0)))
    scene = raycast_scene(true_v, true_f)

    def dist(pts):
        return scene.compute_distance(o3d.core.Tensor(np.asarray(pts, np.float32))).numpy().astype(np.float64)

    out = {"rotation_error_raw_deg": rotation_angle(D[:3, :3]),
           "translation_error_raw_mm": float(np.linalg.norm(T[:3, 3] - T_true[:3, 3])),
           "mean_point_error_mm": float(np.linalg.norm(transform(T, sv) - transform(T_true, sv), axis=1).mean())}
    out["surface_rms_mm"] = float(np.sqrt(np.mean(dist(transform(T, sv)) ** 2)))
    out["surface_rms_floor_mm"] = float(np.sqrt(np.mean(dist(transform(T_true, sv)) ** 2)))
    # nearest self-map of the true surface
    q, qn = _surface_samples(true_v, true_f, 10000)
    G = D
    for scale in (0.05, 0.02, 0.01):
        G, _, _ = icp_point_to_plane(q, q, qn, G, scale * size, scale * size, iterations=30)
    sym_rms = float(np.sqrt(np.mean(dist(transform(G, q)) ** 2)))
    is_sym = sym_rms <= 0.05 + 0.002 * size
    E = D @ np.linalg.inv(G) if is_sym else D
    # a continuous symmetry (a can's turn about its axis) is snapped by ICP to the mesh's facets, so
    # also drop the part of E along directions in which the true surface does not change at all: the
    # near-null space of the point-to-plane Hessian of the true surface (rotations scaled by its size)
    from scipy.spatial.transform import Rotation

    c = true_v.mean(0) * 0  # the object frame's origin is the object's centre
    A = np.hstack([np.cross(q - c, qn) / size, qn])
    w, V = np.linalg.eigh(A.T @ A / len(q))
    null = V[:, w < 1e-3 * w.max()]
    xi = np.concatenate([Rotation.from_matrix(E[:3, :3]).as_rotvec() * size, E[:3, 3]])
    xi = xi - null @ (null.T @ xi)
    out.update({"rotation_error_deg": float(np.degrees(np.linalg.norm(xi[:3]) / size)),
                "translation_error_mm": float(np.linalg.norm(xi[3:])),
                "symmetry_rms_mm": sym_rms, "continuous_symmetries": int(null.shape[1]),
                "symmetry_used": bool(null.shape[1] or (is_sym and rotation_angle(G[:3, :3]) > 0.5))})
    # principal axis of the true shape: the eigenvector whose eigenvalue is farthest from the others
    # (area-weighted face centroids: exact for a symmetric mesh, unlike random samples)
    fc = true_v[true_f].mean(axis=1)
    fa = np.linalg.norm(np.cross(true_v[true_f[:, 1]] - true_v[true_f[:, 0]],
                                 true_v[true_f[:, 2]] - true_v[true_f[:, 0]]), axis=1)
    ev, evec = np.linalg.eigh(np.cov((fc - np.average(fc, axis=0, weights=fa)).T, aweights=fa))
    gaps = [min(abs(ev[i] - ev[j]) for j in range(3) if j != i) for i in range(3)]
    a = evec[:, int(np.argmax(gaps))]
    cosang = abs(float(np.clip((D[:3, :3] @ a) @ a, -1.0, 1.0)))
    out["axis_error_deg"] = float(np.degrees(np.arccos(min(cosang, 1.0))))
    out["axis"] = np.round(a, 4).tolist()
    return out
