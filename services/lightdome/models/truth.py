"""The truth of a simulated world, as production code may ask for it: the contract and its plug-in loader.

The pipeline scores a job against the truth (silhouette IoU, alignment errors), ``lightdome evaluate`` scores
renders against it and the gateway offers its images on the Render page. None of them imports the simulator
(``lightdome.sim``; an import-linter contract forbids it): they ask a :class:`Truth` plug-in, which the
simulated world provides (``lightdome.sim.scoring:SimTruth``) and registers as the entry point
``[project.entry-points."lightdome.truth"]``.

:func:`truth_plugin` picks the plug-in:

* ``LIGHTDOME_TRUTH_PLUGIN=module:attr`` (an object, or a class made with no arguments) where set; ``none``
  turns truth off. An explicit setting that does not load raises :class:`TruthPluginError`.
* else the first entry point of the group ``lightdome.truth`` (by name);
* else :data:`DEFAULT_PLUGIN` (an install whose metadata predates the entry point).

Where the plug-in's module is not installed there is no truth: no scores (logged once), never an error.
An error inside a plug-in surfaces.

The scan's true transform travels with the scan: beside a scan file it is a sidecar (:func:`scan_truth_path`,
:func:`read_scan_truth`, written by ``lightdome sim scan``); for the range scan a capture session took and keeps
in its capture store it is the capture's attribute ``scan_truth`` (:data:`SCAN_TRUTH_ATTR`,
:func:`capture_scan_truth`; the same JSON, recorded by a session whose scanner knows it, e.g. the simulated
dome's, :class:`lightdome.hardware.protocols.KnowsScanTruth`). Never an array of the BTF store.
"""

from __future__ import annotations

import functools
import importlib
import json
import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from lightdome.models.render_request import RenderRequest
from lightdome.models.scene import Scene

log = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "lightdome.truth"
PLUGIN_ENV = "LIGHTDOME_TRUTH_PLUGIN"
DEFAULT_PLUGIN = "lightdome.sim.scoring:SimTruth"
OFF = "none"

SCAN_TRUTH_SUFFIX = ".truth.json"  # <scan stem>.truth.json beside <scan stem>.ply
SCAN_TRUTH_KEY = "object_from_scan"  # 4×4: p_object = R @ p_scan + t, mm
SCAN_TRUTH_SCENE_KEY = "scene"  # the scene's name (optional)
SCAN_TRUTH_ATTR = "scan_truth"  # a capture's attribute: the truth of the range scan it holds (same JSON)


# ---- the scan's true transform: a sidecar file ------------------------------------------------------------
@dataclass(frozen=True)
class ScanTransform:
    """The true scan→object transform of a scan (``T``, 4×4, mm), its scene and the file it came from."""

    T: np.ndarray
    scene_name: str | None
    path: str


def scan_truth_path(scan_path: str | os.PathLike) -> Path:
    """``<scan stem>.truth.json`` beside the scan: ``o1.scan.ply`` → ``o1.scan.truth.json``."""
    p = Path(scan_path)
    return p.with_name(p.stem + SCAN_TRUTH_SUFFIX)


def read_scan_truth(scan_path: str | os.PathLike) -> ScanTransform | None:
    """The scan's true transform from its sidecar (key ``object_from_scan``, scene name ``scene``), or None
    where there is no sidecar. Raises ``ValueError`` on a sidecar that is not such a file."""
    if "://" in str(scan_path):  # a scan on object storage: its sidecar beside it, through fsspec
        import fsspec

        head, _, name = str(scan_path).rpartition("/")
        path = f"{head}/{name.rsplit('.', 1)[0]}{SCAN_TRUTH_SUFFIX}"
        try:
            with fsspec.open(path, "rb") as f:
                text = f.read().decode()
        except (FileNotFoundError, IsADirectoryError):
            return None
    else:
        path = scan_truth_path(scan_path)
        if not path.is_file():
            return None
        text = path.read_text()
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"scan truth {str(path)!r} is not a JSON object with a 4×4 {SCAN_TRUTH_KEY!r}: "
                         f"{exc}") from exc
    return parse_scan_truth(d, str(path))


def capture_scan_truth(attrs: Mapping, capture_url: str) -> ScanTransform | None:
    """The true transform of the range scan a capture holds, from its attribute ``scan_truth`` (the JSON
    of the sidecar), or None where the capture has none; its ``path`` reads ``<capture>#scan_truth``.
    Raises ``ValueError`` on an attribute that is not such an object."""
    d = attrs.get(SCAN_TRUTH_ATTR)
    return None if d is None else parse_scan_truth(d, f"{capture_url}#{SCAN_TRUTH_ATTR}")


def parse_scan_truth(d, where: str) -> ScanTransform:
    """A scan truth (key ``object_from_scan``, scene name ``scene``) read from ``where``; ``ValueError``
    where ``d`` is not such an object."""
    try:
        T = np.asarray(d[SCAN_TRUTH_KEY], dtype=float)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise ValueError(f"scan truth {where!r} is not a JSON object with a 4×4 {SCAN_TRUTH_KEY!r}: "
                         f"{exc}") from exc
    if T.shape != (4, 4):
        raise ValueError(f"scan truth {where!r}: {SCAN_TRUTH_KEY!r} is {T.shape}, not 4×4")
    name = d.get(SCAN_TRUTH_SCENE_KEY) if isinstance(d, Mapping) else None
    return ScanTransform(T, name if isinstance(name, str) else None, where)


# ---- the contract ---------------------------------------------------------------------------------------
class TruthImage(Protocol):
    image: np.ndarray  # (H, W, 3) uint8
    labels: np.ndarray  # (H, W) uint8: 0 backdrop, 1 object, 2 platform


class RequestRenderer(Protocol):
    def render_request(self, request: RenderRequest) -> TruthImage: ...


@runtime_checkable
class Truth(Protocol):
    """What scoring needs from a simulated world."""

    def scenes(self, configured: str | None = None) -> dict[str, str]:
        """Scenes it renders truth for: name → the argument naming it (``configured`` included)."""
        ...

    def scene(self, name_or_path: str) -> Scene:
        """A scene by name or file; ``ValueError`` for an unknown one."""
        ...

    def scan_transform(self, scan_path: str) -> ScanTransform | None:
        """The scan's true scan→object transform, or None where it is unknown."""
        ...

    def object_masks(self, capture_url: str, attrs: Mapping, poses: np.ndarray,
                     frames: np.ndarray) -> np.ndarray | None:
        """True object masks (len(frames), H, W) bool of a capture's ``frames`` (``poses``: the measured
        (N, 4) of every frame, ``attrs``: the capture's attributes), or None for a capture it has no truth of."""
        ...

    def object_mesh(self, attrs: Mapping) -> tuple[np.ndarray, np.ndarray] | None:
        """The true surface (vertices (V, 3) mm, faces (F, 3)) in the object frame of a capture, or None."""
        ...

    def renderer(self, scene: Scene, kind: str = "raycast") -> RequestRenderer:
        """A truth renderer of ``scene`` for render requests (``raycast`` or ``mitsuba``); ``ValueError``
        for an unknown kind."""
        ...


# ---- the loader ---------------------------------------------------------------------------------------
class TruthPluginError(ImportError):
    """The truth plug-in asked for does not load, or truth is needed and there is none."""


def _load(spec: str, *, missing_ok: bool) -> Truth | None:
    module, _, attr = spec.partition(":")
    if not module or not attr:
        raise TruthPluginError(f"truth plug-in {spec!r}: expected 'module:attribute'")
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        missing = exc.name or ""
        if missing_ok and (module == missing or module.startswith(missing + ".")):
            log.warning("no truth plug-in (%s is not installed): no truth scores", module)
            return None
        raise TruthPluginError(f"truth plug-in {spec!r} does not load: {exc}") from exc
    try:
        obj = getattr(mod, attr)
    except AttributeError as exc:
        raise TruthPluginError(f"truth plug-in {spec!r}: {module} has no {attr!r}") from exc
    return obj() if isinstance(obj, type) else obj


@functools.cache
def _plugin_for(setting: str) -> Truth | None:
    if setting.lower() == OFF:
        log.info("truth plug-in turned off (%s=%s): no truth scores", PLUGIN_ENV, setting)
        return None
    if setting:
        return _load(setting, missing_ok=False)
    eps = sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda ep: ep.name)
    return _load(eps[0].value if eps else DEFAULT_PLUGIN, missing_ok=True)


def truth_plugin() -> Truth | None:
    """The truth plug-in (module docstring), loaded once per setting; None where there is none."""
    return _plugin_for(os.environ.get(PLUGIN_ENV, "").strip())


def require_truth() -> Truth:
    """The truth plug-in; :class:`TruthPluginError` where there is none."""
    plugin = truth_plugin()
    if plugin is None:
        raise TruthPluginError(f"no truth plug-in: install lightdome with its simulator (entry point group "
                               f"{ENTRY_POINT_GROUP!r}) or set {PLUGIN_ENV}=module:attribute")
    return plugin
