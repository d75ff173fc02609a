"""Stage 3, align: the scan registered to the visual hull (global starts, ICP), chosen and refined on the
silhouettes; the aligned mesh, its reprojection IoU and, where the capture is simulated, its errors."""

from __future__ import annotations

import time

import numpy as np

from lightdome.pipeline.geometry import (
    iou,
    pose_matrix,
    raycast_scene,
    register_scan,
    render_masks_moved,
    rotation_angle,
    transform,
)
from lightdome.stores.storage import snap_to_vertex_grid

from .common import (
    JobInputError,
    Progress,
    StageContext,
    _noop,
    camera_of,
    load_scan,
    open_capture,
    open_out,
    record,
)
from .silhouettes import _plate_platform
from .truth import alignment_errors, scan_truth, true_surface

COARSE_CANDIDATES = 3  # distinct ICP results refined on the coarse silhouette score
COARSE_REFINE_FEV = 45  # score evaluations of each coarse refinement
FINE_REFINE_FEV = 40  # score evaluations of the final full-resolution silhouette refinement (0: none)
FINE_REFINE_FRAMES = 8  # frames it scores


def refine_on_silhouettes(T: np.ndarray, score, centre: np.ndarray, voxel: float, maxfev: int = 45):
    """Powell search over a small rotation about ``centre`` and a translation maximising ``score(T)``."""
    from scipy.optimize import minimize

    C = np.eye(4)
    C[:3, 3] = centre
    Ci = np.eye(4)
    Ci[:3, 3] = -centre

    def moved(x):
        return C @ pose_matrix(x) @ Ci @ T  # rotation (deg, rotation vector) about the centre, then mm

    r = minimize(lambda x: 1.0 - score(moved(x)), np.zeros(6), method="Powell",
                 options={"maxfev": maxfev, "xtol": 0.05, "ftol": 1e-4,
                          "direc": np.diag([1.0, 1.0, 1.0, voxel / 4, voxel / 4, voxel / 4])})
    Tr = moved(r.x)
    return Tr, score(Tr)


def align(spec: dict | StageContext, progress: Progress = _noop) -> dict:
    """Align the scan to the visual hull, then refine on the silhouettes; write the aligned mesh."""
    ctx = StageContext.of(spec)
    t0 = time.perf_counter()
    params = ctx.params
    cap = open_capture(ctx.capture)
    store = open_out(ctx)
    cam = camera_of(cap)
    poses = cap.measured_poses()
    scan = load_scan(ctx.scan, ctx.capture)
    sv = np.asarray(scan.vertices, dtype=np.float64)
    sf = np.asarray(scan.triangles, dtype=np.int32)
    hv, hf, occ = store.hull()
    hv = np.asarray(hv, np.float64)
    masks = store.silhouette_masks()
    extent = float(np.linalg.norm(hv.max(0) - hv.min(0)))
    voxel = extent / 40.0
    scan_scene = raycast_scene(sv, sf)
    bounds = (sv.min(0), sv.max(0))
    origin, dirs = cam.pixel_rays()

    def silhouette_score(n_frames: int, step: int):
        """IoU of the moved scan's masks with the silhouettes of ``n_frames`` frames spread over the capture,
        every ``step``-th pixel. Where a frame's plate shows the platform at rest the silhouette cannot
        tell the object from the platform (a dark object part over the rest-platform's image looks like the
        plate): those pixels are left out, or the refinement follows the silhouette's bite out of the
        object's bottom."""
        sub = np.linspace(0, len(poses) - 1, min(n_frames, len(poses))).round().astype(int)
        target = masks[sub][:, ::step, ::step]
        reliable = np.stack([~_plate_platform(cap, poses[i, 3], params.silhouette_threshold, cam)[::step, ::step]
                             for i in sub])
        rays = (origin, np.ascontiguousarray(dirs[::step, ::step]))

        def score(Tm):
            rm = render_masks_moved(scan_scene, Tm, cam, poses[sub], step, rays, bounds)
            return float(np.mean([iou(rm[i] & reliable[i], target[i] & reliable[i]) for i in range(len(sub))]))
        return score

    step = max(1, int(round(cam.width / 160)))  # score silhouettes at about 160 px wide: fast, precise enough
    score = silhouette_score(8, step)

    progress("align", 0.1, "global registration")
    candidates = register_scan(scan, hv, hf, voxel, params.seed, score=score)

    # the silhouettes choose among the ICP results: the best few distinct ones are refined on the
    # silhouettes (ICP against a visual hull is biased), and the best refined one wins (ties: earlier)
    unique: list = []  # many starts converge to the same pose: score each pose once
    for k, (Tc, fit_, rmse_) in enumerate(candidates):
        if all(rotation_angle(Tc[:3, :3] @ u[1][:3, :3].T) > 0.5 or np.linalg.norm(Tc[:3, 3] - u[1][:3, 3]) > 0.5
               for u in unique):
            unique.append((k, Tc, fit_, rmse_))
    scored = sorted([(round(score(Tc), 6), -k, Tc, fit_, rmse_) for k, Tc, fit_, rmse_ in unique],
                    key=lambda x: (x[0], x[1]), reverse=True)
    distinct: list = []
    for cand in scored:
        if all(rotation_angle(cand[2][:3, :3] @ d[2][:3, :3].T) > 5.0 for d in distinct):
            distinct.append(cand)
        if len(distinct) == (COARSE_CANDIDATES if params.refine_silhouettes else 1):
            break
    iou0 = distinct[0][0]
    progress("align", 0.5, f"{len(candidates)} ICP candidates, best silhouette IoU {iou0:.3f}")
    best = None
    for cand_iou, _k, Tc, fit_, rmse_ in distinct:
        Tr, iou_r = (refine_on_silhouettes(Tc, score, transform(Tc, sv).mean(0), voxel, COARSE_REFINE_FEV)
                     if params.refine_silhouettes else (Tc, cand_iou))
        if iou_r < cand_iou:
            Tr, iou_r = Tc, cand_iou
        if best is None or iou_r > best[0] + 1e-9:
            best = (iou_r, Tr, fit_, rmse_)
    refined_iou, T, fitness, rmse = best
    if params.refine_silhouettes and FINE_REFINE_FEV:
        # a last, finer pass on the winner at twice the resolution, smaller steps (the coarse score at
        # ~160 px wide moves the mesh in steps of a third of a millimetre at best)
        fine_score = silhouette_score(FINE_REFINE_FRAMES, max(1, step // 2))
        before = fine_score(T)
        Tf, after = refine_on_silhouettes(T, fine_score, transform(T, sv).mean(0), voxel / 2, FINE_REFINE_FEV)
        if after > before:
            T = Tf
    # full-capture reprojection IoU
    allm = render_masks_moved(scan_scene, T, cam, poses, step, (origin, np.ascontiguousarray(dirs[::step, ::step])),
                              bounds)
    full = masks[:, ::step, ::step]
    reproj_iou = float(np.mean([iou(allm[i], full[i]) for i in range(len(poses))]))
    figures = {"icp_fitness": fitness, "icp_rmse_mm": rmse, "reprojection_iou": reproj_iou,
               "silhouette_score_before_refine": iou0, "silhouette_score": refined_iou,
               "candidates": len(candidates)}
    T = np.round(T, 9)  # guard against last-bit differences between machines
    truth = scan_truth(ctx.scan, cap, ctx.capture)
    # on the vertex grid: a packed store keeps them exactly as uint16 (stores.storage.vertex_grid), so that
    # every array derived from them (texel faces, patch frames) derives the same on reading
    verts = snap_to_vertex_grid(transform(T, sv))
    if truth is not None:
        true_v, true_f, source = true_surface(cap, truth["T"], sv, sf)
        figures.update(alignment_errors(T, truth["T"], sv, true_v, true_f))
        figures["true_surface"] = source
    # hull IoU: carved occupancy vs the true (or, without truth, the aligned) mesh voxelised on the same grid
    grid = store.attrs["hull_grid"]
    res, half = grid["resolution"], grid["half_mm"]
    g = (np.arange(res) + 0.5) / res * 2 * half - half
    P = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)
    import open3d as o3d

    ref_v = transform(truth["T"], sv) if truth is not None else verts
    inside = raycast_scene(ref_v, sf).compute_occupancy(o3d.core.Tensor(P)).numpy().reshape(occ.shape) > 0
    figures["hull_iou"] = iou(occ, inside)
    figures["hull_iou_reference"] = "true mesh" if truth is not None else "aligned scan"
    store.write_array("mesh/vertices", verts)
    store.write_array("mesh/faces", sf)
    store.write_array("align/transform", T)  # rounded above
    if reproj_iou < params.min_alignment_iou:
        record(store, "align", t0, figures)
        raise JobInputError(f"the scan does not fit the capture: reprojection IoU {reproj_iou:.2f} < "
                            f"{params.min_alignment_iou} (a scan of another object or a capture of another scene?)")
    progress("align", 1.0, f"reprojection IoU {reproj_iou:.3f}")
    return record(store, "align", t0, figures)
