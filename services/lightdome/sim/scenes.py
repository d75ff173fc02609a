"""Built-in scenes after the paper's three objects, and loading scenes by name or file.

``load_scene("can")`` gives a built-in; ``load_scene("my.yaml")`` (or .json) reads a file. To start a scene
of your own: ``lightdome sim scenes --show can > my.yaml`` and edit it.
"""

from __future__ import annotations

import json
from pathlib import Path

from lightdome.models.scene import Scene


def _can() -> dict:
    return {
        "name": "can",
        "description": "A can wrapped in shiny handmade paper: textured albedo and shininess, anisotropic "
                       "paper-fibre highlights, embossed self-shadowing; brushed-metal caps.",
        "shape": {"kind": "cylinder", "radius": 33.0, "height": 120.0, "segments": 128, "cap_material": 1},
        "materials": [
            {"name": "handmade-paper",
             "albedo": {"source": "skimage:coffee", "low": 0.05, "high": 0.85},
             "specular": {"strength": 0.2, "exponent_u": 150.0, "exponent_v": 30.0,
                          "shininess": {"source": "skimage:brick", "gray": True, "tiles": [2.0, 1.0]},
                          "min_shininess": 0.15},
             "height": {"map": {"source": "skimage:gravel", "gray": True, "tiles": [2.0, 1.0],
                                "resolution": 128}, "depth": 1.5, "softness": 0.2}},
            {"name": "brushed-metal",
             "albedo": {"source": "constant", "value": [0.30, 0.30, 0.33]},
             "specular": {"strength": 0.6, "exponent_u": 400.0, "exponent_v": 60.0}},
        ],
        "platform": {"disc_radius": 24.0, "disc_thickness": 4.0, "post_radius": 6.0, "post_length": 200.0},
        # Exposed so that the paper's highlights only just clip, as a lab would set it: at the reference
        # 50 ms ~3 % of the visible object pixels of a paper-72 capture saturate (up to 9 % in one view),
        # at 40 ms ~0.6 % (bench/bench_saturation.py). Gain = exposure / reference_exposure_ms.
        "camera": {"exposure_ms": 40.0},
    }


def _cloth() -> dict:
    return {
        "name": "cloth",
        "description": "A folded cloth with textured shininess: woven anisotropic highlights, a velvet "
                       "sheen at grazing angles, thread self-shadowing; shaded on both sides.",
        "shape": {"kind": "sheet", "width": 120.0, "height": 120.0, "wave_amplitude": 6.0,
                  "wave_length": 40.0, "segments": 96},
        "materials": [
            {"name": "woven-cloth", "two_sided": True,
             "albedo": {"source": "skimage:immunohistochemistry", "low": 0.05, "high": 0.9},
             "specular": {"strength": 0.12, "exponent_u": 200.0, "exponent_v": 15.0,
                          "shininess": {"source": "skimage:grass", "gray": True, "tiles": [2.0, 2.0]},
                          "min_shininess": 0.1},
             "sheen": {"strength": 0.35, "roughness": 0.35, "color": [1.0, 0.95, 0.9]},
             "height": {"map": {"source": "skimage:brick", "gray": True, "tiles": [3.0, 3.0]},
                        "depth": 3.0}},
        ],
        "platform": {"disc_radius": 10.0, "disc_thickness": 4.0, "post_radius": 5.0, "post_length": 200.0},
    }


def _dog() -> dict:
    fur, nose = 0, 1
    leg = {"kind": "capsule", "radius": 9.0, "material": fur}
    return {
        "name": "dog",
        "description": "A stuffed dog: soft fur with a strong sheen lobe and fibre self-shadowing, a shiny "
                       "dark nose; concave between the legs (the visual hull cannot carve it).",
        "shape": {"kind": "composite", "voxel_mm": 2.0, "blend_mm": 6.0, "primitives": [
            {"kind": "ellipsoid", "center": [0, 0, 0], "radii": [48, 26, 26], "material": fur},
            {"kind": "ellipsoid", "center": [46, 28, 0], "radii": [22, 21, 20], "material": fur},
            {"kind": "ellipsoid", "center": [66, 22, 0], "radii": [13, 9, 10], "material": fur},
            {"kind": "ellipsoid", "center": [78, 24, 0], "radii": [4, 4, 5], "material": nose},
            {"kind": "ellipsoid", "center": [40, 48, 14], "radii": [6, 13, 8], "material": fur},
            {"kind": "ellipsoid", "center": [40, 48, -14], "radii": [6, 13, 8], "material": fur},
            {**leg, "start": [30, -10, 13], "end": [30, -50, 13]},
            {**leg, "start": [30, -10, -13], "end": [30, -50, -13]},
            {**leg, "start": [-30, -10, 13], "end": [-30, -50, 13]},
            {**leg, "start": [-30, -10, -13], "end": [-30, -50, -13]},
            {"kind": "capsule", "start": [-44, 6, 0], "end": [-62, 26, 0], "radius": 5.0, "material": fur},
        ]},
        "materials": [
            {"name": "fur",
             "albedo": {"source": "skimage:chelsea", "low": 0.05, "high": 0.9},
             "specular": {"strength": 0.03, "exponent_u": 12.0, "exponent_v": 12.0},
             "sheen": {"strength": 0.6, "roughness": 0.3, "color": [1.0, 0.92, 0.85]},
             "height": {"map": {"source": "skimage:grass", "gray": True, "tiles": [4.0, 2.0]},
                        "depth": 5.0}},
            {"name": "nose",
             "albedo": {"source": "constant", "value": [0.04, 0.03, 0.03]},
             "specular": {"strength": 0.3, "exponent_u": 200.0, "exponent_v": 200.0}},
        ],
        "platform": {"disc_radius": 45.0, "disc_thickness": 4.0, "post_radius": 8.0, "post_length": 200.0},
    }


BUILTINS = {"can": _can, "cloth": _cloth, "dog": _dog}
# Scene files shipped with the package (YAML), loadable by name too: load_scene("can-ggx")
SCENE_FILES = Path(__file__).parent / "scene_files"


def scene_file(name: str) -> Path | None:
    """The shipped scene file ``scene_files/<name>.yaml``, or None."""
    if not name or "/" in name or "\\" in name or name.startswith("."):
        return None
    path = SCENE_FILES / f"{name}.yaml"
    return path if path.is_file() else None


def list_scenes() -> list[tuple[str, str]]:
    """(name, description) of every built-in scene."""
    return [(name, f()["description"]) for name, f in BUILTINS.items()]


def load_scene(name_or_path: str | Path | Scene | dict) -> Scene:
    """A scene from a built-in name (``cloth``, ``can``, ``dog``), a YAML/JSON file, the name of a shipped
    scene file (``scene_files/<name>.yaml``, e.g. ``can-ggx``), a dict or a Scene.

    Raises ``ValueError`` naming the built-ins when the name is neither a built-in nor an existing file.
    """
    if isinstance(name_or_path, Scene):
        return name_or_path
    if isinstance(name_or_path, dict):
        return Scene.model_validate(name_or_path)
    key = str(name_or_path)
    if key in BUILTINS:
        return Scene.model_validate(BUILTINS[key]())
    path = Path(key)
    if path.is_file():
        return Scene.from_file(path)
    shipped = scene_file(key)
    if shipped is not None:
        return Scene.from_file(shipped)
    if key.lstrip().startswith("{"):
        return Scene.model_validate(json.loads(key))
    shipped_names = sorted(p.stem for p in SCENE_FILES.glob("*.yaml"))
    raise ValueError(f"unknown scene {key!r}: not a built-in ({', '.join(BUILTINS)}), not a shipped scene "
                     f"file ({', '.join(shipped_names)}) and not a file")
