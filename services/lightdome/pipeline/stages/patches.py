"""Stage 4, patches: the aligned mesh cut into patches of S×S texels on their tangent planes, and the
store's arrays created for the blocks."""

from __future__ import annotations

import time

import numpy as np

from lightdome.core import patches as patchmath
from lightdome.core.conventions import normalize
from lightdome.pipeline.geometry import raycast_scene

from .common import Progress, StageContext, _noop, open_capture, open_out, record


def _transported_angles(fq: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """Angles (deg) between each patch p's t and its neighbour q's t carried over by the rotation taking
    n_q to n_p; ``fq``, ``fp`` (N, 3, 3) frames with rows t, b, n."""
    nq, np_, tq = fq[:, 2], fp[:, 2], fq[:, 0]
    axis = np.cross(nq, np_)
    s = np.linalg.norm(axis, axis=1)
    c = np.clip(np.sum(nq * np_, axis=1), -1, 1)
    k = axis / np.where(s > 1e-9, s, 1.0)[:, None]
    rot = (tq * c[:, None] + np.cross(k, tq) * s[:, None]
           + k * np.sum(k * tq, axis=1)[:, None] * (1 - c)[:, None])  # Rodrigues
    tq = np.where((s > 1e-9)[:, None], rot, tq)
    return np.degrees(np.arccos(np.clip(np.sum(tq * fp[:, 0], axis=1), -1, 1)))


def make_patches(spec: dict | StageContext, progress: Progress = _noop) -> dict:
    import open3d as o3d

    ctx = StageContext.of(spec)
    t0 = time.perf_counter()
    params = ctx.params
    cap = open_capture(ctx.capture)
    store = open_out(ctx)
    v, f = store.mesh
    v = np.asarray(v, np.float64)
    S = params.patch_size
    n_req = params.n_patches
    fp = patchmath.cluster_faces(v, f, n_req, seed=params.seed)
    lay = patchmath.patch_layout(v, f, fp, S)
    P = int(fp.max()) + 1
    # texels: the closest surface point to each grid point of the tangent plane
    scene = raycast_scene(v, f)
    grid = lay["grid"].reshape(-1, 3).astype(np.float32)
    ans = scene.compute_closest_points(o3d.core.Tensor(grid))
    prim = ans["primitive_ids"].numpy().astype(np.int64)
    uvs = ans["primitive_uvs"].numpy().astype(np.float64)
    pos = ans["points"].numpy().astype(np.float64)
    bary = np.stack([1 - uvs[:, 0] - uvs[:, 1], uvs[:, 0], uvs[:, 1]], -1)
    # smooth texel normals from area-weighted vertex normals, diffused past the scan's noise
    vn = patchmath.smoothed_vertex_normals(v, f, params.normal_smoothing_mm)
    tn = normalize(np.einsum("nk,nkj->nj", bary, vn[f[prim]]))
    owner = np.repeat(np.arange(P), S * S)
    inside = fp[prim] == owner
    # the grid point should be near the surface: texels far off (grid corners over a gap) are dropped
    far = np.linalg.norm(pos - grid, axis=1) > 0.5 * np.repeat(lay["side"], S * S)
    face_ids = np.where(far, -1, prim).astype(np.int32)
    B = params.block_size
    M = cap.n_frames
    K = min(params.max_rank, M)
    store.init_arrays(n_patches=P, patch_size=S, n_samples=M, block_size=B, max_rank=K)
    store.init_texel_observations()
    store.write_patch_layout(
        texel_face=face_ids.reshape(P, S, S), texel_bary=bary.reshape(P, S, S, 3).astype(np.float32),
        texel_position=pos.reshape(P, S, S, 3).astype(np.float32),
        texel_normal=tn.reshape(P, S, S, 3).astype(np.float32), texel_inside=inside.reshape(P, S, S),
        **{n: lay[n].astype(np.float32) for n in ("frame", "uv_origin", "uv_axes", "centre")})
    store.write_array("mesh/face_patch", fp.astype(np.int32))
    nb = patchmath.patch_neighbours(fp, f)
    width = max((len(x) for x in nb), default=0) or 1
    nbarr = -np.ones((P, width), np.int32)
    for p, x in enumerate(nb):
        nbarr[p, :len(x)] = x
    store.write_array("patches/neighbours", nbarr)
    # consistency of tangent frames across neighbours (mean angle between t of adjacent patches)
    pairs = np.array([(p, q) for p, x in enumerate(nb) for q in x], np.int64).reshape(-1, 2)
    angs = _transported_angles(lay["frame"][pairs[:, 1]], lay["frame"][pairs[:, 0]])
    texel_mm = float(np.median(lay["side"]) / S)
    progress("patches", 1.0, f"{P} patches of {S}×{S}")
    return record(store, "patches", t0, {"n_patches": P, "requested": n_req, "texel_mm": texel_mm,
                                         "neighbour_t_angle_deg_median": float(np.median(angs)) if len(angs) else 0.0})
