"""Scoring against the simulation's truth (simulated captures only): the scan's true transform, the true
silhouettes, the true surface and the alignment's errors modulo the shape's symmetries.

The truth comes from the truth plug-in (:func:`lightdome.models.truth.truth_plugin`, the simulated world's
``lightdome.sim.scoring:SimTruth``); without one there is no truth and no score. Nothing of the truth is
written to the BTF store: only the scores, in its quality report.
"""

from __future__ import annotations

import numpy as np

from lightdome.models.truth import capture_scan_truth, truth_plugin
from lightdome.pipeline.geometry import icp_point_to_plane, raycast_scene, rotation_angle, transform
from lightdome.stores.capture import CaptureStore


def scan_truth(scan_path: str | None, cap: CaptureStore | None = None, capture_url: str = "") -> dict | None:
    """The scan's true scan→object transform as ``{"T", "scene_name", "path"}``, or None where there is none
    (or no truth plug-in): for a scan file its sidecar ``<scan stem>.truth.json`` (through the plug-in,
    :func:`~lightdome.models.truth.read_scan_truth`); for the capture's own scan (``scan_path`` None) the
    capture's attribute ``scan_truth`` (:func:`~lightdome.models.truth.capture_scan_truth`)."""
    plugin = truth_plugin()
    if plugin is None:
        return None
    if scan_path is not None:
        st = plugin.scan_transform(scan_path)
    else:
        st = capture_scan_truth(cap.attrs if cap is not None else {}, capture_url)
    return None if st is None else {"T": st.T, "scene_name": st.scene_name, "path": st.path}


def true_masks_for(capture_url: str, cap: CaptureStore, frames: np.ndarray) -> np.ndarray | None:
    """Ground-truth object masks of ``frames`` where the capture is simulated, else None (from the truth
    plug-in, which keeps the last few in memory: the silhouette and carve stages ask for the same frames)."""
    plugin = truth_plugin()
    if plugin is None:
        return None
    return plugin.object_masks(capture_url, cap.attrs, cap.measured_poses(), np.asarray(frames))


def true_surface(cap: CaptureStore, T_true: np.ndarray, sv: np.ndarray, sf: np.ndarray):
    """The true object surface in the object frame, for scoring: the simulated scene's exact mesh where
    the truth plug-in knows the capture's scene, else the scan placed by the true transform."""
    plugin = truth_plugin()
    mesh = plugin.object_mesh(cap.attrs) if plugin is not None else None
    if mesh is not None:
        return np.asarray(mesh[0], np.float64), np.asarray(mesh[1], np.int64), "scene mesh"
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
