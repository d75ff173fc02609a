"""Stage 5+6, one block of patches: extraction of the observed textures from the frames (visibility,
shadows, radiometry), then the Phong fit, the residual's clamp and PCA. Blocks run concurrently and
write only their own chunks."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from lightdome.core import btf as btfmath
from lightdome.core import reflectance
from lightdome.core.conventions import lamp_position, local_angles, normalize, object_rotation
from lightdome.core.shading import falloff_weight
from lightdome.models.jobs import PipelineParams
from lightdome.pipeline.geometry import platform_triangles, raycast_scene
from lightdome.stores.btf import EXCLUSION_KINDS, BTFStore
from lightdome.stores.capture import CaptureStore

from .common import (
    Progress,
    StageContext,
    _frames,
    _noop,
    as_params,
    camera_of,
    frame_gains,
    lamp_falloff_of,
    lamp_of,
    open_capture,
    open_out,
    peak_rss_mib,
    platform_of,
    worker_name,
)

# why run_block wrote nothing (its result's "reason")
BLOCK_ALREADY_WRITTEN = "already in the store"
BLOCK_JOB_MOVED_ON = "the job moved on"
FIT_BATCH_ELEMENTS = 250_000  # observations (samples × texels × channels) fitted together


def bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples (N,3) of ``image`` (H,W,3) at pixel coordinates uv (N,2) (centres at integers).

    Only the four neighbours of each sample are converted to float (not the whole frame)."""
    H, W = image.shape[:2]
    u = np.clip(uv[:, 0], 0, W - 1.000001)
    v = np.clip(uv[:, 1], 0, H - 1.000001)
    u0 = np.floor(u).astype(np.int64)
    v0 = np.floor(v).astype(np.int64)
    du = (u - u0)[:, None]
    dv = (v - v0)[:, None]
    flat = image.reshape(H * W, -1)
    i00 = v0 * W + u0
    return ((1 - du) * (1 - dv) * flat[i00] + du * (1 - dv) * flat[i00 + 1]
            + (1 - du) * dv * flat[i00 + W] + du * dv * flat[i00 + W + 1])


def extract_block(cap: CaptureStore, store: BTFStore, start: int, stop: int, params: PipelineParams | dict):
    """Observed textures Y (Pb,M,T,3), observed mask W (Pb,M,T), dirs (Pb,M,4), exclusion counts (Pb,6).

    Clipped pixels (any channel ≥ ``params.saturation``) are observations at their clipped value unless
    ``params.saturated == "exclude"``; the "saturated" count is of the excluded ones."""
    import open3d as o3d

    params = as_params(params)
    S = store.patch_size
    T = S * S
    lay = store.block_layout(start, stop)
    pos = np.asarray(lay["texel_position"], np.float64).reshape(-1, T, 3)
    nrm = np.asarray(lay["texel_normal"], np.float64).reshape(-1, T, 3)
    has = lay["texel_face"].reshape(-1, T) >= 0
    frame = np.asarray(lay["frame"], np.float64)
    centre = np.asarray(lay["centre"], np.float64)
    Pb = pos.shape[0]
    cam = camera_of(cap)
    lamp_d, _ = lamp_of(cap)
    falloff = lamp_falloff_of(cap)
    gains = frame_gains(cap)
    poses = cap.measured_poses()
    M = len(poses)
    mesh_v, mesh_f = store.mesh
    platform = platform_of(cap)
    # the platform hides and shades parts of the object's base in every frame: without it those texels
    # would be fitted to the disc's own colour (a can's base 2.5× too dark) instead of being holes to fill
    occluders = [platform_triangles(platform, float(mesh_v[:, 1].min()))] if platform is not None else []
    scene = raycast_scene(mesh_v, mesh_f, *occluders)
    cos_graze = np.cos(np.deg2rad(params.grazing_deg))
    Y = np.zeros((Pb, M, T, 3), np.float32)
    W = np.zeros((Pb, M, T), bool)
    # per-texel Phong factors max(n·l, 0), max(r·v, 0) with each texel's normal and directions
    tnl = np.zeros((Pb, M, T), np.float32)
    trv = np.zeros((Pb, M, T), np.float32)
    tnv = np.zeros((Pb, M, T), np.float32)  # n·v, for the coupled diffuse model
    # the half vector's n·h and components along each texel's tangent axes, for the anisotropic lobes
    thz, tht, thb = (np.zeros((Pb, M, T), np.float32) for _ in range(3))
    tsat = np.zeros((Pb, M, T), bool)  # kept observations that are clipped, for the GGX lobes' censored fit
    dirs = np.zeros((Pb, M, 4), np.float32)
    excl = np.zeros((Pb, len(EXCLUSION_KINDS)), np.int64)
    x = pos.reshape(-1, 3)
    n = nrm.reshape(-1, 3)
    hasf = has.reshape(-1)
    t_ref = np.repeat(frame[:, 0], T, axis=0)  # the patch frame's t at each of its texels
    axes = reflectance.tangent_axes(n, t_ref)  # the same in every frame
    spacing = max(float(np.median(np.linalg.norm(np.diff(pos, axis=1), axis=2))), 0.05)
    eps = 0.02 * spacing  # shadow-ray start off the surface
    occl_tol = 2.0 * spacing  # a camera ray may hit a neighbouring facet of a noisy scan this much earlier
    for m, image in enumerate(_frames(cap)):
        R = object_rotation(*poses[m, :3])
        c_o = R.T @ cam.position
        L_o = R.T @ lamp_position(poses[m, 3], lamp_d)
        vdir = normalize(c_o - x)
        ldir = normalize(L_o - x)
        nv = np.einsum("ij,ij->i", n, vdir)
        nl = np.einsum("ij,ij->i", n, ldir)
        # local directions of the whole patch (at its centre)
        tl, pl = local_angles(frame, normalize(L_o - centre))
        tv, pv = local_angles(frame, normalize(c_o - centre))
        dirs[:, m] = np.stack([tl, pl, tv, pv], -1)
        uv, z = cam.project(x @ R.T)
        outside = ~((uv[:, 0] >= 0) & (uv[:, 0] <= cam.width - 1) & (uv[:, 1] >= 0)
                    & (uv[:, 1] <= cam.height - 1) & (z > 0))
        back = nv <= 0
        grazing = ~back & ((nv < cos_graze) | (nl < cos_graze))
        # rays only for texels that could be seen at all (in view, facing the camera, not grazing)
        cand = np.flatnonzero(hasf & ~outside & ~back & ~grazing)
        # the per-texel model terms where a texel can be an observation (the fits read no other: they stay 0)
        c = cand
        f_nl, f_rv = reflectance.phong_factors_from_cosines(nl[c], nv[c], np.einsum("ij,ij->i", ldir[c], vdir[c]))
        hv = reflectance.half_vector_terms(ldir[c], vdir[c], n[c], t_ref[c], (axes[0][c], axes[1][c]))
        for dst, term in zip((tnl, trv, tnv, thz, tht, thb), (f_nl, f_rv, nv[c], *hv), strict=True):
            row = np.zeros(len(x), np.float32)
            row[c] = term
            dst[:, m] = row.reshape(Pb, T)
        occluded = np.zeros(len(x), bool)
        shadowed = np.zeros(len(x), bool)
        ok = np.zeros(len(x), bool)
        col = np.zeros((len(x), 3))
        if cand.size:
            # visibility: a ray from the camera hits the texel first
            dist = np.linalg.norm(x[cand] - c_o, axis=1)
            rays = np.hstack([np.broadcast_to(c_o, (cand.size, 3)), -vdir[cand]]).astype(np.float32)
            th = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
            occluded[cand] = th < dist - occl_tol
            # cast shadow: a ray towards the lamp leaves the surface unobstructed
            lit_c = cand[~occluded[cand]]
            srays = np.hstack([x[lit_c] + n[lit_c] * eps, ldir[lit_c]]).astype(np.float32)
            sh = scene.cast_rays(o3d.core.Tensor(srays))["t_hit"].numpy()
            shadowed[lit_c] = np.isfinite(sh)
            ok[lit_c[~shadowed[lit_c]]] = True
            col[ok] = bilinear(image, uv[ok])
        saturated = ok & (np.maximum(np.maximum(col[:, 0], col[:, 1]), col[:, 2]) >= params.saturation)
        # a clipped pixel is still the best value there is for the brightest part of a highlight: kept at
        # its clipped value by default (+0.06 dB undeformed, +0.4 dB deformed on the can at 256², where
        # dropping them left the model to guess the peaks from dimmer neighbours; docs/pipeline.md)
        if params.saturated == "exclude":
            ok &= ~saturated
        # radiometry (attrs["radiometry"]): unit irradiance at the texel and nominal exposure — divide out
        # the capture lamp's falloff at the texel's distance to the lamp at this pose and the frame's gain
        if ok.any():
            d_l = np.linalg.norm(L_o - x[ok], axis=1)
            col[ok] /= (falloff_weight(d_l, lamp_d, falloff) * gains[m])[:, None]
        kinds = (outside, occluded, back, grazing, shadowed, saturated & ~ok)
        # count each excluded texel once, under the first reason that applies
        remaining = hasf.copy()
        for k, mk in enumerate(kinds):
            hit = remaining & mk
            excl[:, k] += hit.reshape(Pb, T).sum(1)
            remaining &= ~mk
        Y[:, m] = col.reshape(Pb, T, 3)
        W[:, m] = ok.reshape(Pb, T)
        tsat[:, m] = (ok & saturated).reshape(Pb, T)
    return Y, W, dirs, excl, has, (tnl, trv, tnv, thz, tht, thb, tsat)


def run_block(spec: dict | StageContext, block: int, progress: Progress = _noop,
              may_write: Callable[[], bool] | None = None) -> dict:
    """Extraction, Phong fit, clamp and PCA for patches [block·B, (block+1)·B): writes only that block.

    Just before writing, the block is written only if the store does not already hold it and ``may_write()``
    (the job board's word that the job is still at this attempt's blocks) agrees: a copy of this task that
    lost its message while it computed (its worker cut off from Redis, the block given to another worker)
    would otherwise write over what ``fill`` wrote since. Skipped: ``{"skipped": True, "reason": ...}``."""
    ctx = StageContext.of(spec)
    t0 = time.perf_counter()
    params = ctx.params
    store = open_out(ctx)
    P, B = store.n_patches, store.block_size
    start, stop = block * B, min((block + 1) * B, P)
    if start >= P:  # fewer patches than requested: this block is empty
        return {"block": block, "patches": 0}
    if params.fault_delay_s:
        time.sleep(params.fault_delay_s)
    cap = open_capture(ctx.capture)
    Y, W, dirs, excl, has, terms = extract_block(cap, store, start, stop, params)
    texel_phong = store.attrs.get("phong_normals") == "texel"
    Pb, M, T, C = Y.shape
    S, K = store.patch_size, store.max_rank
    n_has = np.maximum(has.sum(1), 1)
    valid = W.sum(2) >= params.min_texel_fraction * n_has[:, None]
    out = {
        "phong/kd": np.zeros((Pb, S, S, C), np.float32), "phong/ks": np.zeros((Pb, S, S, C), np.float32),
        "phong/p": np.zeros(Pb, np.float32), "phong/diffuse": np.zeros(Pb, np.uint8),
        "phong/lobe": np.zeros(Pb, np.uint8),
        "pca/basis": np.zeros((Pb, K, S, S, C), np.float16),
        "pca/rank": np.zeros(Pb, np.int16), "pca/coeffs": np.zeros((Pb, M, K), np.float32),
        "samples/dirs": dirs, "samples/valid": valid, "samples/filled": np.zeros((Pb, M), bool),
        "samples/texels_seen": W.sum(2).astype(np.int16), "samples/excluded": excl.astype(np.int32),
    }
    if store.has("samples/texel_observations"):
        out["samples/texel_observations"] = (W & valid[..., None]).sum(1).reshape(Pb, S, S).astype(np.int16)
    q = {name: np.zeros(Pb, np.float64) for name in
         ("rank_no_clamp", "rank_pca_only", "rms_error", "rel_error", "phong_rms", "n_clamped",
          "n_valid_samples")}
    exps = params.exponents
    q["n_valid_samples"][:] = valid.sum(1)
    # the Phong fits run on sub-blocks of patches at once (fewer, larger numpy calls) with a float64
    # working set that is the same for any number of images
    sub = max(1, FIT_BATCH_ELEMENTS // max(M * T * C, 1))
    # patches that count the same samples fitted together: a sub-block fits the samples any of its patches
    # counts (compress_block), so ordered by their valid samples (lexicographically) a sub-block of the
    # paper-scale can carries 40 % of the frames instead of 68 % in index order; results are per patch
    seen = np.flatnonzero(valid.any(1))
    order = seen[np.lexsort(valid[seen].T[::-1])]
    for a in range(0, order.size, sub):
        idx = order[a:a + sub]
        pcs = btfmath.compress_block(Y[idx], W[idx], valid[idx], dirs[idx], clamp=params.clamp,
                                     tolerance=params.pca_tolerance, max_rank=K, exponents=exps,
                                     measure=params.pca_error,
                                     terms=tuple(t[idx] for t in terms) if texel_phong else None,
                                     ks_per=params.ks_per,
                                     refit_outliers=params.refit_without_outliers,
                                     diffuse=tuple(params.diffuse),
                                     lobes=tuple(params.lobes), kd_support=params.kd_support)
        for i, pc in zip(idx, pcs, strict=True):
            out["phong/kd"][i] = pc.kd.reshape(S, S, C)
            out["phong/ks"][i] = pc.ks.reshape(S, S, C)
            out["phong/p"][i] = pc.p
            out["phong/diffuse"][i] = pc.diffuse
            out["phong/lobe"][i] = pc.lobe
            out["pca/rank"][i] = pc.rank
            out["pca/basis"][i, :pc.rank] = pc.basis.reshape(pc.rank, S, S, C).astype(np.float16)
            if pc.rank:
                # coefficients against the float16 basis the store keeps, so readers reconstruct exactly this
                b16 = out["pca/basis"][i, :pc.rank].astype(np.float64).reshape(pc.rank, -1)
                target = pc.coeffs @ pc.basis.reshape(pc.rank, -1)
                out["pca/coeffs"][i, :, :pc.rank] = target @ b16.T @ np.linalg.inv(b16 @ b16.T)
            for name in ("rank_no_clamp", "rank_pca_only", "rms_error", "rel_error", "phong_rms", "n_clamped"):
                q[name][i] = getattr(pc, name)
    from lightdome.stores.btf import QUALITY_ARRAYS

    for name, dtype in QUALITY_ARRAYS.items():
        out[f"quality/{name}"] = q[name].astype(dtype)
    done = store.blocks_done()
    if block < done.size and done[block]:
        return {"block": block, "patches": 0, "skipped": True, "reason": BLOCK_ALREADY_WRITTEN}
    if may_write is not None and not may_write():
        return {"block": block, "patches": 0, "skipped": True, "reason": BLOCK_JOB_MOVED_ON}
    store.write_block(start, stop, out)
    store.mark_block_done(block)
    progress("blocks", 1.0, f"block {block}: patches {start}-{stop - 1}")
    return {"block": block, "patches": stop - start, "seconds": time.perf_counter() - t0,
            "peak_rss_mib": peak_rss_mib(), "worker": worker_name()}
