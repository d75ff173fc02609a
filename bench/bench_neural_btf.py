"""Neural BTF decoder vs the store's Phong + residual PCA at held-out samples, at matched bytes (not a test).

    PYTHONPATH=services .venv/bin/python bench/bench_neural_btf.py STORE.btf.zarr [--capture CAPTURE.zarr]
        [--patches 300] [--holdout 0.2] [--seed 0] [--scales 0.5,1,2] [--tolerances 0.03,0.01,0.003]
        [--steps 3000] [--batch 4096] [--hidden 64] [--layers 2] [--threads 1] [--cache DIR] [--json OUT]

Issue 14. Needs PyTorch (``pip install -e '.[neural]'``). Both methods see the same data:

* the texel samples of ``--patches`` random patches (those with at least 6 valid samples), extracted from the
  capture exactly as the pipeline does (``pipeline.stages.blocks.extract_block``: visibility, shadows,
  radiometry, the store's own parameters from ``provenance.parameters``); a sample is valid as in the
  pipeline (≥ ``min_texel_fraction`` of the patch's texels observed);
* per patch, a random ``--holdout`` fraction of its valid samples (at least one; fixed seed) is held out;
* **Phong + PCA** (the paper's method, the store's): ``core.btf.compress_block`` with the store's parameters
  on the training samples only; at a held-out sample the Phong/GGX term from the texels' own normals and
  directions plus the residual PCA coefficients interpolated between the training samples with the
  renderer's default Shepard weights (``core.interp``), as a render of a new view/light does. Rows at
  other PCA tolerances give its rate–distortion; ``Phong only`` drops the eigen-textures;
* **neural** (``pipeline.neural``): a latent code per texel and one MLP (latent, l, v, h) → RGB per object,
  trained on the training samples; the latent size is the largest for which codes + network fit in ``--scales`` ×
  the bytes of Phong + PCA at the store's tolerance.

Bytes are counted raw at float16 for both (2 bytes a value; the patch's lobe and diffuse model 1 byte each):
Phong + PCA = kd (T·3) + ks (3 per patch with ks_per="patch", else T·3) + exponent + rank·(T·3 eigen-textures +
one coefficient per training sample); neural = P·T·d codes + the MLP's weights and biases. Not counted for
either: geometry, and the sample directions/validity the PCA's interpolation also needs (4 values per
training sample). Scores over the held-out samples' observed texels, values clipped to [0, 255]: PSNR (8-bit
peak) pooled over all of them, the median of the per-sample PSNRs, and relative RMSE ‖pred − obs‖ / ‖obs‖.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "services"))

from lightdome.core import btf as btfmath  # noqa: E402
from lightdome.core import interp  # noqa: E402
from lightdome.pipeline.stages.blocks import FIT_BATCH_ELEMENTS, extract_block  # noqa: E402
from lightdome.pipeline.stages.common import as_params, open_capture  # noqa: E402
from lightdome.stores.btf import BTFStore  # noqa: E402

MIN_VALID = 6
PATCH_ARRAYS = ("patches/texel_position", "patches/texel_normal", "patches/texel_face", "patches/frame",
                "patches/centre")


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def extract(store_url: str, capture_url: str | None, n_patches: int, seed: int, cache: Path | None) -> dict:
    """Observations of a random subset of patches (the pipeline's extraction), cached as .npz."""
    store = BTFStore.open(store_url)
    params = as_params(store.provenance["parameters"])
    capture_url = capture_url or store.attrs["capture"]
    key = f"{Path(store_url.rstrip('/')).name}-{n_patches}-{seed}.npz"
    if cache is not None and (cache / key).exists():
        log(f"extraction from cache {cache / key}")
        d = dict(np.load(cache / key))
        d["params"] = params
        return d
    # validity of the store's samples, to choose patches that have enough of them (re-derived below)
    rng = np.random.default_rng(seed)
    candidates = np.flatnonzero(store.valid.sum(1) >= MIN_VALID)
    sel = np.sort(rng.choice(candidates, size=min(n_patches, candidates.size), replace=False))
    # a stand-in for the store holding only the chosen patches (extract_block reads store.group[...][a:b])
    group = {name: np.asarray(store._a(name))[sel] for name in PATCH_ARRAYS}
    group["mesh/vertices"] = np.asarray(store._a("mesh/vertices"))
    group["mesh/faces"] = np.asarray(store._a("mesh/faces"))
    sub = SimpleNamespace(group=group, patch_size=store.patch_size)
    t0 = time.perf_counter()
    Y, W, dirs, _, has, terms = extract_block(open_capture(capture_url), sub, 0, len(sel), params)
    log(f"extracted {len(sel)} patches × {Y.shape[1]} frames in {time.perf_counter() - t0:.0f} s")
    n_has = np.maximum(has.sum(1), 1)
    valid = W.sum(2) >= params.min_texel_fraction * n_has[:, None]
    d = {"patches": sel, "Y": Y, "W": W, "dirs": dirs, "valid": valid,
         **{f"term{i}": t for i, t in enumerate(terms)}}
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        np.savez(cache / key, **d)
    d["params"] = params
    return d


def split(valid: np.ndarray, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, test) masks (P, M): per patch a random ``fraction`` of its valid samples (≥ 1) held out."""
    rng = np.random.default_rng(seed + 1)
    test = np.zeros_like(valid)
    for p in range(valid.shape[0]):
        rows = np.flatnonzero(valid[p])
        k = max(1, int(round(fraction * rows.size)))
        test[p, rng.choice(rows, size=k, replace=False)] = True
    return valid & ~test, test


def scores(pred: np.ndarray, Y: np.ndarray, mask: np.ndarray) -> dict:
    """PSNR and relative RMSE over the texels where ``mask`` (…, T) is true, values clipped to [0, 255]."""
    p = np.clip(pred, 0, 255)[mask]
    y = np.clip(Y, 0, 255)[mask]
    mse = float(np.mean((p - y) ** 2))
    # per sample (patch, frame): the PSNR over its texels, and the median of those (a few held-out highlights
    # dominate the pooled figure)
    e = np.where(mask[..., None], (np.clip(pred, 0, 255) - np.clip(Y, 0, 255)) ** 2, 0.0).sum((-1, -2))
    n = 3 * mask.sum(-1)
    per = 10 * np.log10(255.0 ** 2 / np.maximum(e[n > 0] / n[n > 0], 1e-12))
    return {"psnr": 10 * np.log10(255.0 ** 2 / max(mse, 1e-12)),
            "rel_rmse": float(np.sqrt(np.sum((p - y) ** 2) / max(np.sum(y ** 2), 1e-12))),
            "median_sample_psnr": float(np.median(per))}


def f16(a) -> np.ndarray:
    return np.asarray(a, np.float64).astype(np.float16).astype(np.float64)


def phong_pca(d: dict, train: np.ndarray, test: np.ndarray, tolerance: float) -> dict:
    """The store's fit on the training samples; predictions at every sample (train: the fit, test: Shepard-
    interpolated coefficients), float16-rounded maps; bytes at float16."""
    params = d["params"]
    Y, W, dirs = d["Y"], d["W"], d["dirs"]
    terms = tuple(d[f"term{i}"] for i in range(7))
    P, M, T, C = Y.shape
    t0 = time.perf_counter()
    sub = max(1, FIT_BATCH_ELEMENTS // max(M * T * C, 1))
    fits = []
    for a in range(0, P, sub):
        idx = np.arange(a, min(a + sub, P))
        fits += btfmath.compress_block(Y[idx], W[idx], train[idx], dirs[idx], clamp=params.clamp,
                                       tolerance=tolerance, max_rank=params.max_rank, exponents=params.exponents,
                                       measure=params.pca_error, terms=tuple(t[idx] for t in terms),
                                       ks_per=params.ks_per, refit_outliers=params.refit_without_outliers,
                                       diffuse=tuple(params.diffuse), lobes=tuple(params.lobes))
    seconds = time.perf_counter() - t0
    emb = interp.embed(dirs)  # (P, M, 4)
    w = interp.shepard_weights(emb, train, emb)  # (P, M, M): weights of the training samples at every sample
    pred = np.zeros_like(Y)
    phong = np.zeros_like(Y)
    n_values = 0
    ks_values = 3 if params.ks_per == "patch" else T * C
    for p, fit in enumerate(fits):
        kd, ks = f16(fit.kd), f16(fit.ks)
        ph = btfmath.phong_eval(kd, ks, float(np.float16(fit.p)), dirs[p],
                                tuple(t[p].astype(np.float64) for t in terms[:6]), fit.diffuse, fit.lobe)
        phong[p] = ph
        coeffs = f16(fit.coeffs)  # (M, k), zero for non-training samples
        c = np.where(train[p][:, None], coeffs, w[p] @ coeffs)  # fitted at training samples, interpolated else
        basis = f16(fit.basis).reshape(fit.rank, T * C)
        pred[p] = ph + (c @ basis).reshape(M, T, C)
        n_values += T * C + ks_values + 1 + fit.rank * (T * C + int(train[p].sum()))
    nbytes = 2 * n_values + 2 * P  # + lobe and diffuse model, one byte each
    phong_bytes = 2 * P * (T * C + ks_values + 1) + 2 * P
    ranks = np.array([f.rank for f in fits])
    return {"pred": pred, "phong": phong, "bytes": nbytes, "phong_bytes": phong_bytes, "seconds": seconds,
            "mean_rank": float(ranks.mean())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("store")
    ap.add_argument("--capture", default=None, help="the store's capture (default: its attrs.capture)")
    ap.add_argument("--patches", type=int, default=300)
    ap.add_argument("--holdout", type=float, default=0.2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scales", default="0.5,1,2", help="neural bytes as multiples of Phong + PCA's")
    ap.add_argument("--tolerances", default=None,
                    help="PCA tolerances for Phong + PCA rows (default: 3×, 1×, 1/3× the store's)")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--hidden", type=int, default=64)
    ap.add_argument("--layers", type=int, default=2)
    ap.add_argument("--lr", type=float, default=5e-3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cache", type=Path, default=None, help="folder for the extracted samples (.npz)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    from lightdome.pipeline.neural import DecoderConfig, network_values, train_decoder

    d = extract(args.store, args.capture, args.patches, args.seed, args.cache)
    params = d["params"]
    Y, W, dirs, valid = d["Y"], d["W"], d["dirs"], d["valid"]
    P, M, T, C = Y.shape
    train, test = split(valid, args.holdout, args.seed)
    mtrain, mtest = W & train[..., None], W & test[..., None]
    log(f"{P} patches, {int(train.sum())} training / {int(test.sum())} held-out samples, "
        f"{int(mtest.sum())} held-out texels")
    tol0 = params.pca_tolerance
    tols = ([float(t) for t in args.tolerances.split(",")] if args.tolerances
            else [3 * tol0, tol0, tol0 / 3])
    if tol0 not in tols:
        tols.append(tol0)
    rows = []
    ref_bytes = None
    for tol in tols:
        r = phong_pca(d, train, test, tol)
        if tol == tol0:
            ref_bytes = r["bytes"]
            rows.append({"method": "Phong only (store's fit)", "bytes": r["phong_bytes"],
                         **scores(r["phong"], Y, mtest), "train_psnr": scores(r["phong"], Y, mtrain)["psnr"],
                         "seconds": r["seconds"], "detail": "eigen-textures dropped"})
        rows.append({"method": f"Phong + PCA tol {tol:g}", "bytes": r["bytes"], **scores(r["pred"], Y, mtest),
                     "train_psnr": scores(r["pred"], Y, mtrain)["psnr"], "seconds": r["seconds"],
                     "detail": f"mean rank {r['mean_rank']:.2f}" + (" (store's)" if tol == tol0 else "")})
        log(f"Phong + PCA tol {tol:g}: {rows[-1]['psnr']:.2f} dB held out, {r['bytes']} B")
    for scale in [float(s) for s in args.scales.split(",")]:
        target = scale * ref_bytes
        net = 2 * network_values(1, args.hidden, args.layers)
        dim = max(1, int((target - net) // (2 * P * T)))  # at most the target (never more bytes)
        cfg = DecoderConfig(latent_dim=dim, hidden=args.hidden, layers=args.layers, steps=args.steps,
                            batch=args.batch, lr=args.lr, seed=args.seed, threads=args.threads)
        log(f"neural ×{scale:g}: latent {dim}, hidden {args.hidden}×{args.layers}")
        model = train_decoder(Y, mtrain, dirs, cfg, log=log).rounded(np.float16)
        pred = model.predict(np.arange(P), dirs)
        rows.append({"method": f"neural d={dim} ({scale:g}× bytes)", "bytes": model.nbytes(2),
                     **scores(pred, Y, mtest), "train_psnr": scores(pred, Y, mtrain)["psnr"],
                     "seconds": model.seconds,
                     "detail": f"net {2 * network_values(dim, args.hidden, args.layers)} B, {args.steps} steps"})
        log(f"  {rows[-1]['psnr']:.2f} dB held out, {model.nbytes(2)} B, {model.seconds:.0f} s")
    print(f"\n{args.store}: {P} random patches of {T} texels (seed {args.seed}), {M} frames; "
          f"{int(train.sum())} training / {int(test.sum())} held-out samples; float16 bytes")
    print(f"{'method':32s} {'bytes':>9s} {'B/texel':>8s} {'held-out PSNR':>14s} {'median/sample':>14s} "
          f"{'rel RMSE':>9s} {'train PSNR':>11s} {'fit s':>7s}  detail")
    for r in rows:
        print(f"{r['method']:32s} {r['bytes']:9d} {r['bytes'] / (P * T):8.2f} {r['psnr']:11.2f} dB "
              f"{r['median_sample_psnr']:11.2f} dB {r['rel_rmse']:9.4f} {r['train_psnr']:8.2f} dB "
              f"{r['seconds']:7.1f}  {r['detail']}")
    if args.json:
        args.json.write_text(json.dumps({"store": args.store, "patches": P, "texels": T, "frames": M,
                                         "train_samples": int(train.sum()), "test_samples": int(test.sum()),
                                         "rows": rows}, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
