"""Stage 8, finalise: the quality report and provenance, then the partial store
installed at ``out``."""

from __future__ import annotations

import math
import time

import numpy as np

from lightdome.core.reflectance import DIFFUSE_MODELS, LOBES
from lightdome.stores.btf import EXCLUSION_KINDS, BTFStore

from .common import Progress, StageContext, _installed_by, _noop, install, open_out, record


def byte_figures(counts: dict) -> dict:
    """The report's figures of :meth:`BTFStore.byte_counts`."""
    return {"compression_ratio": counts["compression_ratio"], "raw_object_bytes": counts["raw_object_bytes"],
            "store_data_bytes": counts["renderer"],
            "store_bytes": {k: counts[k] for k in ("appearance", "geometry", "metadata", "other", "total")}}


def quality_report(store: BTFStore) -> dict:
    """The quality figures of a finished store (also ``lightdome report``)."""
    st = store.attrs.get("stages") or {}
    q = store.quality_arrays()
    rank = np.asarray(store.rank).astype(float)
    nvs = q["n_valid_samples"]
    used = nvs > 0
    rnc = q["rank_no_clamp"].astype(float)
    rpo = q["rank_pca_only"].astype(float)

    def mean(a):
        return float(a[used].mean()) if used.any() else 0.0

    counts = store.byte_counts()  # every byte a renderer reads against the object's captured pixels
    excl = store.exclusions().sum(0)
    al = st.get("align", {})
    alignment = {k: al[k] for k in ("rotation_error_deg", "translation_error_mm", "axis_error_deg",
                                    "surface_rms_mm", "surface_rms_floor_mm", "rotation_error_raw_deg",
                                    "translation_error_raw_mm", "mean_point_error_mm", "symmetry_rms_mm",
                                    "symmetry_used", "continuous_symmetries", "true_surface",
                                    "reprojection_iou", "icp_fitness", "icp_rmse_mm") if k in al}
    timings = {k: v.get("seconds") for k, v in st.items() if isinstance(v, dict) and "seconds" in v}
    if "patches" in st and "fill" in st and "started_at" in st.get("fill", {}):
        timings["blocks"] = round(st["fill"]["started_at"] - st["patches"]["finished_at"], 4)
    # peak resident memory: per stage (blocks: the largest block task), and per worker process over the job
    peak = {k: v["peak_rss_mib"] for k, v in st.items() if isinstance(v, dict) and "peak_rss_mib" in v}
    workers: dict[str, float] = {}
    for v in st.values():
        marks = dict((v.get("workers") or {}) if isinstance(v, dict) else {})
        if isinstance(v, dict) and v.get("worker"):
            marks[v["worker"]] = v.get("peak_rss_mib")
        for w, mib in marks.items():
            if isinstance(mib, int | float):
                workers[w] = max(workers.get(w, 0.0), float(mib))
    rms = q["rms_error"]
    # the store's reconstruction of the captured samples over the object's texels, as PSNR (the samples
    # are 8-bit units at unit irradiance): an in-sample figure, weighted by each patch's valid samples
    w = nvs[used].astype(np.float64)
    mse = float(np.sum(w * rms[used].astype(np.float64) ** 2) / w.sum()) if used.any() and w.sum() > 0 else None
    fit_psnr = (float("inf") if mse == 0 else 10 * math.log10(255.0 ** 2 / mse)) if mse is not None else None
    return {
        "images_per_patch": {"fit": 2.0, "pca": mean(rank), "total": 2.0 + mean(rank),
                             "no_clamp": 2.0 + mean(rnc), "pca_only": mean(rpo)},
        **byte_figures(counts),
        "rms_error": float(rms[used].mean()) if used.any() else None,
        "fit_psnr_object_db": fit_psnr,
        "phong_rms": mean(q["phong_rms"]),
        "rel_error": mean(q["rel_error"]),
        "patches_with_data": int(used.sum()), "n_patches": store.n_patches,
        "excluded_texel_samples": {k: int(v) for k, v in zip(EXCLUSION_KINDS, excl, strict=True)},
        # patches (with data) per diffuse model the fit chose
        "diffuse_models": {name: int(np.sum(used & (store.diffuse_models() == i)))
                           for i, name in enumerate(DIFFUSE_MODELS)},
        "lobes": {name: int(np.sum(used & (store.lobes() == i))) for i, name in enumerate(LOBES)},
        "alignment": alignment,
        "silhouette_iou": st.get("silhouettes", {}).get("silhouette_iou"),
        "hull_iou": al.get("hull_iou"),
        "fill": {k: st.get("fill", {}).get(k) for k in ("filled_samples", "unfilled_invalid_samples",
                                                         "valid_fraction", "filled_texels", "filled_patches",
                                                         "unseen_fraction")},
        "timings_s": timings,
        "peak_rss_mib": peak,
        "workers_peak_rss_mib": workers,
    }


def finalise(spec: dict | StageContext, progress: Progress = _noop, extra_provenance: dict | None = None) -> dict:
    import warnings

    ctx = StageContext.of(spec)
    t0 = time.perf_counter()
    done = _installed_by(ctx)
    if done is not None:  # a redelivered finalise: this job's store is already in place
        return done
    store = open_out(ctx)
    if ctx.params.pack and "storage" not in store.attrs:  # (a redelivered finalise finds it packed)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # zarr warns of v3 features it calls unstable while arrays are rewritten
            store.pack(normal_smoothing_mm=ctx.params.normal_smoothing_mm)
        store = BTFStore.open(store.url, "r+")
    rep = quality_report(store)
    rep["timings_s"]["total"] = round(sum(v for k, v in rep["timings_s"].items() if v and k != "total"), 4)
    store.update_attrs(quality=rep, status="success", provenance={
        "capture": ctx.capture, "capture_session": store.attrs.get("capture_session"),
        "scan": ctx.scan, "parameters": ctx.submitted_params or ctx.params.model_dump(), "versions": store.attrs.get("versions"),
        "timings_s": rep["timings_s"], **(extra_provenance or {})})
    record(store, "finalise", t0, {})
    # the bytes once more, now that every attribute is written: the report's ratio is the installed store's
    # (it had counted consolidated metadata that the attribute writes drop again: 13.36:1 for 13.88:1)
    rep.update(byte_figures(store.byte_counts()))
    store.update_attrs(quality=rep)
    install(ctx)
    progress("finalise", 1.0, "done")
    return rep
