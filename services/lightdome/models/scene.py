"""Scene files of the simulated dome (YAML or JSON): shape, material, platform, camera, lamp, scanner.

A scene says everything the simulator needs to render an image whose appearance is known exactly.
Lengths in mm, angles in degrees (see :mod:`lightdome.core.conventions`). Built-in scenes live in
``lightdome.sim.scenes``; this module is only the contract.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, model_validator

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
RGB = Annotated[list[float], Field(min_length=3, max_length=3, description="RGB, each in [0, 1]")]


class _M(BaseModel):
    model_config = ConfigDict(extra="forbid")


# ---- textures and materials --------------------------------------------------------------------------

class TextureSpec(_M):
    """A texture map: a photograph shipped with scikit-image (``skimage:coffee``), an image file, or a
    constant. Values are mapped linearly from [0, 1] to [``low``, ``high``]."""

    source: str = Field("constant", description="'constant', 'skimage:<name>' (e.g. skimage:brick) or a "
                                                "path to an image file")
    value: RGB = Field(default_factory=lambda: [0.5, 0.5, 0.5], description="for source 'constant'")
    low: float = Field(0.0, description="value that black maps to")
    high: float = Field(1.0, description="value that white maps to")
    tiles: Annotated[list[float], Field(min_length=2, max_length=2)] = Field(
        default_factory=lambda: [1.0, 1.0], description="repeats of the image over u, v in [0, 1]")
    gray: bool = Field(False, description="use the image's luminance (scalar maps)")
    resolution: int = Field(256, ge=8, le=2048, description="longest side the image is resized to")


class SpecularSpec(_M):
    """Anisotropic Ashikhmin–Shirley lobe: exponent ``exponent_u`` along the texture-u (weave) direction,
    ``exponent_v`` across it; ``shininess`` (a map in [0, 1]) scales both exponents and the strength."""

    strength: float = Field(0.04, ge=0, le=1, description="Fresnel reflectance at normal incidence")
    exponent_u: float = Field(60.0, ge=1, le=10000)
    exponent_v: float = Field(60.0, ge=1, le=10000)
    shininess: TextureSpec = Field(default_factory=lambda: TextureSpec(value=[1, 1, 1], gray=True))
    min_shininess: float = Field(0.2, ge=0, le=1, description="shininess map floor (0 = matte where black)")


class SheenSpec(_M):
    """Velvet/sheen lobe (Charlie distribution): bright rims at grazing angles, which Phong cannot make."""

    strength: float = Field(0.0, ge=0, le=1)
    roughness: float = Field(0.4, gt=0.05, le=1)
    color: RGB = Field(default_factory=lambda: [1.0, 1.0, 1.0])


class HeightSpec(_M):
    """Height map whose slopes shadow and mask light at low angles (azimuth-dependent self-shadowing)."""

    map: TextureSpec | None = None
    depth: float = Field(0.0, ge=0, le=20, description="slope = depth × height change per texel of the "
                                                        "(resized) map, height in [0, 1]; 0 disables it")
    softness: float = Field(0.15, gt=0.01, le=1)


# ---- Mitsuba 3 BSDFs (rendered by lightdome.sim.mitsuba_truth only) ----------------------------------

# Mitsuba's tabulated conductors (its `conductor`/`roughconductor` "material" names); "none": a perfect mirror
MITSUBA_CONDUCTORS = (
    "none", "a-C", "Ag", "Al", "AlAs", "AlSb", "Au", "Be", "Cr", "CsI", "Cu", "Cu2O", "CuO", "d-C", "Hg",
    "HgTe", "Ir", "K", "Li", "MgO", "Mo", "Na_palik", "Nb", "Ni_palik", "Rh", "Se", "SiC", "SnTe", "Ta", "Te",
    "ThF4", "TiC", "TiN", "TiO2", "VC", "V_palik", "VN", "W",
)
_RGB01 = ("rgb", 0.0, 1.0)
_IOR = ("float", 1.0, 4.0)
_ALPHA = ("float", 0.001, 1.0)
_UNIT = ("float", 0.0, 1.0)
_DIST = ("choice", ("beckmann", "ggx"))
_BOOL = ("bool",)
# Per BSDF type: parameter name → (kind, ...bounds). Only these names are accepted, so a typo is an error
# here rather than a silently ignored Mitsuba property.
MITSUBA_BSDF_PARAMS: dict[str, dict[str, tuple]] = {
    "diffuse": {"reflectance": _RGB01},
    "plastic": {"diffuse_reflectance": _RGB01, "specular_reflectance": _RGB01, "int_ior": _IOR,
                "ext_ior": _IOR, "nonlinear": _BOOL},
    "roughplastic": {"distribution": _DIST, "alpha": _ALPHA, "diffuse_reflectance": _RGB01,
                     "specular_reflectance": _RGB01, "int_ior": _IOR, "ext_ior": _IOR, "nonlinear": _BOOL},
    "conductor": {"material": ("choice", MITSUBA_CONDUCTORS), "eta": ("rgb", 0.0, 10.0),
                  "k": ("rgb", 0.0, 20.0), "specular_reflectance": _RGB01},
    "roughconductor": {"material": ("choice", MITSUBA_CONDUCTORS), "eta": ("rgb", 0.0, 10.0),
                       "k": ("rgb", 0.0, 20.0), "specular_reflectance": _RGB01, "distribution": _DIST,
                       "alpha": _ALPHA, "alpha_u": _ALPHA, "alpha_v": _ALPHA},
    "principled": {"base_color": _RGB01, "roughness": _UNIT, "metallic": _UNIT, "specular": _UNIT,
                   "spec_tint": _UNIT, "anisotropic": _UNIT, "sheen": _UNIT, "sheen_tint": _UNIT,
                   "clearcoat": _UNIT, "clearcoat_gloss": _UNIT, "eta": ("float", 1.01, 4.0)},
    "blendbsdf": {"weight": _UNIT},
}
# the parameter a `reflectance` texture feeds, per type
MITSUBA_TEXTURED_PARAM = {"diffuse": "reflectance", "plastic": "diffuse_reflectance",
                          "roughplastic": "diffuse_reflectance", "conductor": "specular_reflectance",
                          "roughconductor": "specular_reflectance", "principled": "base_color"}


def _check_param(bsdf: str, name: str, value, rule: tuple):
    kind = rule[0]
    where = f"mitsuba {bsdf} parameter {name!r}"
    if kind == "bool":
        if not isinstance(value, bool):
            raise ValueError(f"{where} must be true or false, not {value!r}")
        return value
    if kind == "choice":
        if value not in rule[1]:
            raise ValueError(f"{where} must be one of {', '.join(rule[1])}, not {value!r}")
        return value
    lo, hi = rule[1], rule[2]
    vals = value if isinstance(value, list) else [value]
    if kind == "float" and isinstance(value, list):
        raise ValueError(f"{where} must be a number, not a list")
    if kind == "rgb" and isinstance(value, list) and len(value) != 3:
        raise ValueError(f"{where} must be a number or an RGB list of 3 numbers, not {len(value)} numbers")
    for v in vals:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or v != v:
            raise ValueError(f"{where} must be numeric, not {v!r}")
        if not lo <= v <= hi:
            raise ValueError(f"{where} must lie in [{lo}, {hi}], not {v}")
    return [float(v) for v in value] if isinstance(value, list) else float(value)


class MitsubaBsdf(_M):
    """A Mitsuba 3 BSDF for the Mitsuba renderer (``lightdome.sim.mitsuba_truth``), named by its plugin
    ``type`` with a few of its parameters (Mitsuba's own names and units; see MITSUBA_BSDF_PARAMS for the
    accepted names and their ranges). ``blendbsdf`` mixes exactly two nested BSDFs ``bsdfs`` by ``weight``
    (0: the first, 1: the second). The ray caster cannot evaluate these: it renders the material's
    ordinary fields (albedo, specular, ...) instead, which the scene should set as an approximation."""

    type: Literal["diffuse", "plastic", "roughplastic", "conductor", "roughconductor", "principled",
                  "blendbsdf"]
    params: dict[str, float | bool | str | list[float]] = Field(
        default_factory=dict, max_length=12, description="Mitsuba parameters: numbers, RGB lists, "
                                                         "'ggx'/'beckmann', conductor names, booleans")
    reflectance: TextureSpec | None = Field(
        None, description="texture for the type's reflectance (diffuse: reflectance; (rough)plastic: "
                          "diffuse_reflectance; (rough)conductor: specular_reflectance; principled: "
                          "base_color), RGB in [0, 1]; paths resolve against the scene file's folder")
    bsdfs: list[MitsubaBsdf] = Field(default_factory=list, max_length=2,
                                     description="blendbsdf: the two BSDFs it mixes")
    weight_map: TextureSpec | None = Field(
        None, description="blendbsdf: a map of the weight in [0, 1] (its luminance), e.g. a band or a "
                          "label printed on the body; instead of the 'weight' parameter")

    @model_validator(mode="after")
    def _check(self):
        rules = MITSUBA_BSDF_PARAMS[self.type]
        unknown = sorted(set(self.params) - set(rules))
        if unknown:
            raise ValueError(f"mitsuba {self.type} has no parameter {', '.join(map(repr, unknown))} "
                             f"(accepted: {', '.join(rules)})")
        self.params = {k: _check_param(self.type, k, v, rules[k]) for k, v in self.params.items()}
        if self.type == "blendbsdf":
            if len(self.bsdfs) != 2:
                raise ValueError(f"mitsuba blendbsdf needs exactly two 'bsdfs', got {len(self.bsdfs)}")
            if self.reflectance is not None:
                raise ValueError("mitsuba blendbsdf takes no 'reflectance' texture (give it to the bsdfs)")
            if self.weight_map is not None and "weight" in self.params:
                raise ValueError("mitsuba blendbsdf: give the 'weight' parameter or a 'weight_map', not both")
        elif self.weight_map is not None:
            raise ValueError(f"'weight_map' is only for mitsuba blendbsdf, not {self.type}")
        if self.type != "blendbsdf" and self.bsdfs:
            raise ValueError(f"'bsdfs' is only for mitsuba blendbsdf, not {self.type}")
        if self.reflectance is not None and self.reflectance.gray:
            raise ValueError("a mitsuba reflectance texture is RGB: 'gray' must be false")
        if self.reflectance is not None and MITSUBA_TEXTURED_PARAM[self.type] in self.params:
            raise ValueError(f"give mitsuba {self.type} either the {MITSUBA_TEXTURED_PARAM[self.type]!r} "
                             "parameter or a 'reflectance' texture, not both")
        if self.type == "conductor" or self.type == "roughconductor":
            if "material" in self.params and ({"eta", "k"} & set(self.params)):
                raise ValueError(f"mitsuba {self.type}: give 'material' or 'eta'/'k', not both")
        if self.type == "roughconductor" and "alpha" in self.params and ({"alpha_u", "alpha_v"}
                                                                         & set(self.params)):
            raise ValueError("mitsuba roughconductor: give 'alpha' or 'alpha_u'/'alpha_v', not both")
        return self

    def depth(self) -> int:
        return 1 + max((b.depth() for b in self.bsdfs), default=0)


class MaterialSpec(_M):
    name: str = "material"
    albedo: TextureSpec = Field(default_factory=TextureSpec, description="diffuse albedo, RGB in [0, 1]")
    specular: SpecularSpec = Field(default_factory=SpecularSpec)
    sheen: SheenSpec = Field(default_factory=SheenSpec)
    height: HeightSpec = Field(default_factory=HeightSpec)
    two_sided: bool = Field(False, description="shade the back face too (sheets)")
    mitsuba: MitsubaBsdf | None = Field(
        None, description="a Mitsuba 3 BSDF for the Mitsuba renderer (`--renderer mitsuba`); the ray caster "
                          "renders the fields above instead, as an approximation")

    @model_validator(mode="after")
    def _mitsuba_depth(self):
        if self.mitsuba is not None and self.mitsuba.depth() > 3:
            raise ValueError("mitsuba blendbsdf nesting is limited to 3 levels")
        return self


# ---- shapes ------------------------------------------------------------------------------------------

class Primitive(_M):
    """One part of a composite, smoothly united with the others and meshed (marching cubes)."""

    kind: Literal["ellipsoid", "capsule", "box"]
    center: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0], description="ellipsoid/box centre, mm")
    radii: Vec3 = Field(default_factory=lambda: [10.0, 10.0, 10.0], description="ellipsoid radii / box "
                                                                                  "half-sizes, mm")
    start: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0], description="capsule end, mm")
    end: Vec3 = Field(default_factory=lambda: [0.0, 10.0, 0.0], description="capsule end, mm")
    radius: float = Field(5.0, gt=0, description="capsule radius, mm")
    material: int = Field(0, ge=0, description="index into Scene.materials")


class ShapeSpec(_M):
    """The object's true shape, in its own frame, centred so the box centre is the rotation centre."""

    kind: Literal["cylinder", "sheet", "composite", "mesh"]
    radius: float = Field(30.0, gt=0, description="cylinder radius, mm")
    height: float = Field(100.0, gt=0, description="cylinder height (along Y) / sheet height, mm")
    width: float = Field(100.0, gt=0, description="sheet width (along X), mm")
    wave_amplitude: float = Field(0.0, ge=0, description="sheet: folds along Z, mm")
    wave_length: float = Field(40.0, gt=0, description="sheet: fold wavelength along X, mm")
    segments: int = Field(128, ge=8, le=2048, description="tessellation around / across")
    cap_material: int = Field(0, ge=0, description="cylinder: material of the end caps")
    primitives: list[Primitive] = Field(default_factory=list, description="composite parts")
    blend_mm: float = Field(6.0, ge=0, description="composite: smooth-union blending radius")
    voxel_mm: float = Field(2.0, gt=0.2, le=20, description="composite: meshing resolution")
    path: str | None = Field(None, description="mesh file (PLY/OBJ/...), relative to the scene file")
    mesh_scale: float = Field(1.0, gt=0)

    @model_validator(mode="after")
    def _check(self):
        if self.kind == "composite" and not self.primitives:
            raise ValueError("a composite shape needs at least one primitive")
        if self.kind == "mesh" and not self.path:
            raise ValueError("a mesh shape needs 'path'")
        return self


class PlatformSpec(_M):
    """The platform under the object: a disc on a post, turning with the object. It hides views from
    below and casts shadows; removing the object for background plates leaves the platform."""

    enabled: bool = True
    disc_radius: float = Field(20.0, ge=0)
    disc_thickness: float = Field(4.0, gt=0)
    post_radius: float = Field(6.0, gt=0)
    post_length: float = Field(200.0, ge=0)
    gap: float = Field(0.0, ge=0, description="space between the object's bottom and the disc, mm")
    albedo: RGB = Field(default_factory=lambda: [0.04, 0.04, 0.04])

    def described(self) -> dict | None:
        """The platform as a rig describes it (``RigConfig.platform``, mm), or None when there is none."""
        if not self.enabled or (self.disc_radius <= 0 and self.post_length <= 0):
            return None
        return {"disc_radius_mm": self.disc_radius, "disc_thickness_mm": self.disc_thickness,
                "post_radius_mm": self.post_radius, "post_length_mm": self.post_length, "gap_mm": self.gap}


class SceneCamera(_M):
    """The dome's fixed camera on +Z looking at the origin (intrinsics from ``fov_deg`` unless given)."""

    width: int = Field(640, ge=8, le=4096)
    height: int = Field(480, ge=8, le=4096)
    fov_deg: float = Field(20.0, gt=0, lt=179, description="vertical field of view")
    fx: float | None = Field(None, gt=0)
    fy: float | None = Field(None, gt=0)
    cx: float | None = None
    cy: float | None = None
    distance_mm: float = Field(600.0, gt=0)
    exposure_ms: float = Field(50.0, gt=0, le=10000, description="default exposure (the rig's default)")
    reference_exposure_ms: float = Field(50.0, gt=0, description="exposure at which gain is 1")
    read_noise: float = Field(1.0, ge=0, description="σ of additive noise, 8-bit units")
    shot_noise: float = Field(0.05, ge=0, description="Poisson-like noise: σ² += shot_noise · signal")
    seed: int | None = Field(None, description="noise seed (None: fresh noise every frame)")


class SceneLamp(_M):
    distance_mm: float = Field(800.0, gt=0)
    intensity: float = Field(1.0, ge=0)
    falloff: Literal["inverse", "inverse_square", "none"] = Field(
        "inverse_square", description="how irradiance varies with the distance d of a surface point: "
                                      "(D/d)^2, D/d or 1, D = distance_mm")
    color: RGB = Field(default_factory=lambda: [1.0, 1.0, 1.0])


class SceneScanner(_M):
    noise_mm: float = Field(0.3, ge=0, description="σ of Gaussian noise along the normal")
    rotation_deg: Vec3 = Field(default_factory=lambda: [2.0, -3.0, 1.5],
                               description="misalignment, rotations about X, Y, Z (applied Rz·Ry·Rx)")
    translation_mm: Vec3 = Field(default_factory=lambda: [4.0, -2.0, 3.0])
    seed: int = 0
    max_triangles: int | None = Field(None, ge=100, description="decimate the scan to this many triangles")


class Scene(_M):
    """Everything the simulated dome renders from. Load with ``lightdome.sim.scenes.load_scene``."""

    name: str = "scene"
    description: str = ""
    shape: ShapeSpec
    materials: list[MaterialSpec] = Field(..., min_length=1)
    platform: PlatformSpec = Field(default_factory=PlatformSpec)
    backdrop: RGB = Field(default_factory=lambda: [0.12, 0.16, 0.30],
                          description="colour (at gain 1) of rays that hit nothing, in [0, 1]")
    camera: SceneCamera = Field(default_factory=SceneCamera)
    lamp: SceneLamp = Field(default_factory=SceneLamp)
    scanner: SceneScanner = Field(default_factory=SceneScanner)
    base_dir: str | None = Field(None, description="directory relative paths resolve against (set by "
                                                   "load_scene)")

    @model_validator(mode="after")
    def _materials_exist(self):
        used = {self.shape.cap_material} | {p.material for p in self.shape.primitives}
        bad = [i for i in used if i >= len(self.materials)]
        if bad:
            raise ValueError(f"material index {bad} but the scene has {len(self.materials)} materials")
        return self

    def with_resolution(self, width: int, height: int) -> Scene:
        """The same scene with a different image size (same field of view; explicit intrinsics scaled)."""
        cam = self.camera
        sx, sy = width / cam.width, height / cam.height
        upd: dict = {"width": width, "height": height}
        for k, s in (("fx", sx), ("fy", sy)):
            if getattr(cam, k) is not None:
                upd[k] = getattr(cam, k) * s
        for k, s in (("cx", sx), ("cy", sy)):
            if getattr(cam, k) is not None:
                upd[k] = (getattr(cam, k) + 0.5) * s - 0.5
        return self.model_copy(update={"camera": cam.model_copy(update=upd)})

    @classmethod
    def from_file(cls, path: str | Path) -> Scene:
        path = Path(path)
        text = path.read_text()
        data = yaml.safe_load(text) if path.suffix.lower() in (".yaml", ".yml") else json.loads(text)
        scene = cls.model_validate(data or {})
        if scene.base_dir is None:
            scene = scene.model_copy(update={"base_dir": str(path.resolve().parent)})
        return scene
