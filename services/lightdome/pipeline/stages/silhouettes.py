"""Stage 1, silhouettes: background subtraction against the plates (a fixed threshold, or a noise model
with hysteresis), scored against the true masks where the capture is simulated."""

from __future__ import annotations

import math
import os
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from lightdome.core.camera import PinholeCamera
from lightdome.pipeline.geometry import iou
from lightdome.stores.capture import CaptureStore

from .common import (
    JobInputError,
    Progress,
    StageContext,
    _frames,
    _noop,
    camera_of,
    open_capture,
    open_out,
    record,
)
from .truth import true_masks_for

SILHOUETTE_THREADS = min(4, os.cpu_count() or 1)  # frames masked at once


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
    return np.sqrt(np.einsum("hwc,hwc->hw", diff, diff))  # einsum: numpy's sum over a last axis of 3 is slow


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
        # only the border moves: work on the mask's bounding box, 4 px wider than the 7×7 box filter
        # needs (the same result, on a fifth of the frame)
        x, y, w, h = cv2.boundingRect(mask.astype(np.uint8))
        box = (slice(max(y - 4, 0), y + h + 4), slice(max(x - 4, 0), x + w + 4))
        ref = np.where((dp[box] <= db[box])[..., None], plate[box], backdrop[box]).astype(np.float32)
        img = image[box].astype(np.float32)
        inner = cv2.erode(mask[box].astype(np.uint8), np.ones((3, 3), np.uint8)).astype(np.float32)
        cnt = cv2.boxFilter(inner, -1, (7, 7), normalize=False)
        fg = cv2.boxFilter(img * inner[..., None], -1, (7, 7), normalize=False) / np.maximum(cnt, 1)[..., None]
        fb = fg - ref
        contrast = np.einsum("hwc,hwc->hw", fb, fb)
        alpha = np.einsum("hwc,hwc->hw", img - ref, fb) / np.maximum(contrast, 1e-6)
        # only where the object's colour stands clear of the backdrop is the fraction meaningful
        clear = contrast > (6.0 * float(np.mean(sigma))) ** 2
        mask[box] &= ~((inner == 0) & (cnt > 0) & clear & (alpha < 0.5))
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


def silhouettes(spec: dict | StageContext, progress: Progress = _noop) -> dict:
    ctx = StageContext.of(spec)
    t0 = time.perf_counter()
    params = ctx.params
    cap = open_capture(ctx.capture)
    store = open_out(ctx)
    poses = cap.measured_poses()
    N = cap.n_frames
    cam = camera_of(cap)
    masks = np.zeros((N, cam.height, cam.width), bool)
    method = params.silhouette_method
    figures: dict = {"method": method}
    sigma = None
    if method == "noise":
        sigma = difference_sigma(cap)
        figures["noise_sigma"] = [round(float(x), 3) for x in sigma]
    def mask_of(job):
        image, plate, backdrop = job
        if method == "noise":
            return silhouette_mask_noise(image, plate, backdrop, sigma, low=params.silhouette_low_sigma,
                                         high=params.silhouette_high_sigma, kernel_px=params.morphology_px,
                                         refine=params.silhouette_refine)
        return silhouette_mask(image, plate, params.silhouette_threshold, params.morphology_px, backdrop)

    # frames on threads (OpenCV and numpy release the GIL): this stage runs alone in the job, so a worker
    # machine's other cores are idle; a few frames at a time, so memory stays that of a few frames
    batch: list[tuple[int, tuple]] = []
    with ThreadPoolExecutor(max_workers=SILHOUETTE_THREADS) as pool:
        for i, image in enumerate(_frames(cap)):
            plates = (_plate(cap, poses[i, 3], params.silhouette_threshold, sigma, params.silhouette_low_sigma)
                      if method == "noise" else _plate(cap, poses[i, 3], params.silhouette_threshold))
            batch.append((i, (image, *plates)))
            if len(batch) == 8 or i == N - 1:
                for (k, _), m in zip(batch, pool.map(mask_of, [job for _, job in batch]), strict=True):
                    masks[k] = m
                batch = []
                progress("silhouettes", (i + 1) / N, f"frame {i + 1}/{N}")
    store.write_array("silhouettes/masks", masks, chunks=(1, cam.height, cam.width))
    empty = int((masks.reshape(N, -1).sum(1) == 0).sum())
    if empty == N:
        raise JobInputError("no silhouette found in any frame: the object is not in the images")
    figures.update({"empty_frames": empty, "mean_area_px": float(masks.reshape(N, -1).sum(1).mean())})
    # score against the truth on a few frames spread over the capture (rendering truth is not free)
    frames = np.unique(np.linspace(0, N - 1, min(N, params.truth_frames)).round().astype(int))
    truth = true_masks_for(ctx.capture, cap, frames)
    if truth is not None and truth.shape[1:] == masks.shape[1:]:
        figures["silhouette_iou"] = float(np.mean([iou(masks[i], t) for i, t in zip(frames, truth, strict=True)]))
        figures["silhouette_iou_frames"] = frames.tolist()
    progress("silhouettes", 1.0, "masks stored")
    return record(store, "silhouettes", t0, figures)
