"""The Render page's scores (web/js/metrics.js) computed by the product's own metric, for comparison.

Images are RGBA uint8 (H, W, 4), alpha 255 where the image shows the object. The scores are those of
``lightdome evaluate`` (:func:`lightdome.render.evaluate.scores`): object PSNR over pixels that are object
in either image, SSIM over their bounding box grown by 4 px (at least 7×7), whole-frame PSNR.
"""

from __future__ import annotations

import io

import numpy as np


def decode(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGBA"))


def scores(render: np.ndarray, truth: np.ndarray) -> dict:
    from lightdome.render.evaluate import scores as product_scores

    mask = (render[..., 3] >= 128) | (truth[..., 3] >= 128)
    out = product_scores(np.ascontiguousarray(render[..., :3]), np.ascontiguousarray(truth[..., :3]), mask)
    return {"psnr_object": None, "ssim_object": None, **out}
