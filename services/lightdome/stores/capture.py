"""The capture store: one zarr v3 group per session (layout in docs/stores.md).

Durability rule: ``images[i]`` and the pose row are written first, ``written[i]`` last, so a crash never
leaves a frame that looks written but is not, and a resumed session never overwrites a written frame.
"""

from __future__ import annotations

import importlib.metadata
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr

from lightdome.core.conventions import EULER_CONVENTION, LAMBDA_CONVENTION
from lightdome.stores import damage
from lightdome.stores.damage import DamagedStore  # noqa: F401 (re-exported)

CAPTURE_VERSION = 1


def group_attrs(path: str | Path) -> dict | None:
    """The attributes in a zarr group's ``zarr.json`` (without opening the group; a local path or an fsspec
    URL), or None when that file is missing or unreadable (a damaged or half-created store)."""
    try:
        if "://" in str(path):  # object storage (s3://...): through fsspec, with its configured credentials
            import fsspec

            with fsspec.open(f"{str(path).rstrip('/')}/zarr.json", "rb") as f:
                meta = json.loads(f.read())
        else:
            meta = json.loads((Path(path) / "zarr.json").read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    if not isinstance(meta, dict):
        return None
    attrs = meta.get("attributes")
    return attrs if isinstance(attrs, dict) else {}


def store_kind(url: str | Path) -> str | None:
    """What holds ``url`` (a local path or an fsspec URL): "capture" (a capture store), "store" (another
    zarr group, e.g. a BTF store) or None (no readable zarr group there)."""
    attrs = group_attrs(url)
    if attrs is None:
        return None
    return "capture" if "lightdome_capture_version" in attrs else "store"


def is_capture_store(path: str | Path) -> bool:
    """Whether ``path`` is (or lies inside) a zarr group with capture attributes."""
    p = Path(path).resolve()
    return any("lightdome_capture_version" in (group_attrs(q) or {}) for q in (p, *p.parents))


VERSIONED_PACKAGES = ("lightdome", "numpy", "scipy", "zarr", "dynamixel-sdk", "open3d",
                      "opencv-contrib-python-headless", "scikit-image", "celery")


def software_versions() -> dict[str, str]:
    """Versions of the packages that shaped a store's contents (recorded in both stores' attributes)."""
    out = {}
    for pkg in VERSIONED_PACKAGES:
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            pass
    return out


class FrameAlreadyWritten(RuntimeError):
    pass


@dataclass
class CaptureStore:
    group: zarr.Group
    url: str = ""

    # ---- creation / opening -------------------------------------------------------------------------
    @classmethod
    def create(cls, url: str, *, n_frames: int, height: int, width: int, n_backgrounds: int,
               attrs: dict) -> CaptureStore:
        g = zarr.open_group(url, mode="w-", zarr_format=3)
        g.create_array("images", shape=(n_frames, height, width, 3), chunks=(1, height, width, 3),
                       dtype="uint8", fill_value=0)
        g.create_array("written", shape=(n_frames,), dtype="bool", fill_value=False)
        poses = g.create_group("poses")
        for name in ("commanded", "measured"):
            poses.create_array(name, shape=(n_frames, 4), dtype="float64", fill_value=np.nan)
        g.create_array("timestamps", shape=(n_frames,), dtype="float64", fill_value=np.nan)
        g.create_array("exposure_ms", shape=(n_frames,), dtype="float32", fill_value=np.nan)
        g.create_array("backgrounds", shape=(max(n_backgrounds, 0), height, width, 3),
                       chunks=(1, height, width, 3), dtype="uint8", fill_value=0)
        g.create_array("backgrounds_lambda", shape=(max(n_backgrounds, 0),), dtype="float64",
                       fill_value=np.nan)
        base = {"lightdome_capture_version": CAPTURE_VERSION, "euler_convention": EULER_CONVENTION,
                "lambda_convention": LAMBDA_CONVENTION, "versions": software_versions(),
                "status": "running", "reason": None}
        base.update(attrs)
        g.attrs.update(base)
        return cls(g, url)

    @classmethod
    def open(cls, url: str, mode: str = "r+") -> CaptureStore:
        """Open a capture store; ``DamagedStore`` (a ValueError) for a garbage ``zarr.json``."""
        g = damage.open_group(url, mode, "capture")
        if "lightdome_capture_version" not in g.attrs:
            raise ValueError(f"{url} is not a lightdome capture store")
        return cls(g, url)

    def read(self, name: str, sel=Ellipsis) -> np.ndarray:
        """``name[sel]``; :class:`DamagedStore` naming the array (and chunk) if it cannot be read."""
        return damage.read(self.group, name, f"capture {self.url or '?'}", sel)

    # ---- frames -------------------------------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        return damage.array(self.group, "images", f"capture {self.url or '?'}").shape[0]

    @property
    def images_nbytes(self) -> int:
        """Bytes of all frames decoded (n_frames × H × W × 3)."""
        return damage.array(self.group, "images", f"capture {self.url or '?'}").nbytes

    def written_mask(self) -> np.ndarray:
        return np.asarray(self.read("written"), dtype=bool)

    def next_unwritten(self) -> int | None:
        idx = np.flatnonzero(~self.written_mask())
        return int(idx[0]) if idx.size else None

    def write_frame(self, i: int, image: np.ndarray, commanded: np.ndarray, measured: np.ndarray,
                    timestamp: float, exposure_ms: float) -> None:
        if bool(self.group["written"][i]):
            raise FrameAlreadyWritten(f"frame {i} is already in the store; a capture never overwrites")
        self.group["images"][i] = np.asarray(image, dtype=np.uint8)
        self.group["poses/commanded"][i] = np.asarray(commanded, dtype=float)
        self.group["poses/measured"][i] = np.asarray(measured, dtype=float)
        self.group["timestamps"][i] = timestamp
        self.group["exposure_ms"][i] = exposure_ms
        self.group["written"][i] = True  # last: marks the frame durable

    def write_background(self, j: int, image: np.ndarray, lambda_deg: float) -> None:
        self.group["backgrounds"][j] = np.asarray(image, dtype=np.uint8)
        self.group["backgrounds_lambda"][j] = lambda_deg

    def backgrounds_written(self) -> np.ndarray:
        return np.isfinite(np.asarray(self.read("backgrounds_lambda")))

    def set_status(self, status: str, reason: str | None = None) -> None:
        self.group.attrs.update({"status": status, "reason": reason})

    # ---- reading ------------------------------------------------------------------------------------
    @property
    def attrs(self) -> dict:
        return dict(self.group.attrs)

    def image(self, i: int) -> np.ndarray:
        return self.read("images", i)

    def background(self, i: int) -> np.ndarray:
        """Background plate ``i`` (H, W, 3) uint8 (the platform without the object, at its λ)."""
        return self.read("backgrounds", i)

    def measured_poses(self) -> np.ndarray:
        return self.read("poses/measured")

    def commanded_poses(self) -> np.ndarray:
        return self.read("poses/commanded")

    def background_for(self, lambda_deg: float) -> np.ndarray:
        lam = self.read("backgrounds_lambda")
        ok = np.isfinite(lam)
        if not ok.any():
            raise ValueError("the capture has no background plates")
        diffs = np.abs((lam - lambda_deg + 180.0) % 360.0 - 180.0)
        diffs[~ok] = np.inf
        return self.read("backgrounds", int(np.argmin(diffs)))

    # ---- range scan -------------------------------------------------------------------------------------
    def write_scan(self, ply: bytes, truth: dict | None = None) -> None:
        """Store the range scanner's PLY (scanner frame, mm) as a 1-D uint8 array ``scan_ply``; ``truth``
        (a simulated scanner's true transform, the JSON of ``<scan>.truth.json``): attribute ``scan_truth``,
        for scoring the alignment only."""
        data = np.frombuffer(ply, dtype=np.uint8)
        if "scan_ply" in self.group:
            del self.group["scan_ply"]
        arr = self.group.create_array("scan_ply", shape=data.shape, dtype="uint8",
                                      chunks=(max(1, min(data.size, 8 * 1024 * 1024)),))
        arr[:] = data
        self.group.attrs["scan"] = {"format": "ply", "bytes": int(data.size), "frame": "scanner, mm"}
        if truth is not None:
            self.group.attrs["scan_truth"] = truth
        elif "scan_truth" in self.group.attrs:
            del self.group.attrs["scan_truth"]  # the truth of a scan replaced

    def has_scan(self) -> bool:
        """Whether the capture holds a range scan (array ``scan_ply``), without reading it."""
        return "scan_ply" in self.group

    def scan(self) -> bytes | None:
        """The range scan PLY bytes, or None when the session took no scan."""
        if "scan_ply" not in self.group:
            return None
        return np.asarray(self.read("scan_ply"), dtype=np.uint8).tobytes()
