"""The pipeline's stages as plain functions: ``stage(spec, progress) -> figures``.

``spec`` is the job request as a dict (``JobRequest.model_dump()``); every stage opens the capture
read-only and the BTF store for writing, does its work, and records its figures and timing in the store's
``stages`` attribute. The Celery tasks (``lightdome.pipeline.tasks``) and the in-process runner call the
same functions. Sequential stages may write group attributes; block tasks (``run_block``) run
concurrently and write only their own chunks.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from lightdome.core import btf as btfmath
from lightdome.core import patches as patchmath
from lightdome.core.camera import PinholeCamera
from lightdome.core.conventions import lamp_position, local_angles, normalize, object_rotation
from lightdome.core.shading import falloff_weight
from lightdome.stores.btf import EXCLUSION_KINDS, BTFStore
from lightdome.stores.capture import CaptureStore

Progress = Callable[[str, float, str], None]
# Phong with the patch's normal and directions ("patch") or each texel's own normal and directions to the
# sample's camera and lamp ("texel", docs/stores.md): a highlight then follows the surface's curvature
# inside a patch instead of lighting the patch as one flat facet. Written to attrs.phong_normals.
PHONG_NORMALS = "texel"


class JobInputError(ValueError):
    """Bad input: the job fails with this message (never retried)."""


def _noop(stage: str, fraction: float, message: str = "") -> None:
    pass


# ---- shared helpers ---------------------------------------------------------------------------------
def open_capture(url: str) -> CaptureStore:
    try:
        return CaptureStore.open(url, mode="r")
    except (FileNotFoundError, ValueError) as exc:
        raise JobInputError(f"capture {url!r} cannot be opened as a capture store: {exc}") from exc
    except Exception as exc:  # zarr raises several kinds for a missing group
        raise JobInputError(f"capture {url!r} cannot be opened: {type(exc).__name__}: {exc}") from exc


def load_scan(path: str):
    """The scan as an Open3D TriangleMesh, or JobInputError if it is missing, not a mesh, or empty."""
    import open3d as o3d

    p = Path(path)
    if not p.is_file():
        raise JobInputError(f"scan {path!r} does not exist")
    mesh = o3d.io.read_triangle_mesh(str(p))
    if len(mesh.triangles) == 0 or len(mesh.vertices) < 4:
        raise JobInputError(f"scan {path!r} is not a triangle mesh or is empty "
                            f"({len(mesh.vertices)} vertices, {len(mesh.triangles)} triangles)")
    v = np.asarray(mesh.vertices)
    if not np.all(np.isfinite(v)):
        raise JobInputError(f"scan {path!r} has non-finite vertices")
    return mesh


def scan_truth(scan_path: str) -> dict | None:
    """The scan's true scan→object transform where the simulator wrote one beside the PLY."""
    p = Path(scan_path)
    for cand in (p.with_suffix(".truth.json"), p.with_suffix(".json"), Path(str(p) + ".json"),
                 p.parent / (p.stem + "_truth.json")):
        if cand.is_file():
            try:
                d = json.loads(cand.read_text())
            except json.JSONDecodeError:
                continue
            for key in ("object_from_scan", "T_object_from_scan", "T_object_scan", "transform", "T", "matrix"):
                if key in d:
                    T = np.asarray(d[key], dtype=float)
                    if T.shape == (4, 4):
                        return {"T": T, "scene_name": d.get("scene_name") or d.get("scene"),
                                "path": str(cand)}
    return None


def camera_of(cap: CaptureStore) -> PinholeCamera:
    return PinholeCamera.from_dict(cap.attrs["camera"])


def lamp_of(cap: CaptureStore) -> tuple[float, float]:
    lamp = cap.attrs.get("lamp") or {}
    return float(lamp.get("distance_mm", 500.0)), float(lamp.get("intensity", 1.0))


def lamp_falloff_of(cap: CaptureStore) -> str:
    """How the capture lamp's irradiance falls with distance (``inverse_square`` unless stated)."""
    f = (cap.attrs.get("lamp") or {}).get("falloff") or "inverse_square"
    if f not in ("inverse_square", "inverse", "none"):
        raise JobInputError(f"capture lamp falloff {f!r} is not one of inverse_square, inverse, none")
    return f


def platform_of(cap: CaptureStore):
    """The capture's platform (``RigConfig.platform``), or None where the capture does not describe one."""
    from pydantic import ValidationError

    from lightdome.models.rig_config import PlatformConfig

    p = cap.attrs.get("platform")
    if p is None:
        return None
    try:
        return PlatformConfig.model_validate(p)
    except ValidationError as exc:
        raise JobInputError(f"the capture's platform description is not valid: {exc.errors()[0]['msg']}") from exc


def platform_triangles(platform, object_bottom_y: float) -> tuple[np.ndarray, np.ndarray]:
    """The platform's disc and post as closed triangle cylinders on the Y axis (object frame), the disc's top
    ``gap_mm`` below ``object_bottom_y``."""
    import open3d as o3d

    top = object_bottom_y - platform.gap_mm
    parts = []  # (radius, height, centre y)
    if platform.disc_radius_mm > 0:
        parts.append((platform.disc_radius_mm, platform.disc_thickness_mm, top - 0.5 * platform.disc_thickness_mm))
    if platform.post_radius_mm > 0 and platform.post_length_mm > 0:
        parts.append((platform.post_radius_mm, platform.post_length_mm,
                      top - platform.disc_thickness_mm - 0.5 * platform.post_length_mm))
    verts, faces, off = [], [], 0
    for radius, height, cy in parts:
        m = o3d.geometry.TriangleMesh.create_cylinder(radius=radius, height=height, resolution=64)
        v = np.asarray(m.vertices)[:, [0, 2, 1]] + [0.0, cy, 0.0]  # Open3D's axis is z; ours is y
        verts.append(v)
        faces.append(np.asarray(m.triangles) + off)
        off += len(v)
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    return np.concatenate(verts), np.concatenate(faces)


def nominal_exposure_of(cap: CaptureStore) -> tuple[float, str]:
    """The exposure (ms) the BTF is normalised to, and where it came from.

    The camera's default exposure: the simulated scene's camera (whose images at that exposure the truth
    renders), else the rig configuration's camera, else the median exposure of the frames.
    """
    a = cap.attrs
    cam = (a.get("scene") or {}).get("camera") or {}
    if cam.get("exposure_ms"):
        return float(cam["exposure_ms"]), "scene camera exposure_ms"
    rig_cam = (a.get("rig_config") or {}).get("camera") or {}
    if rig_cam.get("exposure_ms"):
        return float(rig_cam["exposure_ms"]), "rig_config camera exposure_ms"
    exp = np.asarray(cap.read("exposure_ms"), np.float64)
    exp = exp[np.isfinite(exp) & (exp > 0)]
    return (float(np.median(exp)) if exp.size else 1.0), "median frame exposure_ms"


def frame_gains(cap: CaptureStore) -> np.ndarray:
    """(N,) exposure of each frame relative to the nominal exposure (1 where a frame has none recorded)."""
    nominal, _ = nominal_exposure_of(cap)
    exp = np.asarray(cap.read("exposure_ms"), np.float64)
    return np.where(np.isfinite(exp) & (exp > 0), exp / nominal, 1.0)


def radiometry_attrs(cap: CaptureStore) -> dict:
    """The store's radiometric convention (docs/stores.md, attrs ``radiometry``)."""
    d, intensity = lamp_of(cap)
    nominal, source = nominal_exposure_of(cap)
    return {
        "convention": "unit_irradiance",
        "units": "8-bit image units of the capture camera at the nominal exposure",
        "nominal_exposure_ms": nominal, "nominal_exposure_source": source,
        "lamp_distance_mm": d, "lamp_intensity": intensity, "capture_falloff": lamp_falloff_of(cap),
        "meaning": "each sample divided by the capture lamp's falloff weight w(d) at its texel (w = 1 at the "
                   "lamp distance D; (D/d)^2 for inverse_square) and by its frame's exposure / nominal "
                   "exposure: values are what the capture lamp (its intensity and colour) would give at "
                   "distance D from the texel, imaged at the nominal exposure. Renderers multiply by the "
                   "request's falloff weight and intensity.",
    }


def sample_geometry(cap: CaptureStore) -> tuple[np.ndarray, np.ndarray]:
    """Camera and lamp positions (M, 3) in the object frame at every frame's measured pose."""
    cam = camera_of(cap)
    lamp_d, _ = lamp_of(cap)
    poses = cap.measured_poses()
    cams = np.zeros((len(poses), 3))
    lamps = np.zeros((len(poses), 3))
    for m, pose in enumerate(poses):
        R = object_rotation(*pose[:3])
        cams[m] = R.T @ cam.position
        lamps[m] = R.T @ lamp_position(pose[3], lamp_d)
    return cams, lamps


def record(store: BTFStore, stage: str, t0: float, figures: dict) -> dict:
    figures = dict(figures)
    figures["seconds"] = round(time.perf_counter() - t0, 4)
    figures["finished_at"] = time.time()
    prev = dict((store.attrs.get("stages") or {}).get(stage) or {})
    prev.update(figures)
    store.merge_attr("stages", {stage: prev})
    return figures


def partial_path(out: str, job_id: str) -> str:
    """Where job ``job_id`` writes the store it will install at ``out``: beside it, named so that no
    reader takes it for an object (``<out>.partial-<job>``; the render service lists ``*.zarr`` only).
    Object-storage URLs are written in place (no atomic rename there)."""
    if "://" in out:
        return out
    return f"{out.rstrip('/')}.partial-{job_id}"


def with_work_path(spec: dict, job_id: str) -> dict:
    """The spec every task of job ``job_id`` gets: the request plus ``job`` and ``work`` (the partial store)."""
    return {**spec, "job": job_id, "work": partial_path(spec["out"], job_id)}


def work_path(spec: dict) -> str:
    """The store the stages write: the job's partial store (``spec["work"]``), else ``out`` itself
    (``run_inline`` without a job id, tests)."""
    return spec.get("work") or spec["out"]


def open_out(spec: dict) -> BTFStore:
    return BTFStore.open(work_path(spec), mode="r+")


def is_capture_store(path: str | Path) -> bool:
    """Whether ``path`` is (or lies inside) a zarr group with capture attributes."""
    p = Path(path).resolve()
    for q in (p, *p.parents):
        meta = q / "zarr.json"
        if meta.is_file():
            try:
                attrs = json.loads(meta.read_text()).get("attributes") or {}
            except (OSError, ValueError, AttributeError):
                continue
            if "lightdome_capture_version" in attrs:
                return True
    return False


def mark_work(spec: dict, status: str, reason: str | None = None) -> None:
    """Best effort: set ``status`` (failed / cancelled) and ``reason`` on the job's own partial store, so
    nobody takes it for a store being written. Never touches an installed store."""
    work = work_path(spec)
    if work == spec["out"] and "://" not in work:
        return
    try:
        if "://" not in work and not (Path(work) / "zarr.json").is_file():
            return
        BTFStore.open(work, mode="r+").update_attrs(status=status, reason=reason)
    except Exception:  # a store that cannot even be opened stays as it is; the job board has the error
        pass


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux ``renameat2(RENAME_EXCHANGE)``); False where unsupported."""
    import ctypes
    import os

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    rc = fn(at_fdcwd, os.fsencode(str(a)), at_fdcwd, os.fsencode(str(b)), rename_exchange)
    return rc == 0


def install(spec: dict) -> str:
    """Put the finished partial store in place at ``out``: a plain rename where nothing is there; over an
    existing store only with ``replace`` (an atomic exchange, then the old store is removed, so ``out``
    always holds a complete store). Returns ``out``."""
    import os
    import shutil

    work, out = work_path(spec), spec["out"]
    if work == out:
        return out
    w, o = Path(work), Path(out)
    if not o.exists() and not o.is_symlink():
        os.rename(w, o)
        return out
    if not spec.get("replace"):
        raise JobInputError(f"out {out!r} exists (written since the job was submitted) and the job was not "
                            "submitted with replace: true; the new store is left at " + repr(work))
    if is_capture_store(o) or not (o / "zarr.json").is_file():
        raise JobInputError(f"out {out!r} is not a BTF store; it is never replaced")
    if _exchange(w, o):
        shutil.rmtree(w)  # now the old store
        return out
    old = Path(f"{out.rstrip('/')}.old-{spec.get('job', 'inline')}")
    os.rename(o, old)
    try:
        os.rename(w, o)
    except OSError:
        os.rename(old, o)
        raise
    shutil.rmtree(old)
    return out


def n_blocks_of(params: dict) -> int:
    return math.ceil(params["n_patches"] / params["block_size"])


def iou(a: np.ndarray, b: np.ndarray) -> float:
    u = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / u) if u else 1.0


# ---- 0. prepare -------------------------------------------------------------------------------------
def prepare(spec: dict, progress: Progress = _noop) -> dict:
    """Validate the inputs (capture complete, scan a non-empty mesh, same scene) and create the store."""
    t0 = time.perf_counter()
    cap = open_capture(spec["capture"])
    a = cap.attrs
    for key in ("camera",):
        if key not in a:
            raise JobInputError(f"capture {spec['capture']!r} has no {key!r} attribute")
    written = cap.written_mask()
    if not written.all():
        missing = np.flatnonzero(~written)
        raise JobInputError(f"capture {spec['capture']!r} has {len(missing)} missing frame(s) of "
                            f"{len(written)} (first: {missing[:5].tolist()}); finish or resume the capture")
    if not cap.backgrounds_written().any():
        raise JobInputError(f"capture {spec['capture']!r} has no background plates")
    if not np.all(np.isfinite(cap.measured_poses())):
        raise JobInputError(f"capture {spec['capture']!r} has frames without measured poses")
    mesh = load_scan(spec["scan"])
    truth = scan_truth(spec["scan"])
    cap_scene = a.get("scene_name") or (a.get("scene") or {}).get("name")
    if truth and truth.get("scene_name") and cap_scene and truth["scene_name"] != cap_scene:
        raise JobInputError(f"the scan is of scene {truth['scene_name']!r} but the capture is of "
                            f"{cap_scene!r}")
    params = spec["params"]
    store = BTFStore.create(work_path(spec), attrs={
        "camera": a["camera"], "lamp": a.get("lamp"), "capture": spec["capture"], "scan": spec["scan"],
        "capture_session": a.get("session"), "scene_name": cap_scene,
        "clamp": params["clamp"], "pca_tolerance": params["pca_tolerance"],
        "pca_error": params.get("pca_error", "energy"),
        "euler_convention": a.get("euler_convention"), "lambda_convention": a.get("lambda_convention"),
        "radiometry": radiometry_attrs(cap),
        "phong_normals": PHONG_NORMALS,
        "diffuse_models": list(btfmath.DIFFUSE_MODELS),
        "diffuse_formula": btfmath.COUPLED_FORMULA,
        "lobes": list(btfmath.LOBES), "lobe_formula": btfmath.LOBE_FORMULA,
        "out": spec["out"], "job": spec.get("job"),
    })
    store.write_array("poses/measured", cap.measured_poses())
    # where the camera and the lamp were, in the object frame, for every sample: a reader of the store
    # needs them (not the Euler convention) for the per-texel Phong factors
    cams, lamps = sample_geometry(cap)
    store.write_array("samples/camera_position", cams)
    store.write_array("samples/lamp_position", lamps)
    progress("prepare", 1.0, f"{cap.n_frames} frames, scan with {len(mesh.triangles)} triangles")
    return record(store, "prepare", t0, {"n_frames": cap.n_frames, "scan_triangles": len(mesh.triangles)})


# ---- 1. silhouettes ---------------------------------------------------------------------------------
def silhouette_mask(image: np.ndarray, plate: np.ndarray, threshold: float, kernel_px: int,
                    backdrop: np.ndarray | None = None) -> np.ndarray:
    """Background subtraction: max-channel difference, open/close, largest connected component, holes filled."""
    import cv2

    m = cv2.GaussianBlur(_max_channel_absdiff(image, plate), (3, 3), 0) > threshold
    # The plate shows the platform at rest; where it moved away the backdrop appears and differs from the
    # plate too (a "ghost"). Such pixels look like the backdrop: compare with the plate's backdrop alone.
    backdrop = backdrop_of(plate, threshold) if backdrop is None else backdrop
    m &= cv2.GaussianBlur(_max_channel_absdiff(image, backdrop), (3, 3), 0) > threshold
    m = m.astype(np.uint8)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (kernel_px, kernel_px))
    m = cv2.morphologyEx(m, cv2.MORPH_OPEN, k)
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, k)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return np.zeros(m.shape, bool)
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    comp = (labels == best).astype(np.uint8)
    # fill holes (dark or plate-coloured areas inside the object): flood the outside from the border
    h, w = comp.shape
    flood = np.pad(comp, 1).copy()
    ffmask = np.zeros((h + 4, w + 4), np.uint8)
    cv2.floodFill(flood, ffmask, (0, 0), 2)
    return (flood[1:-1, 1:-1] != 2)


def _max_channel_absdiff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """max over channels of |a − b| for uint8 images (H, W, C), as uint8 (OpenCV: ~20× numpy's int16 path)."""
    import cv2

    d = cv2.absdiff(np.ascontiguousarray(a, np.uint8), np.ascontiguousarray(b, np.uint8))
    if d.ndim == 2:
        return d
    out = d[:, :, 0].copy()
    for c in range(1, d.shape[2]):
        out = cv2.max(out, np.ascontiguousarray(d[:, :, c]))
    return out


def plate_noise_sigma(plates: np.ndarray) -> np.ndarray:
    """Per-channel σ (8-bit levels) of the camera noise in images (K, H, W, C): the background plates, or
    a few frames (mostly backdrop).

    Differences of neighbouring pixels are noise wherever the backdrop is smooth (nearly everywhere); their
    robust spread, trimmed at 4σ so the platform's, the object's and the backdrop's edges do not count, is
    √2 σ. Several images are pooled (≥ 0.3 levels: quantisation)."""
    ds = []
    for p in np.asarray(plates):
        p = np.asarray(p, np.float32).reshape(p.shape[0], p.shape[1], -1)
        ds.append((p[:, 1:] - p[:, :-1]).reshape(-1, p.shape[2]))
        ds.append((p[1:] - p[:-1]).reshape(-1, p.shape[2]))
    dd = np.concatenate(ds)
    s0 = np.maximum(1.4826 * np.median(np.abs(dd), axis=0), 0.5)
    out = [dd[:, c][np.abs(dd[:, c]) < 4 * s0[c]].std() / math.sqrt(2) for c in range(dd.shape[1])]
    return np.maximum(np.asarray(out, np.float64), 0.3)


def difference_sigma(cap: CaptureStore, n_frames: int = 4) -> np.ndarray:
    """Per-channel σ of (frame − plate): the plates' noise (:func:`plate_noise_sigma`) and that of a few
    frames spread over the capture, in quadrature (a plate may be an average, or noise-free)."""
    ok = cap.backgrounds_written()
    plates = cap.read("backgrounds")[ok]
    idx = np.unique(np.linspace(0, cap.n_frames - 1, min(n_frames, cap.n_frames)).round().astype(int))
    frames = np.stack([cap.image(int(i)) for i in idx])
    return np.sqrt(plate_noise_sigma(plates) ** 2 + plate_noise_sigma(frames) ** 2)


def _noise_distance(image: np.ndarray, ref: np.ndarray, sigma: np.ndarray, ksize: int = 3) -> np.ndarray:
    """Colour distance of ``image`` to ``ref`` in units of the noise of their difference (``sigma``, per
    channel): the per-channel difference, Gaussian-smoothed over ksize² (which divides its σ by √Σw²),
    divided by its σ and summed over channels in quadrature (Mahalanobis with a diagonal noise model): a
    grey part a few levels off a grey backdrop in every channel counts as much as one far off in a single
    channel, which the max-channel threshold cannot see."""
    import cv2

    diff = image.astype(np.float32) - ref.astype(np.float32)
    g = cv2.getGaussianKernel(ksize, 0)
    gain = float(np.sqrt(((g @ g.T) ** 2).sum()))
    if ksize > 1:
        diff = cv2.GaussianBlur(diff, (ksize, ksize), 0)
    diff = diff.reshape(diff.shape[0], diff.shape[1], -1) / (np.asarray(sigma, np.float32) * gain)
    return np.sqrt((diff ** 2).sum(axis=2))


def _fill_holes(comp: np.ndarray) -> np.ndarray:
    """``comp`` (H, W) with every region not connected to the border set (flood from outside)."""
    import cv2

    h, w = comp.shape
    flood = np.pad(comp.astype(np.uint8), 1).copy()
    ffmask = np.zeros((h + 4, w + 4), np.uint8)
    cv2.floodFill(flood, ffmask, (0, 0), 2)
    return flood[1:-1, 1:-1] != 2


def silhouette_mask_noise(image: np.ndarray, plate: np.ndarray, backdrop: np.ndarray, sigma: np.ndarray, *,
                          low: float = 4.0, high: float = 8.0, kernel_px: int = 3, refine: str = "alpha",
                          min_part: float = 0.1) -> np.ndarray:
    """Background subtraction against a noise model (docs/pipeline.md "silhouettes").

    ``sigma``: per-channel σ of image − plate (:func:`difference_sigma`). A pixel's distance is the smaller of
    its noise-normalised colour distances to the plate and to the plate's backdrop (the platform's ghost,
    see :func:`silhouette_mask`). Hysteresis: pixels beyond ``low`` σ form the candidate regions, and a
    region is kept when it holds a pixel beyond ``high`` σ and is at least ``min_part`` of the largest
    one; open/close by ``kernel_px``, holes filled. ``refine``: "alpha" moves the border to where the
    pixel is at least half object (its colour along the line from the backdrop to the object's colour
    next to it; a sensitive threshold otherwise takes in the edge pixels that are mostly backdrop);
    "grabcut" re-labels a band around the border with OpenCV's GrabCut initialised from it; "none"."""
    import cv2

    dp = _noise_distance(image, plate, sigma)
    db = _noise_distance(image, backdrop, sigma)
    dm = np.minimum(dp, db)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (kernel_px, kernel_px))
    m = (dm > low).astype(np.uint8)
    m = cv2.morphologyEx(m, cv2.MORPH_OPEN, k)
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, k)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return np.zeros(m.shape, bool)
    strong = np.bincount(labels[dm > high], minlength=n)
    area = stats[:, cv2.CC_STAT_AREA].astype(np.int64)
    area[0] = strong[0] = 0
    keep = (strong > 0) & (area >= min_part * area.max())
    if not keep.any():
        return np.zeros(m.shape, bool)
    mask = _fill_holes(keep[labels])
    if refine == "alpha":
        ref = np.where((dp <= db)[..., None], plate, backdrop).astype(np.float32)
        img = image.astype(np.float32)
        inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(np.float32)
        cnt = cv2.boxFilter(inner, -1, (7, 7), normalize=False)
        fg = cv2.boxFilter(img * inner[..., None], -1, (7, 7), normalize=False) / np.maximum(cnt, 1)[..., None]
        fb = fg - ref
        contrast = (fb ** 2).sum(axis=2)
        alpha = ((img - ref) * fb).sum(axis=2) / np.maximum(contrast, 1e-6)
        # only where the object's colour stands clear of the backdrop is the fraction meaningful
        clear = contrast > (6.0 * float(np.mean(sigma))) ** 2
        mask &= ~((inner == 0) & (cnt > 0) & clear & (alpha < 0.5))
    elif refine == "grabcut":
        sure = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        sure &= dm > high
        near = cv2.dilate(mask.astype(np.uint8), np.ones((15, 15), np.uint8)) > 0
        gc = np.full(mask.shape, cv2.GC_PR_BGD, np.uint8)
        gc[mask] = cv2.GC_PR_FGD
        gc[sure] = cv2.GC_FGD
        gc[~near] = cv2.GC_BGD
        if (gc == cv2.GC_FGD).any() and (gc == cv2.GC_BGD).any():
            bgm, fgm = np.zeros((1, 65)), np.zeros((1, 65))
            cv2.grabCut(np.ascontiguousarray(image[..., :3], np.uint8), gc, None, bgm, fgm, 3,
                        cv2.GC_INIT_WITH_MASK)
            g = ((gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)).astype(np.uint8)
            n, labels, stats, _ = cv2.connectedComponentsWithStats(g, connectivity=8)
            if n > 1:
                mask = _fill_holes(labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA])))
    return mask


def backdrop_of(plate: np.ndarray, threshold: float) -> np.ndarray:
    """The plate with thin foreground (the platform at rest) replaced by the surrounding backdrop."""
    import cv2

    k = max(5, (plate.shape[0] // 8) | 1)  # odd, wider than the platform's post
    smooth = cv2.medianBlur(plate, min(k, 255))
    odd = np.abs(plate.astype(np.int16) - smooth.astype(np.int16)).max(axis=2) > threshold
    out = plate.copy()
    out[odd] = smooth[odd]
    return out


def backdrop_of_noise(plate: np.ndarray, sigma: np.ndarray, low: float) -> np.ndarray:
    """:func:`backdrop_of` with the noise model: the platform at rest is where the plate is more than
    ``low`` σ from its median-filtered self (a black platform before a dark backdrop is within any fixed
    threshold of it), widened by a pixel for its blended edges."""
    import cv2

    k = max(5, (plate.shape[0] // 8) | 1)
    smooth = cv2.medianBlur(plate, min(k, 255))
    odd = (_noise_distance(plate, smooth, sigma) > low).astype(np.uint8)
    odd = cv2.dilate(odd, np.ones((3, 3), np.uint8)) > 0
    out = plate.copy()
    out[odd] = smooth[odd]
    return out


def _plate(cap: CaptureStore, lam: float, threshold: float, sigma: np.ndarray | None = None,
           low: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """The plate for lamp angle ``lam`` and its backdrop (:func:`backdrop_of`, or with the noise model
    ``sigma`` :func:`backdrop_of_noise`), read and computed once per capture object."""
    cache = cap.__dict__.setdefault("_plate_cache", {})
    key = (float(lam), float(threshold)) if sigma is None else (float(lam), tuple(np.round(sigma, 6)), low)
    if key not in cache:
        plate = cap.background_for(lam)
        cache[key] = (plate, backdrop_of(plate, threshold) if sigma is None else
                      backdrop_of_noise(plate, sigma, low))
    return cache[key]


def _plate_platform(cap: CaptureStore, lam: float, threshold: float, cam: PinholeCamera) -> np.ndarray:
    """Pixels (H, W) where the plate for lamp angle ``lam`` differs from its backdrop (the platform at
    rest), dilated by a few pixels."""
    import cv2

    plate, backdrop = _plate(cap, lam, threshold)
    m = (_max_channel_absdiff(plate, backdrop) > threshold).astype(np.uint8)
    r = max(2, cam.width // 160)
    return cv2.dilate(m, np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0


def true_masks_for(capture_url: str, cap: CaptureStore, frames: np.ndarray) -> np.ndarray | None:
    """Ground-truth object masks of ``frames`` where the capture is simulated, else None.

    The built-in synthetic capture leaves ``true_masks.npy`` beside the store; a capture of the simulated
    dome carries its scene in the attributes, and the simulator's truth renderer labels the object pixels.
    """
    p = Path(capture_url).parent / "true_masks.npy"
    if p.is_file():
        m = np.load(p)
        return m[frames] if m.shape[0] == cap.n_frames else None
    scene = cap.attrs.get("scene")
    if not isinstance(scene, dict) or "shape" not in scene or "camera" not in scene:
        return None
    try:
        from lightdome.sim.truth import LABEL_OBJECT, TruthRenderer
    except ImportError:
        return None
    try:
        renderer = TruthRenderer(scene)
    except Exception:  # a scene of an older simulator: no truth, no score
        return None
    poses = cap.measured_poses()
    return np.stack([renderer.render_pose(*poses[i]).labels == LABEL_OBJECT for i in frames])


def silhouettes(spec: dict, progress: Progress = _noop) -> dict:
    t0 = time.perf_counter()
    params = spec["params"]
    cap = open_capture(spec["capture"])
    store = open_out(spec)
    poses = cap.measured_poses()
    N = cap.n_frames
    cam = camera_of(cap)
    masks = np.zeros((N, cam.height, cam.width), bool)
    method = params.get("silhouette_method", "threshold")
    figures: dict = {"method": method}
    if method == "noise":
        sigma = difference_sigma(cap)
        figures["noise_sigma"] = [round(float(x), 3) for x in sigma]
    for i, image in enumerate(_frames(cap)):
        if method == "noise":
            low = params.get("silhouette_low_sigma", 4.0)
            plate, backdrop = _plate(cap, poses[i, 3], params["silhouette_threshold"], sigma, low)
            masks[i] = silhouette_mask_noise(
                image, plate, backdrop, sigma, low=low,
                high=params.get("silhouette_high_sigma", 8.0), kernel_px=params["morphology_px"],
                refine=params.get("silhouette_refine", "alpha"))
        else:
            plate, backdrop = _plate(cap, poses[i, 3], params["silhouette_threshold"])
            masks[i] = silhouette_mask(image, plate, params["silhouette_threshold"], params["morphology_px"],
                                       backdrop)
        if i % 8 == 7:
            progress("silhouettes", (i + 1) / N, f"frame {i + 1}/{N}")
    store.write_array("silhouettes/masks", masks, chunks=(1, cam.height, cam.width))
    empty = int((masks.reshape(N, -1).sum(1) == 0).sum())
    if empty == N:
        raise JobInputError("no silhouette found in any frame: the object is not in the images")
    figures.update({"empty_frames": empty, "mean_area_px": float(masks.reshape(N, -1).sum(1).mean())})
    # score against the truth on a few frames spread over the capture (rendering truth is not free)
    frames = np.unique(np.linspace(0, N - 1, min(N, params.get("truth_frames", 6))).round().astype(int))
    truth = true_masks_for(spec["capture"], cap, frames)
    if truth is not None and truth.shape[1:] == masks.shape[1:]:
        figures["silhouette_iou"] = float(np.mean([iou(masks[i], t) for i, t in zip(frames, truth, strict=True)]))
        figures["silhouette_iou_frames"] = frames.tolist()
        # kept for the carve stage's score of the refined masks (rendering the truth is not free)
        store.write_array("truth/silhouette_masks", truth, chunks=(1, cam.height, cam.width))
    progress("silhouettes", 1.0, "masks stored")
    return record(store, "silhouettes", t0, figures)


# ---- 2. carving ---------------------------------------------------------------------------------------
def carve_volume(masks: np.ndarray, poses: np.ndarray, cam: PinholeCamera, res: int, half: float,
                 tolerance: int = 0):
    """Occupancy (res,res,res) of voxel centres on [-half, half]³ (object frame) inside every mask, or
    outside at most ``tolerance`` of them (a part missed by a few silhouettes survives)."""
    g = (np.arange(res) + 0.5) / res * 2 * half - half
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    pts = np.stack([X, Y, Z], -1).reshape(-1, 3)
    occ = np.ones(len(pts), bool)
    misses = np.zeros(len(pts), np.int32)
    H, W = cam.height, cam.width
    for i in range(len(masks)):
        R = object_rotation(*poses[i, :3])
        idx = np.flatnonzero(occ)
        uv, z = cam.project(pts[idx] @ R.T)
        u = np.round(uv[:, 0]).astype(np.int64)
        v = np.round(uv[:, 1]).astype(np.int64)
        inside = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (z > 0)
        keep = np.zeros(len(idx), bool)
        keep[inside] = masks[i][v[inside], u[inside]]
        misses[idx[~keep]] += 1
        occ[idx[~keep]] = misses[idx[~keep]] <= tolerance
    return occ.reshape(res, res, res), g


def carve(spec: dict, progress: Progress = _noop) -> dict:
    from skimage.measure import marching_cubes

    t0 = time.perf_counter()
    params = spec["params"]
    cap = open_capture(spec["capture"])
    store = open_out(spec)
    cam = camera_of(cap)
    masks = np.asarray(store.group["silhouettes/masks"][...])
    # dilate by one pixel so discretisation never carves away true surface
    import cv2

    k = np.ones((3, 3), np.uint8)
    masks = np.stack([cv2.dilate(m.astype(np.uint8), k) > 0 for m in masks])
    dist = float(np.linalg.norm(cam.position))
    half = 0.5 * min(cam.height / cam.fy, cam.width / cam.fx) * dist  # what the camera sees at the origin
    res = params["voxel_resolution"]
    occ, g = carve_volume(masks, cap.measured_poses(), cam, res, half, params.get("carve_tolerance", 0))
    if occ.sum() < 8:
        raise JobInputError("voxel carving left an empty hull: the silhouettes do not agree with the poses")
    step = g[1] - g[0]
    vol = np.pad(occ.astype(np.float32), 1)
    verts, faces, _, _ = marching_cubes(vol, level=0.5, spacing=(step, step, step))
    verts = verts + (g[0] - step)
    store.write_array("hull/vertices", verts.astype(np.float32))
    store.write_array("hull/faces", faces.astype(np.int32))
    store.write_array("hull/occupancy", occ)
    store.update_attrs(hull_grid={"half_mm": half, "resolution": res})
    # Parts that move with the object but are not always outside the plate (the platform's post, seen
    # against its own image in the plate) are carved away by the views where they match the plate; keep
    # only the silhouette pixels the hull covers, so later stages see the object alone.
    raw = np.asarray(store.group["silhouettes/masks"][...])
    refined = hull_masks(occ, g, cam, cap.measured_poses(), dist) & raw
    store.write_array("silhouettes/masks", refined, chunks=(1, cam.height, cam.width))
    figures = {"voxels": int(occ.sum()), "voxel_mm": float(step), "hull_volume_mm3": float(occ.sum() * step ** 3),
               "silhouette_pixels_removed": int(raw.sum() - refined.sum())}
    sil = store.attrs.get("stages", {}).get("silhouettes", {})
    if "silhouette_iou_frames" in sil:
        frames = np.asarray(sil["silhouette_iou_frames"])
        truth = (np.asarray(store.group["truth/silhouette_masks"][...]) if "truth/silhouette_masks" in store.group
                 else true_masks_for(spec["capture"], cap, frames))
        if truth is not None:
            store.merge_attr("stages", {"silhouettes": {
                **sil, "silhouette_iou_raw": sil["silhouette_iou"],
                "silhouette_iou": float(np.mean([iou(refined[i], t) for i, t in zip(frames, truth, strict=True)]))}})
    progress("carve", 1.0, f"{int(occ.sum())} voxels")
    return record(store, "carve", t0, figures)


def hull_masks(occ: np.ndarray, g: np.ndarray, cam: PinholeCamera, poses: np.ndarray, dist: float) -> np.ndarray:
    """Where the carved volume projects in every frame (voxel centres splatted, then closed)."""
    import cv2

    step = g[1] - g[0]
    idx = np.argwhere(occ)
    pts = g[idx]
    px = max(1, int(np.ceil(step * cam.fx / dist)))  # one voxel in pixels
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 3, 2 * px + 3))
    out = np.zeros((len(poses), cam.height, cam.width), bool)
    for i, pose in enumerate(poses):
        uv, z = cam.project(pts @ object_rotation(*pose[:3]).T)
        u = np.round(uv[:, 0]).astype(int)
        v = np.round(uv[:, 1]).astype(int)
        ok = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height) & (z > 0)
        m = np.zeros((cam.height, cam.width), np.uint8)
        m[v[ok], u[ok]] = 1
        out[i] = cv2.morphologyEx(cv2.dilate(m, k), cv2.MORPH_CLOSE, k) > 0
    return out


# ---- 3. alignment ------------------------------------------------------------------------------------
def _raycast_scene(vertices: np.ndarray, faces: np.ndarray, *more: tuple[np.ndarray, np.ndarray]):
    """An Open3D ray-casting scene of a triangle mesh (and of further ``(vertices, faces)`` occluders)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    for v, f in ((vertices, faces), *more):
        if len(f):
            scene.add_triangles(o3d.core.Tensor(np.asarray(v, np.float32)), o3d.core.Tensor(np.asarray(f, np.uint32)))
    return scene


def render_masks(vertices, faces, cam: PinholeCamera, poses: np.ndarray, step: int = 1) -> np.ndarray:
    """Masks of the mesh (object frame) seen under each pose, by ray casting every ``step``-th pixel."""
    import open3d as o3d

    scene = _raycast_scene(vertices, faces)
    origin, dirs = cam.pixel_rays()
    dirs = dirs[::step, ::step]
    h, w = dirs.shape[:2]
    out = np.zeros((len(poses), h, w), bool)
    for i, pose in enumerate(poses):
        R = object_rotation(*pose[:3])
        d = dirs.reshape(-1, 3) @ R
        o = np.broadcast_to(R.T @ origin, d.shape)
        t = scene.cast_rays(o3d.core.Tensor(np.hstack([o, d]).astype(np.float32)))["t_hit"].numpy()
        out[i] = np.isfinite(t).reshape(h, w)
    return out


def render_masks_moved(scene, T: np.ndarray, cam: PinholeCamera, poses: np.ndarray, step: int = 1,
                       rays: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Like :func:`render_masks` for the mesh moved by T (scene built once in the mesh's own frame):
    the rays are moved by T⁻¹ instead of the mesh by T. ``rays``: ``cam.pixel_rays()`` already subsampled
    by ``step`` (the alignment scores hundreds of poses with the same camera)."""
    import open3d as o3d

    if rays is None:
        origin, dirs = cam.pixel_rays()
        dirs = dirs[::step, ::step]
    else:
        origin, dirs = rays
    h, w = dirs.shape[:2]
    flat = dirs.reshape(-1, 3)
    Ti = np.linalg.inv(T)
    out = np.zeros((len(poses), h, w), bool)
    buf = np.empty((len(flat), 6), np.float32)
    for i, pose in enumerate(poses):
        R = object_rotation(*pose[:3])
        buf[:, 3:] = flat @ (R @ Ti[:3, :3].T)
        buf[:, :3] = Ti[:3, :3] @ (R.T @ origin) + Ti[:3, 3]
        out[i] = np.isfinite(scene.cast_rays(o3d.core.Tensor(buf))["t_hit"].numpy()).reshape(h, w)
    return out


def _transform(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ T[:3, :3].T + T[:3, 3]


def _pose_matrix(x: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.deg2rad(x[:3])).as_matrix()
    T[:3, 3] = x[3:]
    return T


def register_scan(scan_mesh, hull_v, hull_f, voxel: float, seed: int = 0, score=None, keep: int = 6):
    """FPFH + RANSAC global registration and 24 principal-axis starts, each through a coarse robust (Tukey)
    point-to-plane ICP; the ``keep`` best distinct coarse poses (by ``score(T)``, higher is better; by ICP
    fitness without it) go through the finer ICP scales. Returns [(T, fitness, rmse)]."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    hull = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(hull_v.astype(np.float64)),
                                     o3d.utility.Vector3iVector(hull_f.astype(np.int32)))
    # point sets from the vertices (not random surface samples: the store must not depend on the run)
    src = o3d.geometry.PointCloud(scan_mesh.vertices).voxel_down_sample(voxel)
    dst = o3d.geometry.PointCloud(hull.vertices).voxel_down_sample(voxel)
    kn = o3d.geometry.KDTreeSearchParamHybrid(radius=voxel * 2.5, max_nn=30)
    for pc in (src, dst):
        pc.estimate_normals(kn)
        pc.orient_normals_towards_camera_location(pc.get_center() * 0 + np.array([0.0, 0.0, 0.0]))
        # normals point inwards after orienting to the centre: flip so they point out
        pc.normals = o3d.utility.Vector3dVector(-np.asarray(pc.normals))
    fk = o3d.geometry.KDTreeSearchParamHybrid(radius=voxel * 5, max_nn=100)
    fs = reg.compute_fpfh_feature(src, fk)
    fd = reg.compute_fpfh_feature(dst, fk)
    ransac = reg.registration_ransac_based_on_feature_matching(
        src, dst, fs, fd, False, voxel * 2.0,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(voxel * 2.0)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    starts = [np.asarray(ransac.transformation)] + _principal_axis_starts(np.asarray(src.points),
                                                                           np.asarray(dst.points))
    sp, dp, dn = np.asarray(src.points), np.asarray(dst.points), np.asarray(dst.normals)
    # Coarse ICP from every start on a quarter of the scan's points; only the best few distinct poses it
    # reaches are worth the finer scales (refining all 25 was most of the stage's time).
    coarse = [icp_point_to_plane(sp[::4], dp, dn, T0, voxel * 4.0, voxel * 4.0) for T0 in starts]
    ranked = sorted(range(len(coarse)), key=lambda i: (-(score(coarse[i][0]) if score else coarse[i][1]), i))
    chosen: list[np.ndarray] = []
    for i in ranked:
        T = coarse[i][0]
        if all(_rotation_angle(T[:3, :3] @ U[:3, :3].T) > 2.0 or np.linalg.norm(T[:3, 3] - U[:3, 3]) > voxel
               for U in chosen):
            chosen.append(T)
        if len(chosen) == keep:
            break
    out = []
    for T in chosen:
        fitness = rmse = 0.0
        for scale, kk in ((2.0, 1.0), (1.0, 0.5)):
            T, fitness, rmse = icp_point_to_plane(sp, dp, dn, T, voxel * scale, voxel * kk * 2)
        out.append((T, fitness, rmse))
    return out


def icp_point_to_plane(src: np.ndarray, dst: np.ndarray, dst_normals: np.ndarray, T0: np.ndarray,
                       max_dist: float, tukey_k: float, iterations: int = 40):
    """Robust point-to-plane ICP with Tukey's biweight (an M-estimator, as in Wheeler's method).

    The same algorithm as ``o3d.pipelines.registration.registration_icp`` with
    ``TransformationEstimationPointToPlane(TukeyLoss(k))``, in numpy so that it is bit-for-bit
    deterministic (Open3D's parallel reductions are not, and the store must not depend on the run).
    Returns (T, fitness = share of source points with a correspondence, inlier RMSE).
    """
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    tree = cKDTree(dst)
    T = np.array(T0, dtype=np.float64)
    fitness, rmse = 0.0, 0.0
    for _ in range(iterations):
        p = src @ T[:3, :3].T + T[:3, 3]
        d, idx = tree.query(p, distance_upper_bound=max_dist, workers=-1)  # same result on any thread count
        ok = np.isfinite(d)
        if ok.sum() < 6:
            break
        pp, q, n = p[ok], dst[idx[ok]], dst_normals[idx[ok]]
        r = np.sum((pp - q) * n, axis=1)
        w = np.where(np.abs(r) < tukey_k, (1 - (r / tukey_k) ** 2) ** 2, 0.0)
        fitness, rmse = float(ok.mean()), float(np.sqrt(np.mean(r ** 2)))
        A = np.hstack([np.cross(pp, n), n])
        H = A.T @ (w[:, None] * A) + 1e-9 * np.eye(6)
        x = np.linalg.solve(H, -(A.T @ (w * r)))
        D = np.eye(4)
        D[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
        D[:3, 3] = x[3:]
        T = D @ T
        if np.linalg.norm(x) < 1e-9:
            break
    return T, fitness, rmse


def _principal_axis_starts(src: np.ndarray, dst: np.ndarray) -> list[np.ndarray]:
    """Starts for ICP besides RANSAC: the scan's principal axes mapped onto the hull's under each of the
    24 rotations of the cube (centre on centre).

    RANSAC on FPFH features of a blocky visual hull can fail, and a roundish object has ill-defined axes;
    these starts make the global step robust, and the silhouettes pick the right one.
    """
    from scipy.spatial.transform import Rotation

    cs, cd = src.mean(0), dst.mean(0)
    _, _, vs = np.linalg.svd(src - cs, full_matrices=False)
    _, _, vd = np.linalg.svd(dst - cd, full_matrices=False)
    vs = vs * np.linalg.det(vs)
    vd = vd * np.linalg.det(vd)
    out = []
    for G in Rotation.create_group("O").as_matrix():
        R = vd.T @ np.round(G) @ vs
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = cd - R @ cs
        out.append(T)
    return out


def _rotation_angle(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


COARSE_CANDIDATES = 3  # distinct ICP results refined on the coarse silhouette score
COARSE_REFINE_FEV = 45  # score evaluations of each coarse refinement
FINE_REFINE_FEV = 40  # score evaluations of the final full-resolution silhouette refinement (0: none)
FINE_REFINE_FRAMES = 8  # frames it scores


def refine_on_silhouettes(T: np.ndarray, score, centre: np.ndarray, voxel: float, maxfev: int = 45):
    """Powell search over a small rotation about ``centre`` and a translation maximising ``score(T)``."""
    from scipy.optimize import minimize

    C = np.eye(4)
    C[:3, 3] = centre
    Ci = np.eye(4)
    Ci[:3, 3] = -centre

    def moved(x):
        return C @ _pose_matrix(x) @ Ci @ T  # rotation (deg, rotation vector) about the centre, then mm

    r = minimize(lambda x: 1.0 - score(moved(x)), np.zeros(6), method="Powell",
                 options={"maxfev": maxfev, "xtol": 0.05, "ftol": 1e-4,
                          "direc": np.diag([1.0, 1.0, 1.0, voxel / 4, voxel / 4, voxel / 4])})
    Tr = moved(r.x)
    return Tr, score(Tr)


def align(spec: dict, progress: Progress = _noop) -> dict:
    """Align the scan to the visual hull, then refine on the silhouettes; write the aligned mesh."""
    t0 = time.perf_counter()
    params = spec["params"]
    cap = open_capture(spec["capture"])
    store = open_out(spec)
    cam = camera_of(cap)
    poses = cap.measured_poses()
    scan = load_scan(spec["scan"])
    sv = np.asarray(scan.vertices, dtype=np.float64)
    sf = np.asarray(scan.triangles, dtype=np.int32)
    hv = np.asarray(store.group["hull/vertices"][...], np.float64)
    hf = np.asarray(store.group["hull/faces"][...])
    masks = np.asarray(store.group["silhouettes/masks"][...])
    extent = float(np.linalg.norm(hv.max(0) - hv.min(0)))
    voxel = extent / 40.0
    scan_scene = _raycast_scene(sv, sf)
    origin, dirs = cam.pixel_rays()

    def silhouette_score(n_frames: int, step: int):
        """IoU of the moved scan's masks with the silhouettes of ``n_frames`` frames spread over the capture,
        every ``step``-th pixel. Where a frame's plate shows the platform at rest the silhouette cannot
        tell the object from the platform (a dark object part over the rest-platform's image looks like the
        plate): those pixels are left out, or the refinement follows the silhouette's bite out of the
        object's bottom."""
        sub = np.linspace(0, len(poses) - 1, min(n_frames, len(poses))).round().astype(int)
        target = masks[sub][:, ::step, ::step]
        reliable = np.stack([~_plate_platform(cap, poses[i, 3], params["silhouette_threshold"], cam)[::step, ::step]
                             for i in sub])
        rays = (origin, np.ascontiguousarray(dirs[::step, ::step]))

        def score(Tm):
            rm = render_masks_moved(scan_scene, Tm, cam, poses[sub], step, rays)
            return float(np.mean([iou(rm[i] & reliable[i], target[i] & reliable[i]) for i in range(len(sub))]))
        return score

    step = max(1, int(round(cam.width / 160)))  # score silhouettes at about 160 px wide: fast, precise enough
    score = silhouette_score(8, step)

    progress("align", 0.1, "global registration")
    candidates = register_scan(scan, hv, hf, voxel, params["seed"], score=score)

    # the silhouettes choose among the ICP results: the best few distinct ones are refined on the
    # silhouettes (ICP against a visual hull is biased), and the best refined one wins (ties: earlier)
    unique: list = []  # many starts converge to the same pose: score each pose once
    for k, (Tc, fit_, rmse_) in enumerate(candidates):
        if all(_rotation_angle(Tc[:3, :3] @ u[1][:3, :3].T) > 0.5 or np.linalg.norm(Tc[:3, 3] - u[1][:3, 3]) > 0.5
               for u in unique):
            unique.append((k, Tc, fit_, rmse_))
    scored = sorted([(round(score(Tc), 6), -k, Tc, fit_, rmse_) for k, Tc, fit_, rmse_ in unique],
                    key=lambda x: (x[0], x[1]), reverse=True)
    distinct: list = []
    for cand in scored:
        if all(_rotation_angle(cand[2][:3, :3] @ d[2][:3, :3].T) > 5.0 for d in distinct):
            distinct.append(cand)
        if len(distinct) == (COARSE_CANDIDATES if params["refine_silhouettes"] else 1):
            break
    iou0 = distinct[0][0]
    progress("align", 0.5, f"{len(candidates)} ICP candidates, best silhouette IoU {iou0:.3f}")
    best = None
    for cand_iou, _k, Tc, fit_, rmse_ in distinct:
        Tr, iou_r = (refine_on_silhouettes(Tc, score, _transform(Tc, sv).mean(0), voxel, COARSE_REFINE_FEV)
                     if params["refine_silhouettes"] else (Tc, cand_iou))
        if iou_r < cand_iou:
            Tr, iou_r = Tc, cand_iou
        if best is None or iou_r > best[0] + 1e-9:
            best = (iou_r, Tr, fit_, rmse_)
    refined_iou, T, fitness, rmse = best
    if params["refine_silhouettes"] and FINE_REFINE_FEV:
        # a last, finer pass on the winner at twice the resolution, smaller steps (the coarse score at
        # ~160 px wide moves the mesh in steps of a third of a millimetre at best)
        fine_score = silhouette_score(FINE_REFINE_FRAMES, max(1, step // 2))
        before = fine_score(T)
        Tf, after = refine_on_silhouettes(T, fine_score, _transform(T, sv).mean(0), voxel / 2, FINE_REFINE_FEV)
        if after > before:
            T = Tf
    # full-capture reprojection IoU
    allm = render_masks_moved(scan_scene, T, cam, poses, step, (origin, np.ascontiguousarray(dirs[::step, ::step])))
    full = masks[:, ::step, ::step]
    reproj_iou = float(np.mean([iou(allm[i], full[i]) for i in range(len(poses))]))
    figures = {"icp_fitness": fitness, "icp_rmse_mm": rmse, "reprojection_iou": reproj_iou,
               "silhouette_score_before_refine": iou0, "silhouette_score": refined_iou,
               "candidates": len(candidates)}
    T = np.round(T, 9)  # guard against last-bit differences between machines
    truth = scan_truth(spec["scan"])
    verts = _transform(T, sv)
    if truth is not None:
        true_v, true_f, source = true_surface(cap, truth["T"], sv, sf)
        figures.update(alignment_errors(T, truth["T"], sv, true_v, true_f))
        figures["true_surface"] = source
    # hull IoU: carved occupancy vs the true (or, without truth, the aligned) mesh voxelised on the same grid
    occ = np.asarray(store.group["hull/occupancy"][...])
    grid = store.attrs["hull_grid"]
    res, half = grid["resolution"], grid["half_mm"]
    g = (np.arange(res) + 0.5) / res * 2 * half - half
    P = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)
    import open3d as o3d

    ref_v = _transform(truth["T"], sv) if truth is not None else verts
    inside = _raycast_scene(ref_v, sf).compute_occupancy(o3d.core.Tensor(P)).numpy().reshape(occ.shape) > 0
    figures["hull_iou"] = iou(occ, inside)
    figures["hull_iou_reference"] = "true mesh" if truth is not None else "aligned scan"
    store.write_array("mesh/vertices", verts.astype(np.float32))
    store.write_array("mesh/faces", sf)
    store.write_array("align/transform", T)  # rounded above
    if reproj_iou < params["min_alignment_iou"]:
        record(store, "align", t0, figures)
        raise JobInputError(f"the scan does not fit the capture: reprojection IoU {reproj_iou:.2f} < "
                            f"{params['min_alignment_iou']} (a scan of another object or a capture of another scene?)")
    progress("align", 1.0, f"reprojection IoU {reproj_iou:.3f}")
    return record(store, "align", t0, figures)


# ---- alignment scoring against the truth (simulation only) --------------------------------------------
def true_surface(cap: CaptureStore, T_true: np.ndarray, sv: np.ndarray, sf: np.ndarray):
    """The true object surface in the object frame, for scoring: the simulated scene's exact mesh where
    the capture carries its scene, else the scan placed by the true transform."""
    scene = cap.attrs.get("scene")
    if isinstance(scene, dict) and "shape" in scene:
        try:
            from lightdome.sim.scenes import load_scene
            from lightdome.sim.shapes import build_object_mesh

            m = build_object_mesh(load_scene(scene))
            return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64), "scene mesh"
        except Exception:  # a scene of an older simulator: fall back to the scan
            pass
    return _transform(T_true, sv), np.asarray(sf, np.int64), "scan at the true transform"


def _surface_samples(v: np.ndarray, f: np.ndarray, n: int, seed: int = 0):
    """n points spread over a mesh by area (deterministic), with their faces' unit normals."""
    rng = np.random.default_rng(seed)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cr = np.cross(b - a, c - a)
    area = np.linalg.norm(cr, axis=1)
    k = rng.choice(len(f), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s1 = np.sqrt(r1)
    pts = (1 - s1)[:, None] * a[k] + (s1 * (1 - r2))[:, None] * b[k] + (s1 * r2)[:, None] * c[k]
    return pts, cr[k] / np.maximum(area[k], 1e-30)[:, None]


def alignment_errors(T: np.ndarray, T_true: np.ndarray, sv: np.ndarray, true_v: np.ndarray,
                     true_f: np.ndarray) -> dict:
    """Error of the estimated scan→object transform ``T`` against the truth, modulo the true shape's
    symmetries (a can's free turn about its axis and its top/bottom flip are not errors).

    With D = T·T_true⁻¹ (where the estimate puts the true object), the nearest transform G that maps the
    true surface onto itself is found by ICP of points of the true surface, moved by D, onto that surface
    (it converges to D itself where D is already a symmetry; it cannot move along a free direction). The
    error is E = D·G⁻¹, less its components along continuous symmetries (directions of rigid motion in
    which the true surface does not change: the near-null space of its point-to-plane Hessian; ICP alone
    would snap a turn of a 128-sided can to its facets): ``rotation_error_deg`` its angle,
    ``translation_error_mm`` the shift of the object centre (the frame's origin). Where ICP does not end on the surface (RMS above 0.05 mm + 0.2 % of
    the size: no symmetry near D), G = identity. ``*_raw`` are the plain errors against T_true.
    ``surface_rms_mm``: RMS distance of the aligned scan's vertices to the true surface
    (``surface_rms_floor_mm``: the same for the scan at the true transform, i.e. the scan's own noise).
    ``axis_error_deg``: angle between the true and estimated principal axis (the one whose second moment
    stands most apart, e.g. a can's axis), sign ignored.
    """
    import open3d as o3d

    D = T @ np.linalg.inv(T_true)
    size = float(np.linalg.norm(true_v.max(0) - true_v.min(0)))
    scene = _raycast_scene(true_v, true_f)

    def dist(pts):
        return scene.compute_distance(o3d.core.Tensor(np.asarray(pts, np.float32))).numpy().astype(np.float64)

    out = {"rotation_error_raw_deg": _rotation_angle(D[:3, :3]),
           "translation_error_raw_mm": float(np.linalg.norm(T[:3, 3] - T_true[:3, 3])),
           "mean_point_error_mm": float(np.linalg.norm(_transform(T, sv) - _transform(T_true, sv), axis=1).mean())}
    out["surface_rms_mm"] = float(np.sqrt(np.mean(dist(_transform(T, sv)) ** 2)))
    out["surface_rms_floor_mm"] = float(np.sqrt(np.mean(dist(_transform(T_true, sv)) ** 2)))
    # nearest self-map of the true surface
    q, qn = _surface_samples(true_v, true_f, 10000)
    G = D
    for scale in (0.05, 0.02, 0.01):
        G, _, _ = icp_point_to_plane(q, q, qn, G, scale * size, scale * size, iterations=30)
    sym_rms = float(np.sqrt(np.mean(dist(_transform(G, q)) ** 2)))
    is_sym = sym_rms <= 0.05 + 0.002 * size
    E = D @ np.linalg.inv(G) if is_sym else D
    # a continuous symmetry (a can's turn about its axis) is snapped by ICP to the mesh's facets, so
    # also drop the part of E along directions in which the true surface does not change at all: the
    # near-null space of the point-to-plane Hessian of the true surface (rotations scaled by its size)
    from scipy.spatial.transform import Rotation

    c = true_v.mean(0) * 0  # the object frame's origin is the object's centre
    A = np.hstack([np.cross(q - c, qn) / size, qn])
    w, V = np.linalg.eigh(A.T @ A / len(q))
    null = V[:, w < 1e-3 * w.max()]
    xi = np.concatenate([Rotation.from_matrix(E[:3, :3]).as_rotvec() * size, E[:3, 3]])
    xi = xi - null @ (null.T @ xi)
    out.update({"rotation_error_deg": float(np.degrees(np.linalg.norm(xi[:3]) / size)),
                "translation_error_mm": float(np.linalg.norm(xi[3:])),
                "symmetry_rms_mm": sym_rms, "continuous_symmetries": int(null.shape[1]),
                "symmetry_used": bool(null.shape[1] or (is_sym and _rotation_angle(G[:3, :3]) > 0.5))})
    # principal axis of the true shape: the eigenvector whose eigenvalue is farthest from the others
    # (area-weighted face centroids: exact for a symmetric mesh, unlike random samples)
    fc = true_v[true_f].mean(axis=1)
    fa = np.linalg.norm(np.cross(true_v[true_f[:, 1]] - true_v[true_f[:, 0]],
                                 true_v[true_f[:, 2]] - true_v[true_f[:, 0]]), axis=1)
    ev, evec = np.linalg.eigh(np.cov((fc - np.average(fc, axis=0, weights=fa)).T, aweights=fa))
    gaps = [min(abs(ev[i] - ev[j]) for j in range(3) if j != i) for i in range(3)]
    a = evec[:, int(np.argmax(gaps))]
    cosang = abs(float(np.clip((D[:3, :3] @ a) @ a, -1.0, 1.0)))
    out["axis_error_deg"] = float(np.degrees(np.arccos(min(cosang, 1.0))))
    out["axis"] = np.round(a, 4).tolist()
    return out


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


# ---- 4. patches ----------------------------------------------------------------------------------------
def make_patches(spec: dict, progress: Progress = _noop) -> dict:
    import open3d as o3d

    t0 = time.perf_counter()
    params = spec["params"]
    cap = open_capture(spec["capture"])
    store = open_out(spec)
    v = np.asarray(store.group["mesh/vertices"][...], np.float64)
    f = np.asarray(store.group["mesh/faces"][...])
    S = params["patch_size"]
    n_req = params["n_patches"]
    fp = patchmath.cluster_faces(v, f, n_req, seed=params["seed"])
    lay = patchmath.patch_layout(v, f, fp, S)
    P = int(fp.max()) + 1
    # texels: the closest surface point to each grid point of the tangent plane
    scene = _raycast_scene(v, f)
    grid = lay["grid"].reshape(-1, 3).astype(np.float32)
    ans = scene.compute_closest_points(o3d.core.Tensor(grid))
    prim = ans["primitive_ids"].numpy().astype(np.int64)
    uvs = ans["primitive_uvs"].numpy().astype(np.float64)
    pos = ans["points"].numpy().astype(np.float64)
    bary = np.stack([1 - uvs[:, 0] - uvs[:, 1], uvs[:, 0], uvs[:, 1]], -1)
    # smooth texel normals from area-weighted vertex normals, diffused past the scan's noise
    vn = patchmath.smoothed_vertex_normals(v, f, params["normal_smoothing_mm"])
    tn = normalize(np.einsum("nk,nkj->nj", bary, vn[f[prim]]))
    owner = np.repeat(np.arange(P), S * S)
    inside = fp[prim] == owner
    # the grid point should be near the surface: texels far off (grid corners over a gap) are dropped
    far = np.linalg.norm(pos - grid, axis=1) > 0.5 * np.repeat(lay["side"], S * S)
    face_ids = np.where(far, -1, prim).astype(np.int32)
    B = params["block_size"]
    M = cap.n_frames
    K = min(params["max_rank"], M)
    store.init_arrays(n_patches=P, patch_size=S, n_samples=M, block_size=B, max_rank=K)
    g = store.group
    # valid samples that observed each texel (written by the blocks; 0: never seen, the fill stage's input)
    g.create_array("samples/texel_observations", shape=(P, S, S), chunks=(B, S, S), dtype="int16",
                   fill_value=0, overwrite=True)
    g["patches/texel_face"][...] = face_ids.reshape(P, S, S)
    g["patches/texel_bary"][...] = bary.reshape(P, S, S, 3).astype(np.float32)
    g["patches/texel_position"][...] = pos.reshape(P, S, S, 3).astype(np.float32)
    g["patches/texel_normal"][...] = tn.reshape(P, S, S, 3).astype(np.float32)
    g["patches/texel_inside"][...] = inside.reshape(P, S, S)
    g["patches/frame"][...] = lay["frame"].astype(np.float32)
    g["patches/uv_origin"][...] = lay["uv_origin"].astype(np.float32)
    g["patches/uv_axes"][...] = lay["uv_axes"].astype(np.float32)
    g["patches/centre"][...] = lay["centre"].astype(np.float32)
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


# ---- 5+6. one block: extraction, fit and compression ------------------------------------------------------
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


def _frames(cap: CaptureStore, batch: int = 12):
    """The capture's images in order, read a few at a time (zarr decodes a batch's chunks concurrently)."""
    for a in range(0, cap.n_frames, batch):
        yield from cap.read("images", slice(a, min(a + batch, cap.n_frames)))


def extract_block(cap: CaptureStore, store: BTFStore, start: int, stop: int, params: dict):
    """Observed textures Y (Pb,M,T,3), observed mask W (Pb,M,T), dirs (Pb,M,4), exclusion counts (Pb,6).

    Clipped pixels (any channel ≥ ``params["saturation"]``) are observations at their clipped value unless
    ``params["saturated"] == "exclude"``; the "saturated" count is of the excluded ones."""
    import open3d as o3d

    g = store.group
    S = store.patch_size
    T = S * S
    pos = np.asarray(g["patches/texel_position"][start:stop], np.float64).reshape(-1, T, 3)
    nrm = np.asarray(g["patches/texel_normal"][start:stop], np.float64).reshape(-1, T, 3)
    has = np.asarray(g["patches/texel_face"][start:stop]).reshape(-1, T) >= 0
    frame = np.asarray(g["patches/frame"][start:stop], np.float64)
    centre = np.asarray(g["patches/centre"][start:stop], np.float64)
    Pb = pos.shape[0]
    cam = camera_of(cap)
    lamp_d, _ = lamp_of(cap)
    falloff = lamp_falloff_of(cap)
    gains = frame_gains(cap)
    poses = cap.measured_poses()
    M = len(poses)
    mesh_v = np.asarray(g["mesh/vertices"][...])
    platform = platform_of(cap)
    # the platform hides and shades parts of the object's base in every frame: without it those texels
    # would be fitted to the disc's own colour (a can's base 2.5× too dark) instead of being holes to fill
    occluders = [platform_triangles(platform, float(mesh_v[:, 1].min()))] if platform is not None else []
    scene = _raycast_scene(mesh_v, g["mesh/faces"][...], *occluders)
    cos_graze = np.cos(np.deg2rad(params["grazing_deg"]))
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
    spacing = max(float(np.median(np.linalg.norm(np.diff(pos, axis=1), axis=2))), 0.05)
    eps = 0.02 * spacing  # shadow-ray start off the surface
    occl_tol = 2.0 * spacing  # a camera ray may hit a neighbouring facet of a noisy scan this much earlier
    for m, image in enumerate(_frames(cap)):
        R = object_rotation(*poses[m, :3])
        c_o = R.T @ cam.position
        L_o = R.T @ lamp_position(poses[m, 3], lamp_d)
        vdir = normalize(c_o - x)
        ldir = normalize(L_o - x)
        nv = np.sum(n * vdir, 1)
        nl = np.sum(n * ldir, 1)
        f_nl, f_rv = btfmath.phong_factors_from_cosines(nl, nv, np.sum(ldir * vdir, 1))  # docs/stores.md
        tnl[:, m] = f_nl.reshape(Pb, T)
        trv[:, m] = f_rv.reshape(Pb, T)
        tnv[:, m] = nv.reshape(Pb, T)
        for dst, term in zip((thz, tht, thb), btfmath.half_vector_terms(ldir, vdir, n, t_ref), strict=True):
            dst[:, m] = term.reshape(Pb, T)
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
        saturated = ok & (col.max(axis=1) >= params["saturation"])
        # a clipped pixel is still the best value there is for the brightest part of a highlight: kept at
        # its clipped value by default (+0.06 dB undeformed, +0.4 dB deformed on the can at 256², where
        # dropping them left the model to guess the peaks from dimmer neighbours; docs/pipeline.md)
        if params.get("saturated", "keep") == "exclude":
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


def run_block(spec: dict, block: int, progress: Progress = _noop) -> dict:
    """Extraction, Phong fit, clamp and PCA for patches [block·B, (block+1)·B): writes only that block."""
    t0 = time.perf_counter()
    params = spec["params"]
    store = open_out(spec)
    P, B = store.n_patches, store.block_size
    start, stop = block * B, min((block + 1) * B, P)
    if start >= P:  # fewer patches than requested: this block is empty
        return {"block": block, "patches": 0}
    if params.get("fault_delay_s"):
        time.sleep(params["fault_delay_s"])
    cap = open_capture(spec["capture"])
    Y, W, dirs, excl, has, terms = extract_block(cap, store, start, stop, params)
    texel_phong = store.attrs.get("phong_normals") == "texel"
    Pb, M, T, C = Y.shape
    S, K = store.patch_size, store.max_rank
    n_has = np.maximum(has.sum(1), 1)
    valid = W.sum(2) >= params["min_texel_fraction"] * n_has[:, None]
    out = {
        "phong/kd": np.zeros((Pb, S, S, C), np.float32), "phong/ks": np.zeros((Pb, S, S, C), np.float32),
        "phong/p": np.zeros(Pb, np.float32), "phong/diffuse": np.zeros(Pb, np.uint8),
        "phong/lobe": np.zeros(Pb, np.uint8),
        "pca/basis": np.zeros((Pb, K, S, S, C), np.float16),
        "pca/rank": np.zeros(Pb, np.int16), "pca/coeffs": np.zeros((Pb, M, K), np.float32),
        "samples/dirs": dirs, "samples/valid": valid, "samples/filled": np.zeros((Pb, M), bool),
        "samples/texels_seen": W.sum(2).astype(np.int16), "samples/excluded": excl.astype(np.int32),
    }
    if "samples/texel_observations" in store.group:
        out["samples/texel_observations"] = (W & valid[..., None]).sum(1).reshape(Pb, S, S).astype(np.int16)
    q = {name: np.zeros(Pb, np.float64) for name in
         ("rank_no_clamp", "rank_pca_only", "rms_error", "rel_error", "phong_rms", "n_clamped",
          "n_valid_samples")}
    exps = params["exponents"]
    q["n_valid_samples"][:] = valid.sum(1)
    # the Phong fits run on sub-blocks of patches at once (fewer, larger numpy calls) with a float64
    # working set that is the same for any number of images
    sub = max(1, FIT_BATCH_ELEMENTS // max(M * T * C, 1))
    for a in range(0, Pb, sub):
        idx = np.arange(a, min(a + sub, Pb))
        idx = idx[valid[idx].any(1)]
        if idx.size == 0:
            continue
        pcs = btfmath.compress_block(Y[idx], W[idx], valid[idx], dirs[idx], clamp=params["clamp"],
                                     tolerance=params["pca_tolerance"], max_rank=K, exponents=exps,
                                     measure=params.get("pca_error", "energy"),
                                     terms=tuple(t[idx] for t in terms) if texel_phong else None,
                                     ks_per=params.get("ks_per", "texel"),
                                     refit_outliers=params.get("refit_without_outliers", True),
                                     diffuse=tuple(params.get("diffuse", ("lambert",))),
                                     lobes=tuple(params.get("lobes", ("phong",))))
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
    store.write_block(start, stop, out)
    store.group["blocks/done"][block] = True
    progress("blocks", 1.0, f"block {block}: patches {start}-{stop - 1}")
    return {"block": block, "patches": stop - start, "seconds": time.perf_counter() - t0}


# ---- 7. fill from neighbours --------------------------------------------------------------------------
def fill(spec: dict, progress: Progress = _noop) -> dict:
    t0 = time.perf_counter()
    store = open_out(spec)
    done = store.blocks_done()
    if not done.all():
        raise RuntimeError(f"blocks not finished: {np.flatnonzero(~done).tolist()}")
    g = store.group
    P = store.n_patches
    valid = np.asarray(g["samples/valid"][...])
    rank = np.asarray(g["pca/rank"][...])
    coeffs = np.asarray(g["pca/coeffs"][...], np.float64)
    basis = np.asarray(g["pca/basis"][...], np.float64).reshape(P, store.max_rank, -1)
    bases = [basis[p, :rank[p]] for p in range(P)]
    nbarr = np.asarray(g["patches/neighbours"][...])
    nbs = [x[x >= 0] for x in nbarr]
    new, filled = btfmath.fill_from_neighbours(valid, nbs, bases, coeffs)
    g["pca/coeffs"][...] = new.astype(np.float32)
    g["samples/filled"][...] = filled
    never = int((~valid & ~filled).sum())
    figures = {"filled_samples": int(filled.sum()), "unfilled_invalid_samples": never,
               "valid_fraction": float(valid.mean())}
    if spec["params"].get("fill_unseen", True) and "samples/texel_observations" in g:
        figures.update(fill_unseen_texels(store, spec["params"].get("fill_normal_deg", 30.0)))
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

    g = store.group
    lay = store.patch_layout
    ok = np.asarray(lay["texel_face"]) >= 0
    obs = np.asarray(g["samples/texel_observations"][...]) > 0
    seen, unseen = ok & obs, ok & ~obs
    P, S = ok.shape[:2]
    figures = {"unseen_fraction": float(unseen.sum() / max(ok.sum(), 1))}
    if not unseen.any() or not seen.any():  # nothing to fill, or nothing to fill from
        store.write_array("samples/texel_filled", np.zeros((P, S, S), bool), chunks=(store.block_size, S, S))
        return {**figures, "filled_texels": 0, "filled_patches": 0}
    pos = np.asarray(lay["texel_position"], np.float64)
    nrm = np.asarray(lay["texel_normal"], np.float64)
    kd = np.asarray(g["phong/kd"][...], np.float32)
    ks = np.asarray(g["phong/ks"][...], np.float32)
    si = np.flatnonzero(seen.reshape(-1))
    ui = np.flatnonzero(unseen.reshape(-1))
    pos_f, nrm_f = pos.reshape(-1, 3), nrm.reshape(-1, 3)
    k = min(FILL_NEIGHBOURS * 4, si.size)
    dist, nb = cKDTree(pos_f[si]).query(pos_f[ui], k=k)
    dist, nb = dist.reshape(len(ui), k), nb.reshape(len(ui), k)
    cos = np.einsum("uj,ukj->uk", nrm_f[ui], nrm_f[si[nb]])
    similar = cos >= math.cos(math.radians(normal_deg))
    similar[~similar.any(1)] = True  # no observed texel faces the same way nearby: take the nearest
    # the FILL_NEIGHBOURS nearest similar ones (query order is by distance)
    similar &= np.cumsum(similar, axis=1) <= FILL_NEIGHBOURS
    w = np.where(similar, 1.0 / np.maximum(dist, 1e-3) ** 2, 0.0)
    w /= w.sum(1, keepdims=True)
    for arr, name in ((kd, "phong/kd"), (ks, "phong/ks")):
        flat = arr.reshape(-1, arr.shape[-1])
        flat[ui] = np.einsum("uk,ukc->uc", w, flat[si[nb]]).astype(np.float32)
        g[name][...] = flat.reshape(arr.shape)
    # patches with no observed texel: patch-wide parameters of the patch that owns most of the weight at the
    # texel nearest their centre
    blind = ~seen.reshape(P, -1).any(1) & ok.reshape(P, -1).any(1)
    if blind.any():
        owner = si[nb] // (S * S)
        centre = np.asarray(lay["centre"], np.float64)
        row_of = {int(t): r for r, t in enumerate(ui)}
        for name in ("phong/p", "phong/diffuse", "phong/lobe"):
            a = np.asarray(g[name][...])
            for p in np.flatnonzero(blind):
                cand = np.flatnonzero(ok[p].reshape(-1))
                t = cand[np.argmin(np.linalg.norm(pos[p].reshape(-1, 3)[cand] - centre[p], axis=1))]
                r = row_of[p * S * S + int(t)]
                votes = np.bincount(owner[r], weights=w[r], minlength=P)
                a[p] = a[int(np.argmax(votes))]
            g[name][...] = a
    store.write_array("samples/texel_filled", unseen, chunks=(store.block_size, S, S))
    return {**figures, "filled_texels": int(unseen.sum()), "filled_patches": int(blind.sum())}


# ---- 8. finalise ---------------------------------------------------------------------------------------
def quality_report(store: BTFStore) -> dict:
    """The quality figures of a finished store (also ``lightdome report``)."""
    g = store.group
    st = store.attrs.get("stages") or {}
    rank = np.asarray(g["pca/rank"][...]).astype(float)
    nvs = np.asarray(g["quality/n_valid_samples"][...])
    used = nvs > 0
    rnc = np.asarray(g["quality/rank_no_clamp"][...]).astype(float)
    rpo = np.asarray(g["quality/rank_pca_only"][...]).astype(float)

    def mean(a):
        return float(a[used].mean()) if used.any() else 0.0

    seen = int(np.asarray(g["samples/texels_seen"][...]).astype(np.int64).sum())
    raw_bytes = seen * 3  # 8-bit RGB of every observed texel
    data_bytes = 0
    import os

    for name in ("phong", "pca", "samples/dirs", "patches/frame"):
        root = os.path.join(store.url, name)
        for dirpath, _, files in os.walk(root):
            data_bytes += sum(os.path.getsize(os.path.join(dirpath, f)) for f in files)
    excl = np.asarray(g["samples/excluded"][...]).sum(0)
    al = st.get("align", {})
    alignment = {k: al[k] for k in ("rotation_error_deg", "translation_error_mm", "axis_error_deg",
                                    "surface_rms_mm", "surface_rms_floor_mm", "rotation_error_raw_deg",
                                    "translation_error_raw_mm", "mean_point_error_mm", "symmetry_rms_mm",
                                    "symmetry_used", "continuous_symmetries", "true_surface",
                                    "reprojection_iou", "icp_fitness", "icp_rmse_mm") if k in al}
    timings = {k: v.get("seconds") for k, v in st.items() if isinstance(v, dict) and "seconds" in v}
    if "patches" in st and "fill" in st and "started_at" in st.get("fill", {}):
        timings["blocks"] = round(st["fill"]["started_at"] - st["patches"]["finished_at"], 4)
    rms = np.asarray(g["quality/rms_error"][...])
    # the store's reconstruction of the captured samples over the object's texels, as PSNR (the samples
    # are 8-bit units at unit irradiance): an in-sample figure, weighted by each patch's valid samples
    w = nvs[used].astype(np.float64)
    mse = float(np.sum(w * rms[used].astype(np.float64) ** 2) / w.sum()) if used.any() and w.sum() > 0 else None
    fit_psnr = (float("inf") if mse == 0 else 10 * math.log10(255.0 ** 2 / mse)) if mse is not None else None
    return {
        "images_per_patch": {"fit": 2.0, "pca": mean(rank), "total": 2.0 + mean(rank),
                             "no_clamp": 2.0 + mean(rnc), "pca_only": mean(rpo)},
        "compression_ratio": float(raw_bytes / data_bytes) if data_bytes else None,
        "raw_observed_bytes": raw_bytes, "store_data_bytes": data_bytes,
        "rms_error": float(rms[used].mean()) if used.any() else None,
        "fit_psnr_object_db": fit_psnr,
        "phong_rms": mean(np.asarray(g["quality/phong_rms"][...])),
        "rel_error": mean(np.asarray(g["quality/rel_error"][...])),
        "patches_with_data": int(used.sum()), "n_patches": store.n_patches,
        "excluded_texel_samples": {k: int(v) for k, v in zip(EXCLUSION_KINDS, excl, strict=True)},
        # patches (with data) per diffuse model the fit chose
        "diffuse_models": {name: int(np.sum(used & (store.diffuse_models() == i)))
                           for i, name in enumerate(btfmath.DIFFUSE_MODELS)},
        "lobes": {name: int(np.sum(used & (store.lobes() == i))) for i, name in enumerate(btfmath.LOBES)},
        "alignment": alignment,
        "silhouette_iou": st.get("silhouettes", {}).get("silhouette_iou"),
        "hull_iou": al.get("hull_iou"),
        "fill": {k: st.get("fill", {}).get(k) for k in ("filled_samples", "unfilled_invalid_samples",
                                                         "valid_fraction", "filled_texels", "filled_patches",
                                                         "unseen_fraction")},
        "timings_s": timings,
    }


def finalise(spec: dict, progress: Progress = _noop, extra_provenance: dict | None = None) -> dict:
    import warnings

    t0 = time.perf_counter()
    done = _installed_by(spec)
    if done is not None:  # a redelivered finalise: this job's store is already in place
        return done
    store = open_out(spec)
    rep = quality_report(store)
    rep["timings_s"]["total"] = round(sum(v for k, v in rep["timings_s"].items() if v and k != "total"), 4)
    store.update_attrs(quality=rep, status="success", provenance={
        "capture": spec["capture"], "capture_session": store.attrs.get("capture_session"),
        "scan": spec["scan"], "parameters": spec["params"], "versions": store.attrs.get("versions"),
        "timings_s": rep["timings_s"], **(extra_provenance or {})})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # zarr warns that consolidated metadata is not in the v3 spec yet
        store.consolidate()
    record(store, "finalise", t0, {})
    install(spec)
    progress("finalise", 1.0, "done")
    return rep


def _installed_by(spec: dict) -> dict | None:
    """The report of ``out`` when this job already installed it there (else None)."""
    work, out = work_path(spec), spec["out"]
    if work == out or not spec.get("job") or Path(work).exists() or not (Path(out) / "zarr.json").is_file():
        return None
    try:
        st = BTFStore.open(out)
    except Exception:
        return None
    if st.attrs.get("status") == "success" and st.provenance.get("job") == spec["job"]:
        return st.quality
    return None


def mark_started(spec: dict, stage: str) -> None:
    """Remember when a stage began (used to time the chord, which has no single task)."""
    store = open_out(spec)
    store.merge_attr("stages", {stage: {**(store.attrs.get("stages", {}).get(stage) or {}),
                                        "started_at": time.time()}})


SEQUENTIAL = {"prepare": prepare, "silhouettes": silhouettes, "carve": carve, "align": align,
              "patches": make_patches}


def run_inline(spec: dict, progress: Progress = _noop) -> dict:
    """The whole job in this process (``lightdome process --eager`` and tests)."""
    from . import sizing

    spec = sizing.resolve(spec)
    try:
        for fn in SEQUENTIAL.values():
            fn(spec, progress)
        store = open_out(spec)
        nb = int(store.attrs["n_blocks"])
        for b in range(nb):
            run_block(spec, b, progress)
        mark_started(spec, "fill")
        fill(spec, progress)
        return finalise(spec, progress)
    except BaseException as exc:  # the partial store says it will never be finished; out is untouched
        mark_work(spec, "cancelled" if isinstance(exc, KeyboardInterrupt) else "failed",
                  f"{type(exc).__name__}: {exc}")
        raise
