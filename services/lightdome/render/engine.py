"""One render: deform, rasterise, look up texels, reconstruct the BTF per lamp, shadow, sum the lamps.

The steps (the paper's section 3; see docs/render.md):

1. Deform the stored mesh with :func:`lightdome.core.deform.deform_points` (the simulator deforms the true
   shape with the same code).
2. Rasterise the deformed mesh with pyrender (EGL) into a visibility buffer (face per pixel), intersect
   each pixel's ray with its face for the barycentric coordinates, and carry them back to the undeformed
   mesh: the undeformed surface point gives the patch and the continuous texel coordinate (i, j).
3. Recompute every patch frame on the deformed mesh, turn each lamp and the view into local directions
   at the patch centre, and interpolate the residual PCA coefficients between the captured directions
   (:mod:`lightdome.core.interp`). The patch texture for that lamp is
   ``kd·max(n·l,0) + ks·max(r·v,0)^p + mean + Σ c_k E_k`` (8-bit units), exactly the pipeline's formula.
4. Sample the texture bilinearly at (i, j), weight by ``d_i · u_l · colour`` (falloff ``inverse`` as in
   the paper, ``inverse_square`` or ``none``; 1 at the dome's lamp distance), multiply by a cast-shadow
   test (a ray from the deformed surface point to the lamp against the deformed mesh, Open3D's ray
   caster) and sum the lamps.

The result is a linear float image in which 1.0 is 255 in the captured 8-bit images.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from lightdome.core import interp, shading
from lightdome.core.btf import phong_factors_from_cosines
from lightdome.core.camera import PinholeCamera
from lightdome.core.conventions import normalize
from lightdome.core.deform import deform_points
from lightdome.models.render_request import RenderRequest

from .btfdata import BTFData, ray_scene
from .raster import Rasterizer

# How far outside its patch grid (in texels) a surface point may map before we look up the nearest texel
# instead (faces straddling a patch border).
GRID_SLACK = 1.0
# Residual textures fade out as the lamp reaches the patch's horizon (there is no captured data beyond).
HORIZON_FADE = 0.05


class RenderInputError(ValueError):
    """A request that is valid JSON but cannot be rendered for this object (→ 422)."""


@dataclass
class RenderResult:
    image: np.ndarray  # (H, W, 3) float32 linear, 1.0 = 255 in the captured images
    mask: np.ndarray  # (H, W) bool: object pixels
    timings: dict[str, float] = field(default_factory=dict)


@dataclass
class _Geometry:
    verts: np.ndarray  # deformed vertices (V, 3)
    frames: np.ndarray  # (P, 3, 3) deformed patch frames
    centres: np.ndarray  # (P, 3) deformed patch centres
    jac: np.ndarray | None = None  # (P, 3, 3) deformation Jacobian per patch (None: undeformed)


def _deformed_geometry(data: BTFData, ops: list[dict]) -> _Geometry:
    try:
        verts = deform_points(data.vertices, ops, *data.bbox)
    except (ValueError, KeyError, TypeError) as exc:
        raise RenderInputError(str(exc)) from exc
    if not ops:
        return _Geometry(data.vertices, data.frame, data.centre)
    if not np.all(np.isfinite(verts)):
        raise RenderInputError("the deformation produced non-finite vertex positions")
    pos2 = data.texel_points(verts)
    _, du2, dv2 = shading.fit_patch_grids(pos2, data.texel_ok)
    jac = shading.deformation_jacobian(data.grid_du, data.grid_dv, du2, dv2)
    frames = shading.deformed_frames(data.frame, jac)
    # the centre moves with the surface point it sits on, plus its (mapped) offset from it
    on_surface = data.centre_points(data.vertices)
    centres = data.centre_points(verts) + np.einsum("pij,pj->pi", jac, data.centre - on_surface)
    return _Geometry(verts, frames, centres, jac)


def _coefficient_weights(data: BTFData, scheme: str, vis: np.ndarray, query: np.ndarray) -> np.ndarray:
    """(Pv, L, M) interpolation weights for the visible patches ``vis``."""
    samples, valid = data.embedded[vis], data.valid[vis]
    if scheme == "nearest":
        return interp.nearest_weights(samples, valid, query)
    if scheme == "barycentric":
        cache = data.delaunay()
        return interp.barycentric_weights(samples, valid, query, [cache.get(int(p)) for p in vis])
    return interp.shepard_weights(samples, valid, query)


def _texel_normals(data: BTFData, geo: _Geometry, vis: np.ndarray, flipped: np.ndarray) -> np.ndarray:
    """Unit texel normals (Pv, S, S, 3) of the visible patches, for stores fitted with per-texel Phong
    (``attrs.phong_normals == "texel"``). Deformed: the stored normal turned by the patch's Jacobian, then
    by the smallest rotation taking the interpolated vertex normal of the rest mesh to the deformed one.
    ``flipped``: patches seen from behind (their normals turn round)."""
    n = data.texel_normal[vis]
    if geo.verts is not data.vertices:
        from lightdome.core.deform import vertex_normals

        # the patch's Jacobian (exact for rigid motions), then the change of curvature inside the patch
        cof = shading.normal_map(geo.jac[vis])  # (Pv, 3, 3)
        n = np.einsum("pij,pstj->psti", cof, n)
        vn1 = np.einsum("pij,pstj->psti", cof, data.texel_vn[vis])
        vn2 = data.texel_points_of(vertex_normals(geo.verts, data.faces), vis)
        n = np.einsum("pstij,pstj->psti", shading.minimal_rotation(vn1, vn2), n)
        n = normalize(n)  # the stored normals are unit already; deformed ones need it
    if flipped.any():
        n = np.where(flipped[:, None, None, None], -n, n)
    return n


def _pixel_phong(n: np.ndarray, x: np.ndarray, kd: np.ndarray, ks: np.ndarray, pe: np.ndarray, light,
                 cam_pos: np.ndarray) -> np.ndarray:
    """Phong (N, 3) at surface points ``x`` (N, 3) with unit normals ``n``, texture maps ``kd``, ``ks``
    (N, 3) and exponents ``pe`` (N,) already sampled at the pixels: the store's per-texel Phong
    (docs/stores.md), evaluated where the pixel's ray meets the surface."""
    v = normalize(cam_pos[None] - x)
    if light.position is not None:
        l = normalize(np.asarray(light.position, float)[None] - x)  # noqa: E741
    else:
        l = np.broadcast_to(normalize(np.asarray(light.direction, float)), x.shape)  # noqa: E741
    nl, rv = phong_factors_from_cosines(_dot(n, l), _dot(n, v), _dot(l, v))
    return nl[:, None] * kd + (rv ** pe)[:, None] * ks


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("...i,...i->...", a, b)


def _shadow_mask(scene, points: np.ndarray, normals: np.ndarray, lights, eps: float) -> np.ndarray:
    """(N, L) 1.0 where the lamp is visible from the surface point, 0.0 where something blocks it."""
    import open3d as o3d

    out = np.ones((len(points), len(lights)), np.float32)
    for k, light in enumerate(lights):
        if light.position is not None:
            seg = np.asarray(light.position, float)[None] - points
            side = np.sign(np.sum(seg * normals, axis=1, keepdims=True))
            origin = points + eps * np.where(side == 0, 1.0, side) * normals
            seg = np.asarray(light.position, float)[None] - origin
            rays = np.hstack([origin, seg]).astype(np.float32)
            hit = scene.test_occlusions(o3d.core.Tensor(rays), tnear=0.0, tfar=1.0).numpy()
        else:
            d = normalize(np.asarray(light.direction, float))[None]
            side = np.sign(normals @ d[0])[:, None]
            origin = points + eps * np.where(side == 0, 1.0, side) * normals
            rays = np.hstack([origin, np.broadcast_to(d, origin.shape)]).astype(np.float32)
            hit = scene.test_occlusions(o3d.core.Tensor(rays)).numpy()
        out[hit.astype(bool), k] = 0.0
    return out


def _nearest_texel(data: BTFData, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Patch and grid coordinate of the texel nearest each undeformed surface point (fallback path)."""
    tree = getattr(data, "_texel_tree", None)
    if tree is None:
        from scipy.spatial import cKDTree

        pos = data.texel_points(data.vertices)
        flat = np.flatnonzero(data.texel_ok.ravel())
        tree = (cKDTree(pos.reshape(-1, 3)[flat]), flat)
        data._texel_tree = tree
    kd, flat = tree
    _, idx = kd.query(x)
    t = flat[idx]
    S = data.patch_size
    p, rem = np.divmod(t, S * S)
    i, j = np.divmod(rem, S)
    return p, np.stack([i, j], axis=1).astype(float)


def render(data: BTFData, req: RenderRequest, rasterizer: Rasterizer) -> RenderResult:
    """Render ``req`` for the loaded store ``data``; raises :class:`RenderInputError` for bad input."""
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    ops = req.model_dump()["deformation"]
    geo = _deformed_geometry(data, ops)
    c = req.camera
    cam = PinholeCamera.look_at(c.position, c.look_at, c.up, c.width, c.height, fov_deg=c.fov_deg)
    H, W = c.height, c.width
    bg = np.asarray(req.background, np.float32)
    image = np.broadcast_to(bg, (H, W, 3)).copy()
    timings["deform"] = time.perf_counter() - t0

    z = cam.to_camera(geo.verts)[:, 2]
    if z.max() <= 1e-6:  # the object is behind the camera
        return RenderResult(image, np.zeros((H, W), bool), timings)
    zfar = float(z.max()) * 1.05 + 1.0
    znear = max(float(z.min()) * 0.95, zfar * 1e-4, 1e-3)
    t = time.perf_counter()
    rest_key = (data.url, id(data)) if geo.verts is data.vertices else None
    fid, _ = rasterizer.face_ids(geo.verts, data.faces, cam, znear, zfar, key=rest_key)
    timings["raster"] = time.perf_counter() - t
    mask = fid >= 0
    if not mask.any():
        return RenderResult(image, mask, timings)

    t = time.perf_counter()
    pix = np.flatnonzero(mask.ravel())
    f = fid.ravel()[pix]
    origin = cam.position
    vv, uu = np.divmod(pix, W)
    d = normalize(np.stack([(uu - cam.cx) / cam.fx, (vv - cam.cy) / cam.fy, np.ones(len(pix))], -1) @ cam.R_wc)
    if geo.verts is data.vertices:
        # undeformed: the hit point is the object point; intersect the face's plane (normals cached)
        fn2 = data.face_normals[f]
        v0 = data.vertices[data.faces[f, 0]]
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = np.sum((v0 - origin[None]) * fn2, axis=1) / np.sum(d * fn2, axis=1)
        x_def = origin[None] + tt[:, None] * d
        x_obj = x_def
    else:
        tri2 = geo.verts[data.faces[f]]  # (N, 3, 3) deformed corners
        bary, tt = shading.ray_triangle_bary(origin, d, tri2[:, 0], tri2[:, 1], tri2[:, 2])
        x_def = origin[None] + tt[:, None] * d
        x_obj = np.einsum("nj,njk->nk", bary, data.vertices[data.faces[f]])
        fn2 = normalize(np.cross(tri2[:, 1] - tri2[:, 0], tri2[:, 2] - tri2[:, 0]))
    finite = np.isfinite(x_obj.sum(axis=1) + x_def.sum(axis=1) + fn2.sum(axis=1))  # NaN/inf propagate
    if not finite.all():  # pixels on degenerate (zero-area) faces: leave them background
        pix, f, x_def, x_obj, fn2, d = (pix[finite], f[finite], x_def[finite], x_obj[finite], fn2[finite],
                                        d[finite])
        mask = mask.copy()
        mask.ravel()[np.flatnonzero(fid.ravel() >= 0)[~finite]] = False
        if not pix.size:
            return RenderResult(image, mask, timings)
    p = data.face_patch[f]
    ij = np.einsum("nij,nj->ni", data.grid_G[p], x_obj - data.grid_o[p])
    S = data.patch_size
    off = np.any((ij < -GRID_SLACK) | (ij > S - 1 + GRID_SLACK), axis=1)
    if off.any():
        p_alt, ij_alt = _nearest_texel(data, x_obj[off])
        p = p.copy()
        p[off], ij[off] = p_alt, ij_alt
    timings["lookup"] = time.perf_counter() - t

    # ---- per visible patch and lamp: the reconstructed texture -----------------------------------------
    t = time.perf_counter()
    # A pixel sees the back of its patch when both its face and the patch turn away from the camera (a
    # sheet seen from behind). The store only holds the front (backfacing samples are excluded), so the
    # back shows the front's data in the mirrored frame (t, -b, -n), as a two-sided material would.
    back = (_dot(fn2, d) > 0) & (_dot(geo.frames[p, 2], d) > 0)
    # the distinct (patch, side) codes and each pixel's index among them (np.unique without the sort)
    code = p * 2 + back
    seen = np.zeros(2 * len(geo.frames), bool)
    seen[code] = True
    keys = np.flatnonzero(seen)
    local = np.empty(len(seen), np.int64)
    local[keys] = np.arange(len(keys))
    p_local = local[code]
    vis = keys // 2  # the store patch of each (patch, side)
    frames = geo.frames[vis].copy()
    frames[keys % 2 == 1, 1:] *= -1.0
    centres = geo.centres[vis]
    lights = req.lights
    L = len(lights)
    ldirs = np.empty((len(vis), L, 3))
    for k, light in enumerate(lights):
        if light.position is not None:
            ldirs[:, k] = normalize(np.asarray(light.position, float)[None] - centres)
        else:
            ldirs[:, k] = normalize(np.asarray(light.direction, float))[None]
    vdir = normalize(cam.position[None] - centres)
    l_loc = np.einsum("pij,plj->pli", frames, ldirs)
    v_loc = np.einsum("pij,pj->pi", frames, vdir)
    v_loc_l = np.broadcast_to(v_loc[:, None], l_loc.shape)
    nl, rv = shading.phong_factors(l_loc, v_loc_l)  # (Pv, L)
    kd, ks = data.kd[vis], data.ks[vis]  # (Pv, S, S, 3)
    pe = data.p_exp[vis][:, None]
    spec = rv ** pe
    query = interp.embed_vectors(l_loc, v_loc_l)  # (Pv, L, 4)
    w = _coefficient_weights(data, req.options.interpolation, vis, query)  # (Pv, L, M)
    if data.texel_phong:
        # Phong per pixel below (each pixel's interpolated texel normal and its own directions); the
        # textures carry the residual alone
        tex = np.zeros((len(vis), L) + kd.shape[1:])
        texel_n = _texel_normals(data, geo, vis, keys % 2 == 1)
    else:
        tex = (nl[:, :, None, None, None] * kd[:, None] + spec[:, :, None, None, None] * ks[:, None])
    if not req.options.model_only:
        # the basis is stored padded to max_rank: multiply only up to the largest rank among these patches
        # (a copy of the padded basis of every visible patch was a third of the render's time)
        kmax = int(data.rank[vis].max()) if len(vis) else 0
        coef = interp.interpolate(data.coeffs[vis][:, :, :kmax], w)  # (Pv, L, kmax)
        Pv = len(vis)
        resid = np.matmul(coef, data.basis[vis, :kmax].reshape(Pv, kmax, -1)).reshape(tex.shape)
        if data.mean_nonzero:
            resid = resid + data.mean[vis][:, None]
        fade = np.clip(l_loc[..., 2] / HORIZON_FADE, 0.0, 1.0)
        tex = tex + fade[:, :, None, None, None] * resid
    timings["reconstruct"] = time.perf_counter() - t

    # ---- per pixel: bilinear texel lookup, falloff, shadows, lamp sum ---------------------------------
    t = time.perf_counter()
    rows, cols, wts = shading.bilinear_taps(ij, S)
    flat = (rows * S + cols)  # texel index within the patch, (N, 4)
    ok = data.texel_ok.reshape(-1)[p[:, None] * (S * S) + flat]
    wts = wts * ok
    wsum = wts.sum(axis=1, keepdims=True)
    wts = np.where(wsum > 0, wts / np.where(wsum > 0, wsum, 1.0), 0.25)
    gain = np.empty((len(pix), L))
    for k, light in enumerate(lights):
        if light.position is not None:
            dist = np.linalg.norm(np.asarray(light.position, float)[None] - x_def, axis=1)
            gain[:, k] = shading.falloff_weight(dist, data.lamp_distance, req.falloff) * light.intensity
        else:
            gain[:, k] = light.intensity
    if req.options.shadows:
        diag = float(np.linalg.norm(data.bbox[1] - data.bbox[0]))
        scene = data.rest_ray_scene() if geo.verts is data.vertices else ray_scene(geo.verts, data.faces)
        gain *= _shadow_mask(scene, x_def, fn2, lights, eps=1e-3 * diag)
    out = np.zeros((len(pix), 3))
    tap = p_local[:, None] * (S * S) + flat  # (N, 4): texels of the visible patches under each pixel
    if data.texel_phong:
        # one gather and one bilinear sum for everything a pixel takes from its texels: the residual of
        # every lamp, kd, ks and the normal (separate gathers cost twice as much)
        Pv = len(vis)
        per_texel = np.concatenate([tex.transpose(0, 2, 3, 1, 4).reshape(Pv, S, S, L * 3), kd, ks, texel_n],
                                   axis=-1).reshape(Pv * S * S, -1)
        sampled = np.einsum("nt,ntc->nc", wts, per_texel[tap])
        kd_px, ks_px = sampled[:, 3 * L:3 * L + 3], sampled[:, 3 * L + 3:3 * L + 6]
        n_px = normalize(sampled[:, 3 * L + 6:])
        pe_px = data.p_exp[p]
        for k, light in enumerate(lights):
            val = sampled[:, 3 * k:3 * k + 3] + _pixel_phong(n_px, x_def, kd_px, ks_px, pe_px, light, cam.position)
            out += val * (gain[:, k:k + 1] * np.asarray(light.color, float)[None]) / 255.0
    else:
        tex_flat = tex.reshape(-1, 3)  # (Pv·L·S·S, 3)
        for k, light in enumerate(lights):  # one lamp at a time keeps memory at (N, 4, 3)
            idx = (p_local[:, None] * L + k) * (S * S) + flat
            val = np.einsum("nt,ntc->nc", wts, tex_flat[idx])  # 8-bit units
            out += val * (gain[:, k:k + 1] * np.asarray(light.color, float)[None]) / 255.0
    if req.options.patch_borders:
        near = np.rint(ij)
        border = np.any((near <= 0) | (near >= S - 1), axis=1)
        out[border] = [1.0, 0.0, 0.0]
    image.reshape(-1, 3)[pix] = out
    image = image.astype(np.float32)
    sigma = req.options.pixel_filter_px
    if sigma > 0 and not req.options.patch_borders:
        # A pixel is the mean over its area, not a point sample at its centre (the simulator's truth is
        # rendered that way): the Gaussian pixel filter anti-aliases silhouettes and texture for about a
        # millisecond, where 2 × 2 supersampling cost 2.6× the render and did less (docs/render.md).
        import cv2

        image = cv2.GaussianBlur(image, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
    timings["shade"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    return RenderResult(image, mask, timings)
