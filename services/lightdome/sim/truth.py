"""Ground-truth renderer: exact images of a scene by per-pixel ray casting (Open3D RaycastingScene, CPU).

Two entry points:

* :meth:`TruthRenderer.render_pose` — the dome: object (and platform) at rig pose (α, β, γ), the dome's
  fixed camera, the lamp on its arm at λ (``conventions.lamp_position``), the backdrop behind;
* :meth:`TruthRenderer.render_request` — a :class:`~lightdome.models.render_request.RenderRequest`
  (camera, lamps, falloff, deformation, background) in the object's frame, no platform, for scoring the
  render service.

Direct light only, with cast shadows (a shadow ray to every lamp). Pixel values are in 8-bit units:
``linear`` is float and unclipped, ``image`` is rounded and clipped to uint8 (no noise: the simulated
camera adds that). One ray through each pixel centre, no anti-aliasing.

Brightness: value = 255 · gain · Σ_lamps u · colour · w(d) · π f_r · cos θl · visibility, with gain =
exposure / reference exposure, u the lamp intensity (a request's intensity × the scene lamp's), and w the
falloff relative to the dome's lamp distance D: (D/d)² for ``inverse_square``, D/d for ``inverse``, 1 for
``none`` and for distant lamps (whose irradiance is the dome lamp's at the origin).
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass, field

import numpy as np

from lightdome.core import deform as deformlib
from lightdome.core.camera import PinholeCamera
from lightdome.core.conventions import lamp_position, normalize, object_rotation
from lightdome.core.materials import BrdfParams, radiance_factor
from lightdome.models.render_request import RenderRequest
from lightdome.models.scene import MaterialSpec, Scene
from lightdome.sim.scenes import load_scene
from lightdome.sim.shapes import SceneMesh, build_object_mesh, build_platform_mesh
from lightdome.sim.textures import Texture
from lightdome.stores.raycast import mesh_scene

LABEL_BACKDROP, LABEL_OBJECT, LABEL_PLATFORM = 0, 1, 2
_EPS_MM = 0.05  # shadow-ray origin offset along the geometric normal
REQUEST_SUPERSAMPLE = 4  # rays per pixel side for render-request truths (4 × 4 per pixel)


@dataclass
class TruthImage:
    linear: np.ndarray  # (H, W, 3) float32, 8-bit units, unclipped, noise-free
    image: np.ndarray  # (H, W, 3) uint8, rounded and saturated
    labels: np.ndarray  # (H, W) uint8: 0 backdrop, 1 object, 2 platform
    depth: np.ndarray  # (H, W) float32: distance from the camera centre along the ray (inf: nothing)
    meta: dict = field(default_factory=dict)


@dataclass
class Light:
    """A lamp in the world frame of one render."""

    kind: str  # "point" or "distant"
    vector: np.ndarray  # position (point) or unit direction towards the lamp (distant)
    rgb: np.ndarray  # (3,) intensity × colour
    falloff: str = "inverse_square"
    reference_mm: float = 800.0


def to_uint8(linear: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(linear), 0, 255).astype(np.uint8)


def scene_camera(scene: Scene, width: int | None = None, height: int | None = None) -> PinholeCamera:
    """The dome's fixed camera of ``scene`` (on +Z at ``camera.distance_mm``, looking at the origin)."""
    c = scene if width is None else scene.with_resolution(width, height)
    cam = c.camera
    fx, fy, cx, cy = PinholeCamera.from_fov(cam.width, cam.height, cam.fov_deg)
    return PinholeCamera.look_at([0, 0, cam.distance_mm], [0, 0, 0], [0, 1, 0], cam.width, cam.height,
                                 fx=cam.fx or fx, fy=cam.fy or fy,
                                 cx=cam.cx if cam.cx is not None else cx,
                                 cy=cam.cy if cam.cy is not None else cy)


class _Material:
    """Textures of one MaterialSpec, evaluated to BRDF parameters at texture coordinates."""

    def __init__(self, spec: MaterialSpec, base_dir: str | None):
        self.spec = spec
        self.albedo = Texture(spec.albedo, base_dir)
        self.shininess = Texture(spec.specular.shininess.model_copy(update={"gray": True}), base_dir)
        self.slope = None
        if spec.height.map is not None and spec.height.depth > 0:
            hm = Texture(spec.height.map.model_copy(update={"gray": True}), base_dir)
            self.slope = hm.gradient()

    def params(self, uv: np.ndarray) -> BrdfParams:
        s = self.spec
        n = uv.shape[0]
        rd = np.clip(self.albedo.sample(uv), 0.0, 1.0)
        shin = np.clip(self.shininess.sample(uv)[:, 0], 0.0, 1.0)
        shin = s.specular.min_shininess + (1.0 - s.specular.min_shininess) * shin
        rs = s.specular.strength * shin
        nu = 1.0 + (s.specular.exponent_u - 1.0) * shin
        nv = 1.0 + (s.specular.exponent_v - 1.0) * shin
        sheen = np.broadcast_to(s.sheen.strength * np.asarray(s.sheen.color, float), (n, 3))
        rough = np.full(n, s.sheen.roughness)
        if self.slope is not None:
            slope = s.height.depth * np.stack([self.slope[0].sample(uv)[:, 0],
                                               self.slope[1].sample(uv)[:, 0]], -1)
        else:
            slope = np.zeros((n, 2))
        return BrdfParams(rd, rs, nu, nv, sheen, rough, slope, s.height.softness)


def _concat_params(parts: list[tuple[np.ndarray, BrdfParams]], n: int) -> BrdfParams:
    """Scatter per-material parameter sets back into one set for all ``n`` points."""
    out = BrdfParams(np.zeros((n, 3)), np.zeros(n), np.ones(n), np.ones(n), np.zeros((n, 3)),
                     np.full(n, 0.5), np.zeros((n, 2)), np.full(n, 0.15))
    for idx, p in parts:
        out.rd[idx] = p.rd
        out.rs[idx] = p.rs
        out.nu[idx] = p.nu
        out.nv[idx] = p.nv
        out.sheen[idx] = p.sheen
        out.sheen_rough[idx] = p.sheen_rough
        out.slope[idx] = p.slope
        out.softness[idx] = p.softness
    return out


class TruthRenderer:
    """Renders one scene exactly. Builds the meshes and textures once; one RaycastingScene per image."""

    def __init__(self, scene: Scene | str):
        self.scene = load_scene(scene)
        self.mesh: SceneMesh = build_object_mesh(self.scene)
        self.bbox_min, self.bbox_max = self.mesh.bbox
        self.platform: SceneMesh | None = build_platform_mesh(self.scene.platform, float(self.bbox_min[1]))
        self.materials = [_Material(m, self.scene.base_dir) for m in self.scene.materials]
        self.two_sided = np.array([m.two_sided for m in self.scene.materials])
        self._seam_pairs = _coincident_pairs(self.mesh.vertices)
        self._rest_normals = self.vertex_normals(self.mesh.vertices)
        self._rest_tangents = deformlib.face_tangents(self.mesh.vertices, self.mesh.faces, self.mesh.corner_uv)
        if self.platform is not None:
            self._plat_normals = deformlib.vertex_normals(self.platform.vertices, self.platform.faces)

    # ---- public API ---------------------------------------------------------------------------------
    def vertex_normals(self, vertices: np.ndarray) -> np.ndarray:
        """Smooth unit normals of the object mesh at ``vertices`` (deformed or not).

        Copies of a vertex on a texture seam are welded (their normals averaged) where the surface is
        smooth (normals within 60°), so seams do not show in the shading; sharp edges such as a can's
        rim stay sharp.
        """
        f = self.mesh.faces
        fn = deformlib.face_normals(vertices, f, normalize=False)
        raw = np.zeros_like(vertices, dtype=float)
        for k in range(3):
            np.add.at(raw, f[:, k], fn)
        i, j = self._seam_pairs
        if i.size:
            unit = normalize(raw)
            smooth = np.sum(unit[i] * unit[j], axis=1) > 0.5
            welded = raw.copy()
            np.add.at(welded, i[smooth], raw[j[smooth]])
            raw = welded
        return normalize(raw)

    def camera(self, width: int | None = None, height: int | None = None) -> PinholeCamera:
        return scene_camera(self.scene, width, height)

    def gain(self, exposure_ms: float | None = None) -> float:
        cam = self.scene.camera
        return float((exposure_ms if exposure_ms is not None else cam.exposure_ms) / cam.reference_exposure_ms)

    def dome_light(self, lam_deg: float) -> Light:
        lamp = self.scene.lamp
        return Light("point", lamp_position(lam_deg, lamp.distance_mm),
                     lamp.intensity * np.asarray(lamp.color, float), lamp.falloff, lamp.distance_mm)

    def render_pose(self, alpha: float, beta: float, gamma: float, lam: float, *,
                    object_present: bool = True, platform: bool = True, exposure_ms: float | None = None,
                    width: int | None = None, height: int | None = None,
                    shadows: bool = True, lamp_on: bool = True) -> TruthImage:
        """The dome's image at rig pose (α, β, γ, λ) in degrees; ``object_present=False`` for a plate,
        ``lamp_on=False`` for a dark frame (only the self-lit backdrop)."""
        R = object_rotation(alpha, beta, gamma)
        cam = self.camera(width, height)
        gain = self.gain(exposure_ms)
        obj = None
        if object_present:
            obj = (self.mesh.vertices @ R.T, self._rest_normals @ R.T, self._rest_tangents @ R.T)
        plat = None
        if platform and self.platform is not None:
            plat = (self.platform.vertices @ R.T, self._plat_normals @ R.T)
        bg = 255.0 * gain * np.asarray(self.scene.backdrop, float)
        lights = [self.dome_light(lam)] if lamp_on else []
        out = self._render(cam, lights, obj, plat, bg, gain, shadows)
        out.meta.update({"pose_deg": [alpha, beta, gamma, lam], "exposure_ms": exposure_ms or
                         self.scene.camera.exposure_ms, "gain": gain, "object_present": object_present})
        return out

    def deformed_vertices(self, deformation: list) -> np.ndarray:
        """The true shape's vertices after ``deformation`` (RenderRequest ops), object frame."""
        ops = [op.model_dump() if hasattr(op, "model_dump") else dict(op) for op in deformation]
        return deformlib.deform_points(self.mesh.vertices, ops, self.bbox_min, self.bbox_max)

    def render_request(self, request: RenderRequest | dict, supersample: int = REQUEST_SUPERSAMPLE) -> TruthImage:
        """The exact image for a render-service request (object frame, no platform, no noise).

        Each pixel is the mean of ``supersample``² rays on a regular grid over its area (what a sensor's
        pixel integrates), not a point sample at its centre: a point-sampled truth aliases the texture and
        the silhouette, and a comparison pixel for pixel then measures the aliasing of both images more
        than the rendering. Labels are the majority of a pixel's rays; depth the nearest.
        """
        req = request if isinstance(request, RenderRequest) else RenderRequest.model_validate(request)
        c = req.camera
        k = int(supersample)
        if not 1 <= k <= 8:
            raise ValueError(f"supersample must be 1..8, not {supersample}")
        # the same field of view on a k-times finer grid: sub-pixel centres average to the pixel centres
        cam = PinholeCamera.look_at(c.position, c.look_at, c.up, c.width * k, c.height * k, fov_deg=c.fov_deg)
        verts = self.deformed_vertices(req.deformation) if req.deformation else self.mesh.vertices
        normals = self.vertex_normals(verts)
        tangents = deformlib.face_tangents(verts, self.mesh.faces, self.mesh.corner_uv)
        lamp = self.scene.lamp
        base = lamp.intensity * np.asarray(lamp.color, float)
        lights = []
        for li in req.lights:
            rgb = base * li.intensity * np.asarray(li.color, float)
            if li.position is not None:
                lights.append(Light("point", np.asarray(li.position, float), rgb, req.falloff, lamp.distance_mm))
            else:
                lights.append(Light("distant", normalize(np.asarray(li.direction, float)), rgb))
        gain = self.gain()
        bg = 255.0 * np.asarray(req.background, float)
        out = self._render(cam, lights, (verts, normals, tangents), None, bg, gain, req.options.shadows)
        if k > 1:
            out = _box_downsample(out, k)
        out.meta.update({"gain": gain, "n_lights": len(lights), "supersample": k})
        return out

    # ---- the renderer -------------------------------------------------------------------------------
    def _pixel_rays(self, cam: PinholeCamera) -> tuple[np.ndarray, np.ndarray]:
        """Ray origin and (H·W, 3) unit directions of ``cam``, cached for the last few cameras."""
        key = json.dumps(cam.to_dict())
        cache = self.__dict__.setdefault("_ray_cache", {})
        if key not in cache:
            if len(cache) >= 4:
                cache.pop(next(iter(cache)))
            origin, dirs = cam.pixel_rays()
            cache[key] = (origin, np.ascontiguousarray(dirs.reshape(-1, 3)))
        return cache[key]

    def _render(self, cam: PinholeCamera, lights: list[Light], obj, plat, background: np.ndarray,
                gain: float, shadows: bool) -> TruthImage:
        import open3d as o3d

        H, W = cam.height, cam.width
        origin, all_dirs = self._pixel_rays(cam)
        parts = {}
        if obj is not None:
            parts["object"] = (obj[0], self.mesh.faces)
        if plat is not None:
            parts["platform"] = (plat[0], self.platform.faces)
        rs, ids = mesh_scene(parts.values())
        geoms = {gid: what for gid, what in zip(ids, parts, strict=True) if gid is not None}
        linear = np.broadcast_to(background.astype(np.float32), (H * W, 3)).copy()
        labels = np.zeros(H * W, np.uint8)
        depth = np.full(H * W, np.inf, np.float32)
        if not geoms:
            return TruthImage(linear.reshape(H, W, 3), to_uint8(linear).reshape(H, W, 3),
                              labels.reshape(H, W), depth.reshape(H, W))

        # cast only the pixels inside the screen rectangles of the geometry's parts
        cover = np.zeros((H, W), bool)
        for verts, mesh in ((obj[0] if obj is not None else None, self.mesh),
                            (plat[0] if plat is not None else None, self.platform)):
            if verts is None:
                continue
            for a, b in mesh.part_ranges():
                uv, z = cam.project(verts[a:b])
                if np.any(z <= 1e-6):  # geometry behind or at the camera: cast everything
                    cover[:] = True
                    continue
                u0, v0 = np.floor(uv.min(axis=0)).astype(int) - 1
                u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + 2
                cover[max(v0, 0):min(v1, H), max(u0, 0):min(u1, W)] = True
        pix = np.flatnonzero(cover.ravel())
        dirs = all_dirs[pix]
        rays = np.empty((pix.size, 6), np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = dirs
        hit = rs.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy()
        gids = hit["geometry_ids"].numpy()
        prim = hit["primitive_ids"].numpy().astype(np.int64)
        bary = hit["primitive_uvs"].numpy().astype(np.float64)
        gnorm = hit["primitive_normals"].numpy().astype(np.float64)
        valid = np.isfinite(t)
        depth[pix[valid]] = t[valid]

        for gid, what in geoms.items():
            sel = np.flatnonzero(valid & (gids == gid))
            if sel.size == 0:
                continue
            f = prim[sel]
            w = np.stack([1.0 - bary[sel, 0] - bary[sel, 1], bary[sel, 0], bary[sel, 1]], -1)
            p = origin + t[sel, None].astype(np.float64) * dirs[sel]
            v = -dirs[sel]
            ng = gnorm[sel]
            if what == "object":
                faces = self.mesh.faces[f]
                n = normalize(np.einsum("nk,nkj->nj", w, obj[1][faces]))
                mats = self.mesh.face_material[f]
                flip = self.two_sided[mats] & (np.sum(n * v, -1) < 0)
                n[flip] *= -1
                ng = np.where((np.sum(ng * v, -1) < 0)[:, None], -ng, ng)
                # keep the shading normal facing the viewer (smooth normals at silhouettes)
                nv = np.sum(n * v, -1)
                bad = nv < 0.02
                n[bad] = normalize(n[bad] + (0.02 - nv[bad])[:, None] * v[bad])
                tan = obj[2][f]
                tan = tan - np.sum(tan * n, -1, keepdims=True) * n
                tn = np.linalg.norm(tan, axis=1)
                degenerate = tn < 1e-9
                if degenerate.any():  # any tangent will do where the uv mapping collapses
                    alt = np.where(np.abs(n[degenerate, 0:1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
                    tan[degenerate] = alt - np.sum(alt * n[degenerate], -1, keepdims=True) * n[degenerate]
                tan = normalize(tan)
                frame = np.stack([tan, np.cross(n, tan), n], axis=1)  # rows t, b, n
                uv = np.einsum("nk,nkj->nj", w, self.mesh.corner_uv[f])
                parts = []
                for m in np.unique(mats):
                    idx = np.flatnonzero(mats == m)
                    parts.append((idx, self.materials[int(m)].params(uv[idx])))
                params = _concat_params(parts, sel.size)
                v_loc = np.einsum("nij,nj->ni", frame, v)
                shade = lambda l_world, params=params, frame=frame, v_loc=v_loc: radiance_factor(  # noqa: E731
                    np.einsum("nij,nj->ni", frame, l_world), v_loc, params)
                labels[pix[sel]] = LABEL_OBJECT
            else:
                faces = self.platform.faces[f]
                n = normalize(np.einsum("nk,nkj->nj", w, plat[1][faces]))
                albedo = np.asarray(self.scene.platform.albedo, float)
                shade = lambda l_world, n=n, albedo=albedo: (  # noqa: E731
                    albedo[None, :] * np.clip(np.sum(n * l_world, -1), 0, None)[:, None])
                labels[pix[sel]] = LABEL_PLATFORM

            acc = np.zeros((sel.size, 3))
            for light in lights:
                if light.kind == "point":
                    to_l = light.vector[None, :] - p
                    dist = np.linalg.norm(to_l, axis=1)
                    l_world = to_l / dist[:, None]
                    ref = light.reference_mm
                    weight = {"inverse_square": (ref / dist) ** 2, "inverse": ref / dist,
                              "none": np.ones_like(dist)}[light.falloff]
                else:
                    l_world = np.broadcast_to(light.vector, p.shape)
                    to_l = l_world * 1e5
                    weight = np.ones(sel.size)
                contrib = shade(l_world)
                lit = np.any(contrib > 0, axis=1)
                vis = np.ones(sel.size)
                if shadows and lit.any():
                    li = np.flatnonzero(lit)
                    side = np.where((np.sum(ng[li] * l_world[li], -1) >= 0)[:, None], ng[li], -ng[li])
                    o = p[li] + _EPS_MM * side
                    srays = np.concatenate([o, to_l[li] - _EPS_MM * side], 1).astype(np.float32)
                    occ = rs.test_occlusions(o3d.core.Tensor(srays), tnear=0.0, tfar=1.0).numpy()
                    vis[li[occ.astype(bool)]] = 0.0
                acc += (weight * vis)[:, None] * light.rgb[None, :] * contrib
            linear[pix[sel]] = (255.0 * gain * acc).astype(np.float32)

        linear = linear.reshape(H, W, 3)
        return TruthImage(linear, to_uint8(linear), labels.reshape(H, W), depth.reshape(H, W),
                          {"camera": cam.to_dict()})


def _box_downsample(img: TruthImage, k: int) -> TruthImage:
    """The k×k means of a render made on a k-times finer grid."""
    H, W = img.labels.shape[0] // k, img.labels.shape[1] // k
    linear = img.linear.reshape(H, k, W, k, 3).mean(axis=(1, 3)).astype(np.float32)
    lab = img.labels.reshape(H, k, W, k).transpose(0, 2, 1, 3).reshape(H, W, k * k)
    counts = np.stack([(lab == v).sum(-1) for v in range(3)], -1)
    labels = np.argmax(counts, axis=-1).astype(np.uint8)  # ties: the lower label (backdrop first)
    depth = img.depth.reshape(H, k, W, k).min(axis=(1, 3))
    meta = dict(img.meta)
    return TruthImage(linear, to_uint8(linear), labels, depth, meta)


def _coincident_pairs(vertices: np.ndarray, tol_mm: float = 1e-5) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j), i ≠ j, of vertices at the same position (texture seams, part borders)."""
    key = np.round(np.asarray(vertices) / tol_mm).astype(np.int64)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    dup = np.flatnonzero(counts[inverse] > 1)
    if dup.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    order = dup[np.argsort(inverse[dup], kind="stable")]
    groups = np.split(order, np.flatnonzero(np.diff(inverse[order])) + 1)
    ii, jj = [], []
    for g in groups:
        for a in g:
            for b in g:
                if a != b:
                    ii.append(a)
                    jj.append(b)
    return np.asarray(ii, np.int64), np.asarray(jj, np.int64)


@functools.lru_cache(maxsize=8)
def _cached_renderer(key: str) -> TruthRenderer:
    return TruthRenderer(Scene.model_validate_json(key))


RENDERERS = ("raycast", "mitsuba")


def renderer_for(scene: Scene | str, renderer: str = "raycast") -> TruthRenderer:
    """A cached renderer for ``scene`` (meshes and textures are built once per scene): ``"raycast"``, this
    module's :class:`TruthRenderer`, or ``"mitsuba"``, :class:`lightdome.sim.mitsuba_truth.MitsubaRenderer`
    (same interface; needs Mitsuba 3)."""
    if renderer not in RENDERERS:
        raise ValueError(f"unknown renderer {renderer!r}: use one of {', '.join(RENDERERS)}")
    if renderer == "mitsuba":
        from lightdome.sim.mitsuba_truth import mitsuba_renderer_for

        return mitsuba_renderer_for(scene)
    s = load_scene(scene)
    return _cached_renderer(s.model_dump_json())


def new_renderer(scene: Scene | str, renderer: str = "raycast") -> TruthRenderer:
    """A fresh (uncached) renderer of kind ``renderer`` (see :func:`renderer_for`)."""
    if renderer not in RENDERERS:
        raise ValueError(f"unknown renderer {renderer!r}: use one of {', '.join(RENDERERS)}")
    if renderer == "mitsuba":
        from lightdome.sim.mitsuba_truth import MitsubaRenderer

        return MitsubaRenderer(scene)
    return TruthRenderer(scene)


def render_pose(scene: Scene | str, alpha: float, beta: float, gamma: float, lam: float,
                **kwargs) -> TruthImage:
    """Functional form of :meth:`TruthRenderer.render_pose` (renderer cached per scene)."""
    return renderer_for(scene).render_pose(alpha, beta, gamma, lam, **kwargs)


def render_request(scene: Scene | str, request: RenderRequest | dict) -> TruthImage:
    """Functional form of :meth:`TruthRenderer.render_request` (renderer cached per scene)."""
    return renderer_for(scene).render_request(request)
