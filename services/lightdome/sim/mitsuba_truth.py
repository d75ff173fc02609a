"""A second ground-truth renderer of the simulated world: Mitsuba 3, beside the Open3D ray caster.

:class:`MitsubaRenderer` has the interface of :class:`lightdome.sim.truth.TruthRenderer` (it is a
subclass: the same meshes, welded normals, deformation, dome camera, lamps and gain) and replaces only
the per-pixel work: Mitsuba builds its own BVH of the same triangles, its ``perspective`` sensor makes
the rays, it intersects them, interpolates the shading normals and texture coordinates, evaluates its own
BSDFs (Mitsuba's plugins, or the material's ``mitsuba`` BSDF), samples its ``point``/``directional``
emitters and traces the shadow rays. What it shares with the ray caster is the *scene*, not the code
that turns it into pixels, so the two are independent truths of the same world.

Geometry, exactly as the ray caster: the object's triangle mesh (the same tessellation,
``lightdome.sim.shapes``; unwelded per corner so that the per-corner texture coordinates survive), the
platform (Lambert, the scene's albedo), the backdrop as the colour of rays that hit nothing (not a light:
it illuminates nothing, as in the ray caster). The sensor is a Mitsuba ``perspective`` camera built from
the :class:`~lightdome.core.camera.PinholeCamera`: ``fov_axis = "y"`` with fov = 2·atan(H / 2fy), the
principal point as ``principal_point_offset_x/y`` = ((W/2 − cx − ½)/W, (H/2 − cy − ½)/H) (pixel u's
centre is u in the project's convention and u + ½ on Mitsuba's film), ``to_world`` =
look_at(C, C + ẑ_cam, −ŷ_cam) (image y down). Non-square pixels (fx ≠ fy) are refused. The sub-pixel
sample positions are the ray caster's: one ray through each pixel centre for dome poses, a k × k grid
over each pixel for render requests (``supersample``), so the images are deterministic (no random
numbers at all: the lamps are delta lights, so one emitter sample per lamp is exact) and the labels
(majority over a pixel's rays), depth (nearest) and pixel means are computed as the ray caster does.

Calibration (8-bit units, checked against the ray caster in ``tests/sim/test_mitsuba.py``): a point lamp
of the ray caster's intensity u·colour is a Mitsuba ``point`` emitter of intensity I = π·u·colour·D²
(D the dome's lamp distance), a distant lamp a ``directional`` emitter of irradiance E = π·u·colour, and
the rendered radiance is multiplied by 255·gain. A Lambert surface of albedo ρ lit head-on at distance D
then reads 255·gain·u·ρ in both renderers (the ray caster's ``value = 255·gain·u·w(d)·π·f_r·cos θl`` with
f_r = ρ/π). Mitsuba's point emitter falls off as 1/d²; the request's falloff is applied per shading
point by multiplying Mitsuba's emitter sample by d²/D²·w(d) (w = (D/d)², D/d, 1 for
``inverse_square``, ``inverse``, ``none``), which is exact, not an approximation at the object's
centre. Shadows are Mitsuba's own shadow rays (``ray_test``); ``shadows=False`` skips them.

Materials. A material's ``mitsuba`` BSDF is used as given (a texture photograph for its reflectance is
sampled exactly as the ray caster samples its textures: same texels, bilinear, wrapping, v = 1 at the
top). A material without one is *approximated*: its albedo texture becomes Mitsuba's ``diffuse``
(Lambert) when it has no specular lobe, else a GGX ``roughplastic`` with that diffuse reflectance,
interface η = 1.5 and its specular scaled by
``specular.strength`` / 0.04 (so F0 = the strength and the diffuse term stays ≈ the albedo) and α = √(2 / (n + 2)) for the mean Phong exponent n
(times the mean shininess). Anisotropy, the sheen lobe, the height map's self-shadowing and the
Ashikhmin–Shirley diffuse's darkening towards grazing angles, (28/23)·(1 − (1 − cos θl/2)⁵)·(1 − (1 −
cos θv/2)⁵) relative to Lambert (1.14 head-on), are not reproduced: compare such materials between the
renderers in geometry, not in value. ``two_sided`` materials are wrapped in ``twosided``. Where the
interpolated normal faces away from the viewer (smooth normals at a silhouette) Mitsuba's BSDFs give 0;
the ray caster tilts the normal towards the viewer instead, so those few edge pixels differ.

Mitsuba is optional (``pip install mitsuba``); the ``llvm_ad_rgb`` variant is used, which needs libLLVM ≥
16 (Debian: ``apt-get install libllvm19``). Without it a clear :class:`MitsubaUnavailable` is raised.
"""

from __future__ import annotations

import functools
import threading

import numpy as np

from lightdome.core.camera import PinholeCamera
from lightdome.models.scene import MitsubaBsdf, Scene, TextureSpec
from lightdome.sim.scenes import load_scene
from lightdome.sim.textures import Texture
from lightdome.sim.truth import LABEL_OBJECT, LABEL_PLATFORM, Light, TruthImage, TruthRenderer, to_uint8

VARIANT = "llvm_ad_rgb"
_LOCK = threading.Lock()  # Mitsuba's variant is process-global; scene building is not thread-safe


class MitsubaUnavailable(RuntimeError):
    """Mitsuba 3 (or its LLVM back end) is not installed."""


@functools.lru_cache(maxsize=1)
def _mitsuba():
    """The ``mitsuba`` and ``drjit`` modules with the LLVM variant set, or a clear error."""
    try:
        import drjit as dr
        import mitsuba as mi
    except ImportError as exc:
        raise MitsubaUnavailable("the Mitsuba renderer needs Mitsuba 3: pip install mitsuba "
                                 f"(it is in the project's test extras: pip install -e '.[test]'): {exc}") from exc
    try:
        mi.set_variant(VARIANT)
        dr.eval(mi.Float([1.0]) * 2)  # the JIT loads libLLVM on first use
    except Exception as exc:  # no libLLVM: drjit raises a plain RuntimeError/ImportError
        raise MitsubaUnavailable(f"Mitsuba's {VARIANT} variant does not start ({exc}); it needs libLLVM ≥ 16 "
                                 "(Debian/Ubuntu: apt-get install libllvm19)") from exc
    return mi, dr


def available() -> bool:
    """Whether the Mitsuba renderer can run here."""
    try:
        _mitsuba()
    except MitsubaUnavailable:
        return False
    return True


def sensor_dict(cam: PinholeCamera) -> dict:
    """Mitsuba ``perspective`` sensor equivalent to ``cam`` (see the module docstring)."""
    mi, _ = _mitsuba()
    if abs(cam.fx - cam.fy) > 1e-6 * max(cam.fx, cam.fy):
        raise ValueError(f"the Mitsuba renderer needs square pixels (fx = fy), not fx={cam.fx}, fy={cam.fy}")
    W, H = cam.width, cam.height
    R = np.asarray(cam.R_wc, float)
    pos = cam.position
    return {
        "type": "perspective",
        "fov_axis": "y",
        "fov": float(np.degrees(2.0 * np.arctan(0.5 * H / cam.fy))),
        "principal_point_offset_x": float((0.5 * W - cam.cx - 0.5) / W),
        "principal_point_offset_y": float((0.5 * H - cam.cy - 0.5) / H),
        "near_clip": 1e-3,
        "far_clip": 1e7,
        "to_world": mi.ScalarTransform4f().look_at(origin=pos.tolist(), target=(pos + R[2]).tolist(),
                                                   up=(-R[1]).tolist()),
        "film": {"type": "hdrfilm", "width": W, "height": H, "rfilter": {"type": "box"}},
    }


def _texture(spec: TextureSpec, base_dir: str | None) -> dict | list[float]:
    """A Mitsuba texture with the texels, filtering and orientation of ``lightdome.sim.textures``."""
    mi, _ = _mitsuba()
    tex = Texture(spec, base_dir)
    img = np.clip(tex.image, 0.0, 1.0)
    if tex.constant:
        return img[0, 0].astype(float).tolist()
    tu, tv = (float(x) for x in tex.tiles)
    # ours: x = u·tu·w − ½, y = (1 − v·tv)·h − ½ (row 0 at the top); Mitsuba's bitmap: x = u'·w − ½, y = v'·h − ½
    to_uv = mi.ScalarTransform3f().translate([0.0, 1.0]) @ mi.ScalarTransform3f().scale([tu, -tv])
    return {"type": "bitmap", "data": mi.TensorXf(np.ascontiguousarray(img, np.float32)), "raw": True,
            "filter_type": "bilinear", "wrap_mode": "repeat", "to_uv": to_uv}


def _raw_constant(value: float) -> dict:
    """A constant texture that may exceed 1 (Mitsuba's ``rgb`` reflectances must lie in [0, 1])."""
    mi, _ = _mitsuba()
    return {"type": "bitmap", "data": mi.TensorXf(np.full((1, 1, 3), value, np.float32)), "raw": True,
            "filter_type": "nearest"}


def _value(v) -> dict | float:
    if isinstance(v, list):
        return {"type": "rgb", "value": [float(x) for x in v]}
    return v


def bsdf_dict(spec: MitsubaBsdf, base_dir: str | None) -> dict:
    """The Mitsuba plugin dictionary of a scene's ``mitsuba`` BSDF."""
    from lightdome.models.scene import MITSUBA_TEXTURED_PARAM

    d: dict = {"type": spec.type}
    for k, v in spec.params.items():
        d[k] = _value(v)
    if spec.type == "blendbsdf":
        d["bsdf_0"] = bsdf_dict(spec.bsdfs[0], base_dir)
        d["bsdf_1"] = bsdf_dict(spec.bsdfs[1], base_dir)
        if spec.weight_map is not None:
            w = _texture(spec.weight_map.model_copy(update={"gray": True}), base_dir)
            d["weight"] = w if isinstance(w, dict) else float(w[0])
        d.setdefault("weight", 0.5)
    elif spec.reflectance is not None:
        t = _texture(spec.reflectance, base_dir)
        d[MITSUBA_TEXTURED_PARAM[spec.type]] = t if isinstance(t, dict) else {"type": "rgb", "value": t}
    return d


def approximate_bsdf(material, base_dir: str | None) -> dict:
    """Mitsuba stand-in for a material without a ``mitsuba`` BSDF (see the module docstring)."""
    albedo = _texture(material.albedo, base_dir)
    albedo = albedo if isinstance(albedo, dict) else {"type": "rgb", "value": albedo}
    sp = material.specular
    if sp.strength <= 0:
        return {"type": "diffuse", "reflectance": albedo}
    shin = Texture(sp.shininess.model_copy(update={"gray": True}), base_dir).image.mean()
    shin = sp.min_shininess + (1.0 - sp.min_shininess) * float(np.clip(shin, 0, 1))
    n = 1.0 + (0.5 * (sp.exponent_u + sp.exponent_v) - 1.0) * shin
    # interface η = 1.5 (F0 = 0.04: the diffuse term stays ≈ the albedo), the specular scaled to F0
    return {"type": "roughplastic", "distribution": "ggx",
            "alpha": float(np.clip(np.sqrt(2.0 / (n + 2.0)), 0.01, 1.0)), "int_ior": 1.5, "nonlinear": False,
            "specular_reflectance": _raw_constant(min(sp.strength / 0.04, 25.0)),
            "diffuse_reflectance": albedo}


class MitsubaRenderer(TruthRenderer):
    """Renders a scene with Mitsuba 3; same interface and outputs as :class:`TruthRenderer`.

    ``render_pose`` samples each pixel at its centre (like the ray caster), ``render_request`` on a
    ``supersample`` × ``supersample`` grid over each pixel (default 4, like the ray caster).
    """

    def __init__(self, scene: Scene | str):
        self._mi, self._dr = _mitsuba()
        super().__init__(scene)
        base = self.scene.base_dir
        self._bsdfs = []
        for m in self.scene.materials:
            d = bsdf_dict(m.mitsuba, base) if m.mitsuba is not None else approximate_bsdf(m, base)
            if m.two_sided:
                d = {"type": "twosided", "bsdf": d}
            with _LOCK:
                self._bsdfs.append(self._mi.load_dict(d))
        with _LOCK:
            self._plat_bsdf = self._mi.load_dict(
                {"type": "diffuse", "reflectance": {"type": "rgb", "value": list(self.scene.platform.albedo)}})
        self._sub = 1  # sub-pixel grid of the current render (render_request sets it)

    def render_request(self, request, supersample: int = 4) -> TruthImage:
        k = int(supersample)
        if not 1 <= k <= 8:
            raise ValueError(f"supersample must be 1..8, not {supersample}")
        self._sub = k
        try:
            out = super().render_request(request, supersample=1)
        finally:
            self._sub = 1
        out.meta.update({"supersample": k, "renderer": "mitsuba"})
        return out

    def render_pose(self, *args, **kwargs) -> TruthImage:
        out = super().render_pose(*args, **kwargs)
        out.meta["renderer"] = "mitsuba"
        return out

    # ---- Mitsuba scene ------------------------------------------------------------------------------
    def _mesh(self, name: str, vertices, faces, normals, corner_uv, bsdf):
        mi, dr = self._mi, self._dr
        pos = np.ascontiguousarray(vertices[faces].reshape(-1, 3), np.float32)
        nrm = np.ascontiguousarray(normals[faces].reshape(-1, 3), np.float32)
        props = mi.Properties()
        props["bsdf"] = bsdf
        has_uv = corner_uv is not None
        m = mi.Mesh(name, len(pos), len(faces), props, has_vertex_normals=True, has_vertex_texcoords=has_uv)
        p = mi.traverse(m)
        p["vertex_positions"] = dr.ravel(mi.TensorXf(pos))
        p["vertex_normals"] = dr.ravel(mi.TensorXf(nrm))
        p["faces"] = dr.ravel(mi.TensorXu(np.arange(pos.shape[0], dtype=np.uint32).reshape(-1, 3)))
        if has_uv:
            p["vertex_texcoords"] = dr.ravel(mi.TensorXf(np.ascontiguousarray(corner_uv.reshape(-1, 2),
                                                                              np.float32)))
        p.update()
        return m

    def _emitters(self, lights: list[Light]) -> dict:
        out = {}
        for i, li in enumerate(lights):
            rgb = np.pi * np.asarray(li.rgb, float)
            if li.kind == "point":
                out[f"lamp{i}"] = {"type": "point", "position": np.asarray(li.vector, float).tolist(),
                                   "intensity": {"type": "rgb", "value": (rgb * li.reference_mm ** 2).tolist()}}
            else:
                out[f"lamp{i}"] = {"type": "directional",
                                   "direction": (-np.asarray(li.vector, float)).tolist(),
                                   "irradiance": {"type": "rgb", "value": rgb.tolist()}}
        return out

    def _render(self, cam: PinholeCamera, lights: list[Light], obj, plat, background: np.ndarray,
                gain: float, shadows: bool) -> TruthImage:
        mi, dr = self._mi, self._dr
        H, W, k = cam.height, cam.width, self._sub
        shapes: dict = {}
        obj_meshes, plat_meshes = [], []
        with _LOCK:
            if obj is not None:
                for m in np.unique(self.mesh.face_material):
                    sel = np.flatnonzero(self.mesh.face_material == m)
                    mesh = self._mesh(f"object{m}", obj[0], self.mesh.faces[sel], obj[1],
                                      self.mesh.corner_uv[sel], self._bsdfs[int(m)])
                    shapes[f"object{m}"] = mesh
                    obj_meshes.append(mesh)
            if plat is not None:
                mesh = self._mesh("platform", plat[0], self.platform.faces, plat[1], None, self._plat_bsdf)
                shapes["platform"] = mesh
                plat_meshes.append(mesh)
            scene = mi.load_dict({"type": "scene", **shapes, **self._emitters(lights)})
            sensor = mi.load_dict(sensor_dict(cam))

        # the ray caster's sample positions: pixel (u, v) spans [u − ½, u + ½) here, [u, u + 1) on the film
        n = H * W * k * k
        idx = np.arange(n)
        sx, sy = idx % k, (idx // k) % k
        px, py = (idx // (k * k)) % W, idx // (k * k * W)
        fx = (px + (sx + 0.5) / k) / W
        fy = (py + (sy + 0.5) / k) / H
        ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(fx.astype(np.float32), fy.astype(np.float32)),
                                   mi.Point2f(0.5, 0.5))
        si = scene.ray_intersect(ray)
        hit = si.is_valid()
        label = mi.UInt32(0)
        for mesh in obj_meshes:
            label = dr.select(hit & (si.shape == mi.ShapePtr(mesh)), LABEL_OBJECT, label)
        for mesh in plat_meshes:
            label = dr.select(hit & (si.shape == mi.ShapePtr(mesh)), LABEL_PLATFORM, label)
        bsdf = si.bsdf(ray)
        ctx = mi.BSDFContext()
        acc = mi.Color3f(0.0)
        for light, emitter in zip(lights, scene.emitters(), strict=True):
            ds, weight = emitter.sample_direction(si, mi.Point2f(0.5, 0.5), hit)  # I/d² or E
            if light.kind == "point":
                d_ref = ds.dist / light.reference_mm
                corr = {"inverse_square": mi.Float(1.0), "inverse": d_ref,
                        "none": d_ref * d_ref}[light.falloff]
                weight = weight * corr
            active = hit & (ds.pdf > 0)
            if shadows:
                sray = si.spawn_ray_to(ds.p) if light.kind == "point" else si.spawn_ray(ds.d)
                active &= ~scene.ray_test(sray, active)
            f = bsdf.eval(ctx, si, si.to_local(ds.d), active)
            acc += dr.select(active, f * weight, 0.0)
        rgb = np.array(acc, dtype=np.float64).reshape(3, -1).T  # drjit's Color3f is (3, N)
        labels = np.array(label, dtype=np.uint8).reshape(-1)
        depth = np.where(np.array(hit, dtype=bool).reshape(-1), np.array(si.t, dtype=np.float32).reshape(-1),
                         np.inf).astype(np.float32)
        linear = 255.0 * gain * rgb
        hit_np = labels > 0
        linear[~hit_np] = background
        # the k × k rays of a pixel are consecutive: pixel means, majority labels, nearest depth
        linear = linear.reshape(H * W, k * k, 3).mean(axis=1).astype(np.float32).reshape(H, W, 3)
        lab = labels.reshape(H * W, k * k)
        counts = np.stack([(lab == v).sum(-1) for v in range(3)], -1)
        labels = np.argmax(counts, axis=-1).astype(np.uint8).reshape(H, W)
        depth = depth.reshape(H * W, k * k).min(axis=1).reshape(H, W)
        return TruthImage(linear, to_uint8(linear), labels, depth,
                          {"camera": cam.to_dict(), "renderer": "mitsuba", "mitsuba_variant": VARIANT})


@functools.lru_cache(maxsize=4)
def _cached_renderer(key: str) -> MitsubaRenderer:
    return MitsubaRenderer(Scene.model_validate_json(key))


def mitsuba_renderer_for(scene: Scene | str) -> MitsubaRenderer:
    """A cached :class:`MitsubaRenderer` for ``scene``."""
    return _cached_renderer(load_scene(scene).model_dump_json())
