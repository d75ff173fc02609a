"""Stage 0, prepare: check the inputs (capture complete, scan a non-empty mesh of the same scene) and
create the BTF store with its attributes, the measured poses and the sample positions."""

from __future__ import annotations

import time

import numpy as np

from lightdome.core import reflectance
from lightdome.stores.btf import BTFStore

from .common import (
    JobInputError,
    Progress,
    StageContext,
    _noop,
    load_scan,
    open_capture,
    radiometry_attrs,
    record,
    sample_geometry,
)
from .truth import scan_truth

# Phong with the patch's normal and directions ("patch") or each texel's own normal and directions to the
# sample's camera and lamp ("texel", docs/stores.md): a highlight then follows the surface's curvature
# inside a patch instead of lighting the patch as one flat facet. Written to attrs.phong_normals.
PHONG_NORMALS = "texel"


def prepare(spec: dict | StageContext, progress: Progress = _noop) -> dict:
    """Validate the inputs (capture complete, scan a non-empty mesh, same scene) and create the store."""
    ctx = StageContext.of(spec)
    t0 = time.perf_counter()
    cap = open_capture(ctx.capture)
    a = cap.attrs
    for key in ("camera",):
        if key not in a:
            raise JobInputError(f"capture {ctx.capture!r} has no {key!r} attribute")
    written = cap.written_mask()
    if not written.all():
        missing = np.flatnonzero(~written)
        raise JobInputError(f"capture {ctx.capture!r} has {len(missing)} missing frame(s) of "
                            f"{len(written)} (first: {missing[:5].tolist()}); finish or resume the capture")
    if not cap.backgrounds_written().any():
        raise JobInputError(f"capture {ctx.capture!r} has no background plates")
    if not np.all(np.isfinite(cap.measured_poses())):
        raise JobInputError(f"capture {ctx.capture!r} has frames without measured poses")
    mesh = load_scan(ctx.scan, ctx.capture)
    truth = scan_truth(ctx.scan, cap, ctx.capture)
    cap_scene = a.get("scene_name") or (a.get("scene") or {}).get("name")
    if truth and truth.get("scene_name") and cap_scene and truth["scene_name"] != cap_scene:
        raise JobInputError(f"the scan is of scene {truth['scene_name']!r} but the capture is of "
                            f"{cap_scene!r}")
    params = ctx.params
    store = BTFStore.create(ctx.work_path, attrs={
        "camera": a["camera"], "lamp": a.get("lamp"), "capture": ctx.capture, "scan": ctx.scan,
        "capture_session": a.get("session"), "scene_name": cap_scene,
        "clamp": params.clamp, "pca_tolerance": params.pca_tolerance,
        "pca_error": params.pca_error,
        "euler_convention": a.get("euler_convention"), "lambda_convention": a.get("lambda_convention"),
        "radiometry": radiometry_attrs(cap),
        "phong_normals": PHONG_NORMALS,
        **reflectance.store_attrs(),  # diffuse_models, diffuse_formula, lobes, lobe_formula
        "out": ctx.out, "job": ctx.job,
    })
    store.write_array("poses/measured", cap.measured_poses())
    # where the camera and the lamp were, in the object frame, for every sample: a reader of the store
    # needs them (not the Euler convention) for the per-texel Phong factors
    cams, lamps = sample_geometry(cap)
    store.write_array("samples/camera_position", cams)
    store.write_array("samples/lamp_position", lamps)
    progress("prepare", 1.0, f"{cap.n_frames} frames, scan with {len(mesh.triangles)} triangles")
    return record(store, "prepare", t0, {"n_frames": cap.n_frames, "scan_triangles": len(mesh.triangles)})
