"""The pipeline's stages as plain functions: ``stage(spec, progress) -> figures``, one module each.

``spec`` is the job request as a dict (``JobRequest.model_dump()``, plus ``job`` and ``work`` for a job's
tasks); every stage opens the capture read-only and the BTF store for writing, does its work, and records
its figures and timing in the store's ``stages`` attribute. The Celery tasks (``lightdome.pipeline.tasks``)
and the in-process runner (:func:`run_inline`) call the same functions. Sequential stages may write group
attributes; block tasks (:func:`run_block`) run concurrently and write only their own chunks.

Modules: :mod:`.common` (capture and store access, the partial store and its install), :mod:`.prepare`,
:mod:`.silhouettes`, :mod:`.carve`, :mod:`.align`, :mod:`.patches`, :mod:`.blocks` (extraction and fit),
:mod:`.fill`, :mod:`.finalise` (the quality report), :mod:`.truth` (scoring against the simulation's truth);
the geometry (carving, ray casting, registration) is :mod:`lightdome.pipeline.geometry`.
"""

from __future__ import annotations

from lightdome.pipeline.geometry import (  # re-exported: the names stages.py had
    carve_volume,
    hull_masks,
    icp_point_to_plane,
    iou,
    register_scan,
    render_masks,
    render_masks_moved,
)
from lightdome.stores.btf import EXCLUSION_KINDS

from .align import align, refine_on_silhouettes
from .blocks import (
    BLOCK_ALREADY_WRITTEN,
    BLOCK_JOB_MOVED_ON,
    FIT_BATCH_ELEMENTS,
    bilinear,
    extract_block,
    run_block,
)
from .carve import carve
from .common import (
    JobInputError,
    Progress,
    StageContext,
    _noop,
    as_params,
    camera_of,
    frame_gains,
    install,
    is_capture_store,
    lamp_falloff_of,
    lamp_of,
    load_scan,
    mark_started,
    mark_work,
    n_blocks_of,
    nominal_exposure_of,
    open_capture,
    open_out,
    partial_path,
    peak_rss_mib,
    platform_of,
    radiometry_attrs,
    record,
    record_blocks,
    sample_geometry,
    with_work_path,
    work_path,
    worker_name,
)
from .fill import fill, fill_unseen_texels
from .finalise import finalise, quality_report
from .patches import make_patches
from .prepare import PHONG_NORMALS, prepare
from .silhouettes import (
    _plate,
    backdrop_of,
    backdrop_of_noise,
    difference_sigma,
    plate_noise_sigma,
    silhouette_mask,
    silhouette_mask_noise,
    silhouettes,
)
from .truth import alignment_errors, scan_truth, true_masks_for, true_surface

__all__ = [
    "align", "alignment_errors", "BLOCK_ALREADY_WRITTEN", "BLOCK_JOB_MOVED_ON", "as_params", "backdrop_of", "backdrop_of_noise", "bilinear", "camera_of",
    "carve", "carve_volume", "difference_sigma", "EXCLUSION_KINDS", "extract_block", "fill",
    "fill_unseen_texels", "finalise", "FIT_BATCH_ELEMENTS", "frame_gains", "hull_masks", "icp_point_to_plane",
    "install", "iou", "is_capture_store", "JobInputError", "lamp_falloff_of", "lamp_of", "load_scan",
    "make_patches", "mark_started", "mark_work", "n_blocks_of", "nominal_exposure_of", "open_capture", "open_out",
    "partial_path", "peak_rss_mib", "PHONG_NORMALS", "_plate", "plate_noise_sigma", "platform_of", "prepare", "Progress",
    "quality_report", "radiometry_attrs", "record", "record_blocks", "refine_on_silhouettes", "register_scan", "render_masks",
    "render_masks_moved", "run_block", "run_inline", "sample_geometry", "scan_truth", "SEQUENTIAL",
    "silhouette_mask", "silhouette_mask_noise", "silhouettes", "StageContext", "true_masks_for",
    "true_surface", "with_work_path", "work_path", "worker_name",
]

SEQUENTIAL = {"prepare": prepare, "silhouettes": silhouettes, "carve": carve, "align": align,
              "patches": make_patches}


def run_inline(spec: dict, progress: Progress = _noop) -> dict:
    """The whole job in this process (``lightdome process --eager`` and tests)."""
    from lightdome.pipeline import sizing

    ctx = StageContext.of(sizing.resolve(spec))
    try:
        for fn in SEQUENTIAL.values():
            fn(ctx, progress)
        store = open_out(ctx)
        nb = int(store.attrs["n_blocks"])
        results = [run_block(ctx, b, progress) for b in range(nb)]
        record_blocks(ctx, results)
        mark_started(ctx, "fill")
        fill(ctx, progress)
        return finalise(ctx, progress)
    except BaseException as exc:  # the partial store says it will never be finished; out is untouched
        mark_work(ctx, "cancelled" if isinstance(exc, KeyboardInterrupt) else "failed",
                  f"{type(exc).__name__}: {exc}")
        raise
