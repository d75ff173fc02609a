"""Stage 7, fill: samples no texel observed take coefficients from the neighbouring patches, and texels
no sample observed take their appearance from the nearest observed texels."""

from __future__ import annotations

import math
import time

import numpy as np

from lightdome.core import btf as btfmath
from lightdome.stores.btf import BTFStore

from .common import Progress, StageContext, _noop, open_out, record


def fill(spec: dict | StageContext, progress: Progress = _noop) -> dict:
    ctx = StageContext.of(spec)
    t0 = time.perf_counter()
    store = open_out(ctx)
    done = store.blocks_done()
    if not done.all():
        raise RuntimeError(f"blocks not finished: {np.flatnonzero(~done).tolist()}")
    P, B = store.n_patches, store.block_size
    valid = store.valid
    rank = np.asarray(store.rank, np.int64)
    # each patch's coefficients and eigen-textures cut to its rank, read a block at a time: padded to
    # max_rank they were most of the worker's memory (at 2,016 frames 1.0 GiB, 8 copies of 87 MB of
    # mostly padding), and they grew with the frames
    coeffs, bases = [], []
    for a in range(0, P, B):
        block = {n: store._a(f"pca/{n}", slice(a, min(a + B, P))) for n in ("coeffs", "basis")}
        for i, k in enumerate(rank[a:a + B]):
            coeffs.append(np.asarray(block["coeffs"][i, :, :k], np.float64))
            bases.append(np.asarray(block["basis"][i, :k], np.float64).reshape(k, -1 if k else 0))
    new, filled = btfmath.fill_from_neighbours(valid, store.neighbours(), bases, coeffs)
    for a in range(0, P, B):  # the rows below each rank, a block at a time; the padding stays as written
        block = np.array(store._a("pca/coeffs", slice(a, min(a + B, P))), np.float32)
        for i, k in enumerate(rank[a:a + B]):
            block[i, :, :k] = new[a + i]
        store.write_block(a, min(a + B, P), {"pca/coeffs": block})
    store.write_fill(filled)
    never = int((~valid & ~filled).sum())
    figures = {"filled_samples": int(filled.sum()), "unfilled_invalid_samples": never,
               "valid_fraction": float(valid.mean())}
    if ctx.params.fill_unseen and store.has("samples/texel_observations"):
        figures.update(fill_unseen_texels(store, ctx.params.fill_normal_deg))
    progress("fill", 1.0, f"{int(filled.sum())} samples filled")
    return record(store, "fill", t0, figures)


FILL_NEIGHBOURS = 16  # observed texels a never-seen texel takes its appearance from (nearest, similar normal)


def fill_unseen_texels(store: BTFStore, normal_deg: float = 30.0) -> dict:
    """Appearance for the texels no valid sample observed (``samples/texel_observations`` = 0; e.g. the
    bottom cap's centre, which the platform hides in every frame): kd and ks are the inverse-square-distance
    weighted mean of the nearest observed texels on the mesh whose normal is within ``normal_deg`` of the
    texel's (the nearest observed texels at all if none is), so a hole takes the look of the surface around
    it and not of a wall beyond an edge; the residual stays zero. A patch without any observed texel also
    takes the exponent, diffuse model and lobe of the patch nearest its centre. Idempotent (observation
    counts decide, not the values). Writes ``samples/texel_filled`` (P, S, S) bool and returns figures."""
    from scipy.spatial import cKDTree

    lay = store.patch_layout
    ok = np.asarray(lay["texel_face"]) >= 0
    obs = store.texel_observations() > 0
    seen, unseen = ok & obs, ok & ~obs
    P, S = ok.shape[:2]
    figures = {"unseen_fraction": float(unseen.sum() / max(ok.sum(), 1))}
    if not unseen.any() or not seen.any():  # nothing to fill, or nothing to fill from
        store.write_array("samples/texel_filled", np.zeros((P, S, S), bool), chunks=(store.block_size, S, S))
        return {**figures, "filled_texels": 0, "filled_patches": 0}
    pos = np.asarray(lay["texel_position"], np.float64)
    nrm = np.asarray(lay["texel_normal"], np.float64)
    maps = store.phong_arrays("kd", "ks")
    kd, ks = (np.asarray(maps[n], np.float32) for n in ("kd", "ks"))
    si = np.flatnonzero(seen.reshape(-1))
    ui = np.flatnonzero(unseen.reshape(-1))
    pos_f, nrm_f = pos.reshape(-1, 3), nrm.reshape(-1, 3)
    k = min(FILL_NEIGHBOURS * 4, si.size)
    # texel centres lie on regular grids: an unbalanced tree answers this query 6× faster (1.3 s → 0.2 s
    # for 28,000 texels against 325,000 on the paper-scale can), with the same neighbours
    dist, nb = cKDTree(pos_f[si], balanced_tree=False, compact_nodes=False).query(pos_f[ui], k=k)
    dist, nb = dist.reshape(len(ui), k), nb.reshape(len(ui), k)
    cos = np.einsum("uj,ukj->uk", nrm_f[ui], nrm_f[si[nb]])
    similar = cos >= math.cos(math.radians(normal_deg))
    similar[~similar.any(1)] = True  # no observed texel faces the same way nearby: take the nearest
    # the FILL_NEIGHBOURS nearest similar ones (query order is by distance)
    similar &= np.cumsum(similar, axis=1) <= FILL_NEIGHBOURS
    w = np.where(similar, 1.0 / np.maximum(dist, 1e-3) ** 2, 0.0)
    w /= w.sum(1, keepdims=True)
    for arr, name in ((kd, "kd"), (ks, "ks")):
        flat = arr.reshape(-1, arr.shape[-1])
        flat[ui] = np.einsum("uk,ukc->uc", w, flat[si[nb]]).astype(np.float32)
        store.write_phong(**{name: flat.reshape(arr.shape)})
    # patches with no observed texel: patch-wide parameters of the patch that owns most of the weight at the
    # texel nearest their centre
    blind = ~seen.reshape(P, -1).any(1) & ok.reshape(P, -1).any(1)
    if blind.any():
        owner = si[nb] // (S * S)
        centre = np.asarray(lay["centre"], np.float64)
        row_of = {int(t): r for r, t in enumerate(ui)}
        for name, a in store.phong_arrays("p", "diffuse", "lobe").items():
            for p in np.flatnonzero(blind):
                cand = np.flatnonzero(ok[p].reshape(-1))
                t = cand[np.argmin(np.linalg.norm(pos[p].reshape(-1, 3)[cand] - centre[p], axis=1))]
                r = row_of[p * S * S + int(t)]
                votes = np.bincount(owner[r], weights=w[r], minlength=P)
                a[p] = a[int(np.argmax(votes))]
            store.write_phong(**{name: a})
    store.write_array("samples/texel_filled", unseen, chunks=(store.block_size, S, S))
    return {**figures, "filled_texels": int(unseen.sum()), "filled_patches": int(blind.sum())}
