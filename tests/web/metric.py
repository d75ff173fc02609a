"""Reference implementation, in numpy and scikit-image, of the Render page's scores (web/js/metrics.js).

Images are RGBA uint8 (H, W, 4), alpha 255 where the image shows the object. The definitions are those of
``lightdome evaluate`` (render/evaluate.py ``scores``): object PSNR over pixels that are object in either
image, SSIM over their bounding box grown by 4 px (at least 7×7), per channel and averaged, whole-frame PSNR.
"""

from __future__ import annotations

import io
import math

import numpy as np

PAD = 4
WIN = 7


def decode(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGBA"))


def psnr(a: np.ndarray, b: np.ndarray) -> float | None:
    if not a.size:
        return None
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return math.inf if mse == 0 else 10 * math.log10(255.0 ** 2 / mse)


def box(mask: np.ndarray, pad: int = PAD, min_side: int = WIN) -> tuple[slice, slice] | None:
    ys, xs = np.nonzero(mask)
    if not ys.size:
        return None

    def span(lo, hi, n):
        lo, hi = max(lo - pad, 0), min(hi + pad + 1, n)
        short = min_side - (hi - lo)
        if short > 0:
            lo, hi = max(lo - (short + 1) // 2, 0), min(hi + short // 2 + 1, n)
            lo = max(min(lo, n - min_side), 0)
            hi = min(max(hi, lo + min_side), n)
        return slice(lo, hi)

    return span(int(ys.min()), int(ys.max()), mask.shape[0]), span(int(xs.min()), int(xs.max()), mask.shape[1])


def scores(render: np.ndarray, truth: np.ndarray) -> dict:
    from skimage.metrics import structural_similarity

    mask = (render[..., 3] >= 128) | (truth[..., 3] >= 128)
    a, b = render[..., :3], truth[..., :3]
    out = {"psnr_frame": psnr(a, b), "object_pixels": int(mask.sum()), "psnr_object": psnr(a[mask], b[mask]),
           "ssim_object": None}
    bx = box(mask)
    if bx is not None:
        t, r = b[bx], a[bx]
        out["ssim_object"] = float(structural_similarity(t, r, channel_axis=2, data_range=255,
                                                         win_size=min(WIN, *t.shape[:2]) // 2 * 2 + 1))
    return out
