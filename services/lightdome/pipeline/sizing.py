"""Parameters chosen from the capture: the patch count, and with it the texel density.

A texel finer than the camera's pixel on the object holds no more detail (the images do not have it) and
costs samples per texel; a coarser one throws detail away. So, unless the job names ``n_patches``, the
mesh is cut into as many S×S patches as make the texel grid sample the images a little finer than their
pixels, :data:`TEXELS_PER_PIXEL` texels per pixel width at the object's distance (two per pixel area, so
that resampling a frame onto the texels keeps the detail up to the image's own resolution)::

    pixel_mm   = camera distance / fx                    (one pixel, at the object's centre)
    n_patches  = round(scan surface area · TEXELS_PER_PIXEL² / (S · pixel_mm)²)

For the simulated can (640×480, 20° field of view, 600 mm, 34,300 mm² of surface) that is about 1,800 patches
of 14×14, close to the paper's 1,764.

Unless the job names ``block_size``, a block (one chord task, one chunk of the store along P) holds
:data:`DEFAULT_BLOCK_SIZE` patches, or fewer where its observations of every frame (what the per-patch fit
and PCA need at once, :data:`BLOCK_BYTES_PER_OBSERVATION` per patch·frame·texel) would pass
:data:`BLOCK_MEMORY_BYTES`: a worker's memory then stays bounded whatever the number of frames.
"""

from __future__ import annotations

import math

import numpy as np

from lightdome.core.camera import PinholeCamera

MIN_PATCHES, MAX_PATCHES = 16, 20000
TEXELS_PER_PIXEL = math.sqrt(2.0)  # texels per pixel width on the object
DEFAULT_BLOCK_SIZE = 32
# extract_block: the observation (3 float32), its mask, six per-texel terms (float32) and the clipped flag
BLOCK_BYTES_PER_OBSERVATION = 3 * 4 + 1 + 6 * 4 + 1
BLOCK_MEMORY_BYTES = 256 << 20  # a block's observations at most (auto_block_size)


def pixel_pitch_mm(camera: dict) -> float:
    """Width (mm) of one camera pixel on a plane through the object's centre (the world origin)."""
    cam = PinholeCamera.from_dict(camera)
    distance = float(np.linalg.norm(cam.position))
    if not (distance > 0 and cam.fx > 0):
        raise ValueError(f"camera at distance {distance} mm with fx {cam.fx}")
    return distance / float(cam.fx)


def mesh_area_mm2(vertices: np.ndarray, faces: np.ndarray) -> float:
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    return float(0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum())


def auto_patch_count(camera: dict, area_mm2: float, patch_size: int) -> int:
    """Patches of ``patch_size``² texels at :data:`TEXELS_PER_PIXEL` per camera pixel (module docstring)."""
    pitch = pixel_pitch_mm(camera) / TEXELS_PER_PIXEL
    n = round(area_mm2 / (patch_size * pitch) ** 2)
    return int(min(max(n, MIN_PATCHES), MAX_PATCHES))


def auto_block_size(n_frames: int, patch_size: int) -> int:
    """Patches per block: :data:`DEFAULT_BLOCK_SIZE`, or as many as keep a block's observations of
    ``n_frames`` frames within :data:`BLOCK_MEMORY_BYTES` (at least one)."""
    per_patch = max(int(n_frames), 1) * int(patch_size) ** 2 * BLOCK_BYTES_PER_OBSERVATION
    return int(max(1, min(DEFAULT_BLOCK_SIZE, BLOCK_MEMORY_BYTES // per_patch)))


def resolve(spec: dict) -> dict:
    """``spec`` (a JobRequest as a dict) with ``params.n_patches`` and ``params.block_size`` chosen from the
    capture where they are null.

    Raises :class:`lightdome.pipeline.stages.JobInputError` when the capture or the scan cannot be read.
    """
    params = spec["params"]
    if params.get("n_patches") and params.get("block_size"):
        return spec
    from . import stages

    cap = stages.open_capture(spec["capture"])
    if not params.get("block_size"):
        params = {**params, "block_size": auto_block_size(cap.n_frames, int(params["patch_size"]))}
        spec = {**spec, "params": params}
        if params.get("n_patches"):
            return spec
    camera = cap.attrs.get("camera")
    if not camera:
        raise stages.JobInputError(f"capture {spec['capture']!r} has no 'camera' attribute")
    mesh = stages.load_scan(spec.get("scan"), spec["capture"])
    area = mesh_area_mm2(np.asarray(mesh.vertices), np.asarray(mesh.triangles))
    try:
        n = auto_patch_count(camera, area, int(params["patch_size"]))
    except (KeyError, ValueError, ZeroDivisionError) as exc:
        raise stages.JobInputError(f"capture {spec['capture']!r}: camera attributes unusable ({exc})") from exc
    return {**spec, "params": {**params, "n_patches": n}}
