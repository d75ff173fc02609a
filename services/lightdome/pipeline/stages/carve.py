"""Stage 2, carve: the visual hull from the silhouettes (voxel carving, marching cubes), and the
silhouettes refined to what the hull covers."""

from __future__ import annotations

import time

import numpy as np

from lightdome.pipeline.geometry import carve_volume, hull_masks, iou

from .common import JobInputError, Progress, StageContext, _noop, camera_of, open_capture, open_out, record
from .truth import true_masks_for

MASK_BATCH = 64  # frames whose masks carve holds at once while it refines them


class _DilatedMasks:
    """The silhouettes of ``store`` as carve_volume reads them, frame by frame: each read from the store and
    dilated by one pixel when it is asked for (the frames are visited once, in order)."""

    def __init__(self, store, n: int):
        self.store, self.n = store, n
        self.kernel = np.ones((3, 3), np.uint8)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> np.ndarray:
        import cv2

        return cv2.dilate(np.asarray(self.store._a("silhouettes/masks", int(i))).astype(np.uint8), self.kernel) > 0


def carve(spec: dict | StageContext, progress: Progress = _noop) -> dict:
    from skimage.measure import marching_cubes

    ctx = StageContext.of(spec)
    t0 = time.perf_counter()
    params = ctx.params
    cap = open_capture(ctx.capture)
    store = open_out(ctx)
    cam = camera_of(cap)
    n_frames = store.group["silhouettes/masks"].shape[0]
    # one frame's mask at a time, dilated by one pixel so discretisation never carves away true surface:
    # every frame's mask at once was N·H·W bytes (0.6 GB for 2,016 frames of 640×480), three copies of it
    # the worker's peak of the job (1.7 GB)
    dilated = _DilatedMasks(store, n_frames)
    dist = float(np.linalg.norm(cam.position))
    half = 0.5 * min(cam.height / cam.fy, cam.width / cam.fx) * dist  # what the camera sees at the origin
    res = params.voxel_resolution
    poses = cap.measured_poses()
    occ, g = carve_volume(dilated, poses, cam, res, half, params.carve_tolerance)
    if occ.sum() < 8:
        raise JobInputError("voxel carving left an empty hull: the silhouettes do not agree with the poses")
    step = g[1] - g[0]
    vol = np.pad(occ.astype(np.float32), 1)
    verts, faces, _, _ = marching_cubes(vol, level=0.5, spacing=(step, step, step))
    verts = verts + (g[0] - step)
    store.write_hull(verts.astype(np.float32), faces.astype(np.int32), occ, {"half_mm": half, "resolution": res})
    # Parts that move with the object but are not always outside the plate (the platform's post, seen
    # against its own image in the plate) are carved away by the views where they match the plate; keep
    # only the silhouette pixels the hull covers, so later stages see the object alone. A batch of frames at
    # a time, each written over its raw masks once it is read.
    removed = 0
    for a in range(0, n_frames, MASK_BATCH):
        b = min(a + MASK_BATCH, n_frames)
        raw = np.asarray(store._a("silhouettes/masks", slice(a, b)), bool)
        refined = hull_masks(occ, g, cam, poses[a:b], dist) & raw
        store.write_block(a, b, {"silhouettes/masks": refined})
        removed += int(raw.sum() - refined.sum())
    figures = {"voxels": int(occ.sum()), "voxel_mm": float(step), "hull_volume_mm3": float(occ.sum() * step ** 3),
               "silhouette_pixels_removed": removed}
    sil = store.attrs.get("stages", {}).get("silhouettes", {})
    if "silhouette_iou_frames" in sil:
        frames = np.asarray(sil["silhouette_iou_frames"])
        truth = true_masks_for(ctx.capture, cap, frames)  # the same frames, scored again on the refined masks
        if truth is not None:
            store.merge_attr("stages", {"silhouettes": {
                **sil, "silhouette_iou_raw": sil["silhouette_iou"],
                "silhouette_iou": float(np.mean([iou(store._a("silhouettes/masks", int(i)), t)
                                                 for i, t in zip(frames, truth, strict=True)]))}})
    progress("carve", 1.0, f"{int(occ.sum())} voxels")
    return record(store, "carve", t0, figures)
