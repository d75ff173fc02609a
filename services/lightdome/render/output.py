"""Image encodings of a render: PNG (8-bit, default), OpenEXR (float32) and .npy (float32).

Each can carry the render's coverage as an alpha channel (``alpha``: the engine's object mask): PNG
becomes RGBA with A = 255 on object pixels and 0 on background, .npy (H, W, 4) and EXR gain a channel A
with 1.0 / 0.0. Without it the image is RGB, as before.
"""

from __future__ import annotations

import io
import os
import struct

import numpy as np

FORMATS = {"png": "image/png", "exr": "image/x-exr", "npy": "application/x-npy"}
_ACCEPT = {"image/png": "png", "image/x-exr": "exr", "image/exr": "exr", "application/x-npy": "npy",
           "application/npy": "npy", "application/octet-stream": "npy"}


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Linear float image (1.0 = 255) → 8-bit, as the dome's camera delivers it (no gamma)."""
    img = np.asarray(image)
    scale = np.float32(255.0) if img.dtype == np.float32 else 255.0  # float32 images stay float32 (2.5× faster)
    return np.clip(np.rint(img * scale), 0, 255).astype(np.uint8)


def encode(image: np.ndarray, fmt: str, alpha: np.ndarray | None = None) -> bytes:
    """Bytes of ``image`` (H, W, 3) float32 linear RGB in format ``fmt`` (png, exr, npy); with ``alpha``
    ((H, W) bool, True on object pixels) a fourth channel A: 255 / 0 in the PNG, 1.0 / 0.0 in .npy and EXR."""
    if alpha is not None:
        alpha = np.asarray(alpha, bool)
        if alpha.shape != np.shape(image)[:2]:
            raise ValueError(f"alpha of shape {alpha.shape} for an image of {np.shape(image)[:2]}")
    if fmt == "npy":
        buf = io.BytesIO()
        arr = np.asarray(image, np.float32)
        if alpha is not None:
            arr = np.concatenate([arr, alpha[..., None].astype(np.float32)], axis=-1)
        np.save(buf, arr, allow_pickle=False)
        return buf.getvalue()
    import cv2

    if fmt == "png":
        bgr = to_uint8(image)[..., ::-1]
        if alpha is not None:
            bgr = np.concatenate([bgr, np.where(alpha, 255, 0).astype(np.uint8)[..., None]], axis=-1)
        ok, data = cv2.imencode(".png", np.ascontiguousarray(bgr))
    elif fmt == "exr":
        return encode_exr(image, alpha)
    else:
        raise ValueError(f"unknown format {fmt!r}; use one of {', '.join(FORMATS)}")
    if not ok:
        raise RuntimeError(f"could not encode the image as {fmt}")
    return data.tobytes()


def _attr(name: str, kind: str, value: bytes) -> bytes:
    return name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(value)) + value


def encode_exr(image: np.ndarray, alpha: np.ndarray | None = None) -> bytes:
    """A scanline OpenEXR 2 file, uncompressed, 32-bit float channels R, G, B (and A with ``alpha``: 1.0
    on object pixels, 0.0 elsewhere) (written here because the OpenCV wheel is built without OpenEXR)."""
    img = np.asarray(image, np.float32)
    H, W = img.shape[:2]
    names = ("B", "G", "R")  # channels are stored in alphabetical order
    if alpha is not None:  # stored first (A < B); img[..., ::-1] below puts it first too
        img = np.concatenate([img, np.asarray(alpha, bool)[..., None].astype(np.float32)], axis=-1)
        names = ("A", "B", "G", "R")
    chlist = b"".join(n.encode() + b"\0" + struct.pack("<iB3xii", 2, 0, 1, 1) for n in names) + b"\0"
    box = struct.pack("<iiii", 0, 0, W - 1, H - 1)
    header = (struct.pack("<ii", 20000630, 2)
              + _attr("channels", "chlist", chlist) + _attr("compression", "compression", b"\0")
              + _attr("dataWindow", "box2i", box) + _attr("displayWindow", "box2i", box)
              + _attr("lineOrder", "lineOrder", b"\0")
              + _attr("pixelAspectRatio", "float", struct.pack("<f", 1.0))
              + _attr("screenWindowCenter", "v2f", struct.pack("<ff", 0.0, 0.0))
              + _attr("screenWindowWidth", "float", struct.pack("<f", 1.0)) + b"\0")
    line_bytes = W * 4 * len(names)
    start = len(header) + 8 * H
    offsets = np.arange(H, dtype=np.uint64) * np.uint64(8 + line_bytes) + np.uint64(start)
    planar = np.ascontiguousarray(img[..., ::-1].transpose(0, 2, 1)).astype("<f4")  # (H, [A,]B,G,R, W)
    lines = np.empty((H, 8 + line_bytes), np.uint8)
    lines[:, :4] = np.arange(H, dtype="<i4").view(np.uint8).reshape(H, 4)
    lines[:, 4:8] = np.frombuffer(struct.pack("<i", line_bytes), np.uint8)
    lines[:, 8:] = planar.reshape(H, -1).view(np.uint8)
    return header + offsets.astype("<u8").tobytes() + lines.tobytes()


def format_from(query_format: str | None, accept: str | None) -> str:
    """The output format: ``?format=`` wins, then the first known type of the Accept header, then PNG."""
    if query_format:
        f = query_format.lower().lstrip(".")
        if f not in FORMATS:
            raise ValueError(f"unknown format {query_format!r}; use one of {', '.join(FORMATS)}")
        return f
    for part in (accept or "").split(","):
        mime = part.split(";")[0].strip().lower()
        if mime in _ACCEPT:
            return _ACCEPT[mime]
    return "png"


def format_from_path(path: str) -> str:
    ext = os.path.splitext(path)[1].lower().lstrip(".")
    return ext if ext in FORMATS else "png"
