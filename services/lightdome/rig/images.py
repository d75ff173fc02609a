"""PNG encoding of frames, plates and thumbnails for the rig's image routes."""

from __future__ import annotations

import cv2
import numpy as np

THUMB_WIDTH = 160


def encode_png(image: np.ndarray, max_width: int | None = None) -> bytes:
    """An RGB uint8 image as PNG, scaled down to ``max_width`` pixels wide if it is wider."""
    img = np.asarray(image, dtype=np.uint8)
    if max_width and img.shape[1] > max_width:
        h = max(1, round(img.shape[0] * max_width / img.shape[1]))
        img = cv2.resize(img, (max_width, h), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()
