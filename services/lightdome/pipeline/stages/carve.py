"""Stage 2, carve: the visual hull from the silhouettes (voxel carving, marching cubes), and the
silhouettes refined to what the hull covers."""

from __future__ import annotations

import time

import numpy as np

from lightdome.pipeline.geometry import carve_volume, hull_masks, iou

from .common import JobInputError, Progress, StageContext, _noop, camera_of, open_capture, open_out, record
from .truth import true_masks_for


def carve(spec: dict | StageContext, progress: Progress = _noop) -> dict:
    from skimage.measure import marching_cubes

    ctx = StageContext.of(spec)
    t0 = time.perf_counter()
    params = ctx.params
    cap = open_capture(ctx.capture)
    store = open_out(ctx)
    cam = camera_of(cap)
    masks = store.silhouette_masks()
    # dilate by one pixel so discretisation never carves away true surface (in place: every frame's mask is
    # held at once, N·H·W bytes, 0.6 GB for 2,016 frames of 640×480, so no second and third copy of it)
    import cv2

    k = np.ones((3, 3), np.uint8)
    for i in range(len(masks)):
        masks[i] = cv2.dilate(masks[i].astype(np.uint8), k) > 0
    dist = float(np.linalg.norm(cam.position))
    half = 0.5 * min(cam.height / cam.fy, cam.width / cam.fx) * dist  # what the camera sees at the origin
    res = params.voxel_resolution
    occ, g = carve_volume(masks, cap.measured_poses(), cam, res, half, params.carve_tolerance)
    if occ.sum() < 8:
        raise JobInputError("voxel carving left an empty hull: the silhouettes do not agree with the poses")
    step = g[1] - g[0]
    vol = np.pad(occ.astype(np.float32), 1)
    verts, faces, _, _ = marching_cubes(vol, level=0.5, spacing=(step, step, step))
    verts = verts + (g[0] - step)
    store.write_hull(verts.astype(np.float32), faces.astype(np.int32), occ, {"half_mm": half, "resolution": res})
    del masks  # the dilated masks are done with: the refinement below holds the raw and the refined ones
    # Parts that move with the object but are not always outside the plate (the platform's post, seen
    # against its own image in the plate) are carved away by the views where they match the plate; keep
    # only the silhouette pixels the hull covers, so later stages see the object alone.
    raw = store.silhouette_masks()
    refined = hull_masks(occ, g, cam, cap.measured_poses(), dist)
    refined &= raw
    store.write_array("silhouettes/masks", refined, chunks=(1, cam.height, cam.width))
    figures = {"voxels": int(occ.sum()), "voxel_mm": float(step), "hull_volume_mm3": float(occ.sum() * step ** 3),
               "silhouette_pixels_removed": int(raw.sum() - refined.sum())}
    sil = store.attrs.get("stages", {}).get("silhouettes", {})
    if "silhouette_iou_frames" in sil:
        frames = np.asarray(sil["silhouette_iou_frames"])
        truth = true_masks_for(ctx.capture, cap, frames)  # the same frames, scored again on the refined masks
        if truth is not None:
            store.merge_attr("stages", {"silhouettes": {
                **sil, "silhouette_iou_raw": sil["silhouette_iou"],
                "silhouette_iou": float(np.mean([iou(refined[i], t) for i, t in zip(frames, truth, strict=True)]))}})
    progress("carve", 1.0, f"{int(occ.sum())} voxels")
    return record(store, "carve", t0, figures)
