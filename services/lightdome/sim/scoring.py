"""The simulated world's truth, for scoring: :class:`SimTruth`, the :class:`lightdome.models.truth.Truth`
plug-in (entry point ``lightdome.truth: sim``). Production code reaches it only through
:func:`lightdome.models.truth.truth_plugin`, never by importing this package."""

from __future__ import annotations

import hashlib
import logging
from collections import OrderedDict
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from lightdome.models.scene import Scene
from lightdome.models.truth import ScanTransform, read_scan_truth

log = logging.getLogger(__name__)

TRUE_MASKS_FILE = "true_masks.npy"  # beside a lightdome.sim.synthetic capture store
_MASK_CACHE = 4  # captures whose truth masks are kept (the silhouette and carve stages score the same frames)


def missing_scene_files(scene: Scene) -> list[str]:
    """The files ``scene`` refers to (a ``mesh`` shape's, image textures') that are not on this host."""
    base = Path(scene.base_dir) if scene.base_dir else None

    def absent(path: str) -> bool:
        p = Path(path)
        if not p.is_absolute() and base is not None:
            p = base / p
        return not p.is_file()

    out = []
    if scene.shape.kind == "mesh" and scene.shape.path and absent(scene.shape.path):
        out.append(scene.shape.path)
    for m in scene.materials:
        maps = [m.albedo, m.specular.shininess, m.height.map]
        for t in maps:
            if t is not None and t.source != "constant" and not t.source.startswith("skimage:") \
                    and absent(t.source):
                out.append(t.source)
    return out


class SimTruth:
    """Truth of the simulator's scenes (:mod:`lightdome.sim.scenes`) and of its captures: those of the
    simulated dome and :mod:`~lightdome.sim.direct_capture` (the scene in the capture's attributes) and those
    of :mod:`~lightdome.sim.synthetic` (``true_masks.npy`` beside the store, and the scene). A scene whose
    files (a mesh, image textures) are not on this host gives no true masks and no true surface."""

    def __init__(self) -> None:
        self._masks: OrderedDict[str, np.ndarray] = OrderedDict()

    def scenes(self, configured: str | None = None) -> dict[str, str]:
        """The built-ins, the shipped scene files (by absolute path) and ``configured``: name → argument."""
        from lightdome.sim.scenes import BUILTINS, SCENE_FILES

        out = {name: name for name in BUILTINS}
        out.update({p.stem: str(p) for p in sorted(SCENE_FILES.glob("*.yaml"))})
        if configured:
            out.setdefault(configured, configured)
        return out

    def scene(self, name_or_path: str) -> Scene:
        from lightdome.sim.scenes import load_scene

        return load_scene(name_or_path)

    def scan_transform(self, scan_path: str) -> ScanTransform | None:
        return read_scan_truth(scan_path)

    def object_masks(self, capture_url: str, attrs: Mapping, poses: np.ndarray,
                     frames: np.ndarray) -> np.ndarray | None:
        frames = np.asarray(frames, dtype=int)
        p = Path(capture_url).parent / TRUE_MASKS_FILE
        if p.is_file():
            m = np.load(p)
            return m[frames] if m.shape[0] == len(poses) else None
        scene = attrs.get("scene")
        if not isinstance(scene, dict) or "shape" not in scene or "camera" not in scene:
            return None
        poses = np.asarray(poses, dtype=float)
        key = hashlib.sha1(repr((capture_url, scene)).encode() + poses[frames].tobytes()
                           + frames.tobytes()).hexdigest()
        if key in self._masks:
            self._masks.move_to_end(key)
            return self._masks[key].copy()
        from lightdome.sim.truth import LABEL_OBJECT, renderer_for

        try:
            sc = Scene.model_validate(scene)
        except ValidationError as exc:  # a scene of another simulator version: no truth, no score
            log.warning("capture %s: its scene does not load (%s): no true masks", capture_url,
                        exc.errors()[0].get("msg", exc))
            return None
        missing = missing_scene_files(sc)
        if missing:  # a scene made on another host (its mesh, its textures): no truth here
            log.warning("capture %s: its scene's files are not on this host (%s): no true masks", capture_url,
                        ", ".join(missing))
            return None
        renderer = renderer_for(sc)
        masks = np.stack([renderer.render_pose(*poses[i]).labels == LABEL_OBJECT for i in frames])
        self._masks[key] = masks
        while len(self._masks) > _MASK_CACHE:
            self._masks.popitem(last=False)
        return masks.copy()

    def object_mesh(self, attrs: Mapping) -> tuple[np.ndarray, np.ndarray] | None:
        scene = attrs.get("scene")
        if not isinstance(scene, dict) or "shape" not in scene:
            return None
        from lightdome.sim.shapes import build_object_mesh

        try:
            sc = Scene.model_validate(scene)
        except ValidationError:  # not a scene of the truth renderer (another version's)
            return None
        if missing_scene_files(sc):  # a scene made on another host: no true surface here
            return None
        m = build_object_mesh(sc)
        return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)

    def renderer(self, scene: Scene, kind: str = "raycast"):
        from lightdome.sim.truth import renderer_for

        return renderer_for(scene, renderer=kind)
