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

from lightdome.core import interp, reflectance, shading
from lightdome.core.camera import PinholeCamera
from lightdome.core.conventions import dot, normalize
from lightdome.core.deform import deform_points
from lightdome.models.render_request import RenderRequest
from lightdome.stores.raycast import raycast_scene

from . import kernels
from .btfdata import BTFData
from .raster import Rasterizer

# How far outside its patch grid (in texels) a surface point may map before we look up the nearest texel
# instead (faces straddling a patch border).
GRID_SLACK = 1.0
# Residual textures fade out as the lamp reaches the patch's horizon (there is no captured data beyond).
HORIZON_FADE = 0.05
LAMBERT, PHONG = reflectance.diffuse_index("lambert"), reflectance.index("phong")  # the plain models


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


# The default pixel filter: at least this many pixels (a pixel is a mean over its area; 0.6 anti-aliases
# about as well as 2 × 2 supersampling, docs/render.md) ...
PIXEL_FILTER_MIN_PX = 0.6
# ... and at least this many of the store's texels, measured at the object's distance: closer up, a render
# shows the store's noise rather than detail (the scan's facet-scale normal noise and the capture noise
# that the residual carries). On the simulated can it gains 0.2 dB at 256² and 0.5 dB at 512², nothing
# at 128² (docs/render.md).
PIXEL_FILTER_TEXELS = 2.0
# ... but at most this many pixels: the filter also softens the silhouette, which is as sharp as the mesh
# whatever the texture's resolution (a coarse store's two texels can be many pixels wide)
PIXEL_FILTER_MAX_PX = 2.0


def auto_pixel_filter(data: BTFData, geo: _Geometry, cam: PinholeCamera) -> float:
    """The default σ (pixels) of the pixel filter for this store and view."""
    depth = float(np.linalg.norm(geo.centres.mean(axis=0) - cam.position))
    mm_per_px = depth / max(cam.fy, 1e-9)
    texels = PIXEL_FILTER_TEXELS * data.texel_pitch_mm / max(mm_per_px, 1e-9)
    return float(np.clip(texels, PIXEL_FILTER_MIN_PX, max(PIXEL_FILTER_MAX_PX, PIXEL_FILTER_MIN_PX)))


def _deformed_geometry(data: BTFData, ops: list[dict]) -> _Geometry:
    try:
        verts = deform_points(data.vertices, ops, *data.bbox)
    except (ValueError, KeyError, TypeError) as exc:
        raise RenderInputError(str(exc)) from exc
    if not ops:
        return _Geometry(data.vertices, data.frame, data.centre)
    if not np.all(np.isfinite(verts)):
        raise RenderInputError("the deformation produced non-finite vertex positions")
    _, du2, dv2 = data.grid_fits(verts)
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


def _shadow_mask(scene, rays: np.ndarray, kind: np.ndarray) -> np.ndarray:
    """(N, L) 1.0 where the lamp is visible from the surface point, 0.0 where something blocks it; ``rays``
    (L, N, 6) from :func:`kernels.shadow_rays` (point lamps: the segment to the lamp, t ≤ 1)."""
    import open3d as o3d

    out = np.ones((rays.shape[1], len(kind)))
    for k in range(len(kind)):
        far = {"tfar": 1.0} if kind[k] == kernels.POINT else {}
        hit = scene.test_occlusions(o3d.core.Tensor(rays[k]), tnear=0.0, **far).numpy()
        out[hit.astype(bool), k] = 0.0
    return out


def _nearest_texel(data: BTFData, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Patch and grid coordinate of the texel nearest each undeformed surface point (fallback path)."""
    tree = getattr(data, "_texel_tree", None)
    if tree is None:
        from scipy.spatial import cKDTree

        flat = np.flatnonzero(data.texel_ok.ravel())
        # unbalanced: texel centres lie on regular grids, where it answers several times faster
        tree = (cKDTree(data.rest_texel_points.reshape(-1, 3)[flat], balanced_tree=False, compact_nodes=False),
                flat)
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
    image = np.empty((H, W, 3), np.float32)
    image[:] = bg
    timings["deform"] = time.perf_counter() - t0

    z = cam.to_camera(geo.verts)[:, 2]
    if z.max() <= 1e-6:  # the object is behind the camera
        return RenderResult(image, np.zeros((H, W), bool), timings)
    zfar = float(z.max()) * 1.05 + 1.0
    znear = max(float(z.min()) * 0.95, zfar * 1e-4, 1e-3)
    t = time.perf_counter()
    rest_key = (data.url, id(data)) if geo.verts is data.vertices else None
    pix, f = rasterizer.visible_faces(geo.verts, data.faces, cam, znear, zfar, key=rest_key)
    timings["raster"] = time.perf_counter() - t
    mask = np.zeros((H, W), bool)
    mask.ravel()[pix] = True
    if not pix.size:
        return RenderResult(image, mask, timings)

    t = time.perf_counter()
    S = data.patch_size
    deformed = geo.verts is not data.vertices
    d, x_def, x_obj, fn2, bary, ij, p, flags = kernels.pixel_surface(
        pix, f, W, cam.cx, cam.cy, cam.fx, cam.fy, np.ascontiguousarray(cam.R_wc, float),
        np.asarray(cam.position, float), geo.verts, data.vertices, data.faces, data.face_patch, data.grid_G,
        data.grid_o, np.ascontiguousarray(geo.frames[:, 2]), S, GRID_SLACK)
    bad = (flags & kernels.NOT_FINITE) != 0
    if bad.any():  # pixels on degenerate (zero-area) faces: leave them background
        keep = ~bad
        mask = mask.copy()
        mask.ravel()[pix[bad]] = False
        pix, f, d, x_def, x_obj, fn2, bary, ij, p, flags = (a[keep] for a in (pix, f, d, x_def, x_obj, fn2, bary,
                                                                               ij, p, flags))
        if not pix.size:
            return RenderResult(image, mask, timings)
    # A pixel sees the back of its patch when both its face and the patch turn away from the camera (a
    # sheet seen from behind). The store only holds the front (backfacing samples are excluded), so the
    # back shows the front's data in the mirrored frame (t, -b, -n), as a two-sided material would.
    off = (flags & kernels.OFF_GRID) != 0
    if off.any():  # faces straddling a patch border: the nearest texel's patch instead, and its side
        p_alt, ij_alt = _nearest_texel(data, x_obj[off])
        p[off], ij[off] = p_alt, ij_alt
        back_alt = (dot(fn2[off], d[off]) > 0) & (dot(geo.frames[p_alt, 2], d[off]) > 0)
        flags[off] = (flags[off] & ~np.uint8(kernels.BACK)) | np.where(back_alt, kernels.BACK, 0).astype(np.uint8)
    back = (flags & kernels.BACK) != 0
    timings["lookup"] = time.perf_counter() - t

    # ---- per visible patch and lamp: directions, Phong factors, interpolated coefficients --------------
    t = time.perf_counter()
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
    models = data.diffuse[vis]
    # per-patch Phong: each diffuse model's shape at the patch centre (core.reflectance)
    for mi in set(models.tolist()) - {LAMBERT}:
        nl = np.where((models == mi)[:, None], reflectance.diffuse_term(mi, nl, v_loc_l[..., 2]), nl)
    spec = rv ** data.p_exp[vis][:, None]
    lobes = data.lobe[vis]
    if (lobes != PHONG).any():  # per-patch Phong: the other lobes (anisotropic, GGX) in the patch frame
        h = normalize(l_loc + v_loc_l)
        for li in set(lobes.tolist()) - {PHONG}:
            sel = lobes == li
            cos = reflectance.Cosines(nl=l_loc[sel, :, 2], rv=rv[sel], nv=v_loc_l[sel, :, 2], nh=h[sel, :, 2],
                                      ht=h[sel, :, 0], hb=h[sel, :, 1])
            spec[sel] = reflectance.specular(li, data.p_exp[vis][sel][:, None], cos)
    if req.options.model_only:
        coef = np.zeros((len(vis), L, 0))
    else:
        query = interp.embed_vectors(l_loc, v_loc_l)  # (Pv, L, 4)
        # the basis is stored padded to max_rank: use only up to the largest rank among these patches
        kmax = int(data.rank[vis].max()) if len(vis) else 0
        if req.options.interpolation == "shepard":  # the default, compiled (weights and sum in one pass)
            coef = kernels.shepard_coefficients(data.embedded, data.valid, data.coeffs, vis,
                                                np.ascontiguousarray(query), interp.DEFAULT_K, kmax, 1e-9)
        else:
            w = _coefficient_weights(data, req.options.interpolation, vis, query)  # (Pv, L, M)
            coef = interp.interpolate(data.coeffs[vis][:, :, :kmax], w)  # (Pv, L, kmax)
    fade = np.clip(l_loc[..., 2] / HORIZON_FADE, 0.0, 1.0)
    timings["reconstruct"] = time.perf_counter() - t

    # ---- per pixel: texel taps, residual, Phong, falloff, shadows, lamp sum (one compiled pass) --------
    t = time.perf_counter()
    kind = np.array([kernels.POINT if li.position is not None else kernels.DISTANT for li in lights], np.int64)
    lvec = np.array([li.position if li.position is not None else normalize(np.asarray(li.direction, float))
                     for li in lights], float).reshape(L, 3)
    lcol = np.array([np.asarray(li.color, float) * li.intensity for li in lights], float).reshape(L, 3)
    shadow = np.ones((len(pix), L))
    if req.options.shadows:
        diag = float(np.linalg.norm(data.bbox[1] - data.bbox[0]))
        scene = data.rest_ray_scene() if not deformed else raycast_scene(geo.verts, data.faces)
        shadow = _shadow_mask(scene, kernels.shadow_rays(x_def, fn2, kind, lvec, 1e-3 * diag), kind)
    if data.texel_phong and deformed:
        from lightdome.core.deform import vertex_normals

        cof = np.ascontiguousarray(shading.normal_map(geo.jac))
        def_vn = vertex_normals(geo.verts, data.faces)
    else:
        cof, def_vn = np.zeros((1, 3, 3)), np.zeros((1, 3))
    P, SS = data.n_patches, S * S
    flat_image = image.reshape(-1, 3)
    kernels.shade_pixels(
        flat_image, pix, p, p_local, ij, x_def, bary, f, flags,
        S, data.texel_ok.reshape(P, SS), data.texel_record, data.p_exp, data.diffuse, data.lobe,
        np.ascontiguousarray(frames[:, 0]),
        data.mean_nonzero and not req.options.model_only,
        np.ascontiguousarray(coef, np.float64), np.ascontiguousarray(fade), np.ascontiguousarray(nl),
        np.ascontiguousarray(spec), data.texel_phong, cof, data.vertex_normal, def_vn, data.faces, deformed,
        np.asarray(cam.position, float), kind, lvec, lcol, kernels.FALLOFF_CODES[req.falloff],
        data.lamp_distance, shadow)
    if req.options.patch_borders:
        near = np.rint(ij)
        border = np.any((near <= 0) | (near >= S - 1), axis=1)
        flat_image[pix[border]] = [1.0, 0.0, 0.0]
    sigma = req.options.pixel_filter_px
    if sigma is None:
        sigma = auto_pixel_filter(data, geo, cam)
    if sigma > 0 and not req.options.patch_borders:
        # A pixel is the mean over its area, not a point sample at its centre (the simulator's truth is
        # rendered that way): the Gaussian pixel filter anti-aliases silhouettes and texture for about a
        # millisecond, where 2 × 2 supersampling cost 2.6× the render and did less (docs/render.md).
        import cv2

        image = cv2.GaussianBlur(image, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
    timings["shade"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    return RenderResult(image, mask, timings)
