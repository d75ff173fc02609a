"""The compiled per-pixel kernels (lightdome.render.kernels) against the numpy formulas they fuse.

Each kernel is fed what a real render feeds it (captured from engine.render on the synthetic stores,
deformed and not, patch and texel Phong, several lamps) and compared with a vectorised numpy
reference written from lightdome.core (ray_triangle_bary, bilinear_taps, phong_factors_from_cosines,
minimal_rotation, shepard_weights)."""

from __future__ import annotations

import numpy as np
import pytest

from lightdome.core import interp, reflectance, shading
from lightdome.core.conventions import normalize
from lightdome.core.reflectance import (
    half_vector_terms,
    phong_factors_from_cosines,
)
from lightdome.models.render_request import RenderRequest
from lightdome.render import engine, kernels
from lightdome.render.raster import decode_ids, encode_ids

LIGHTS = [{"position": [200, 250, 400], "intensity": 1.0},
          {"direction": [-0.5, 0.2, 1.0], "intensity": 0.7, "color": [1.0, 0.6, 0.3]}]
LIGHTS_INSIDE = [{"position": [0, 0, 5], "intensity": 1.0},
                 {"position": [0, 10, -20], "intensity": 0.5, "color": [0.4, 1.0, 0.8]}]
BEND = [{"op": "bend", "angle_deg": 50, "axis": [1, 0, 0]}, {"op": "twist", "angle_deg": 40, "axis": [0, 1, 0]}]


OUTSIDE = {"position": [60, 80, 380], "fov_deg": 22, "width": 80, "height": 80}
INSIDE = {"position": [0, 0, 0], "look_at": [0, 0, 30], "fov_deg": 60, "width": 48, "height": 48}  # back faces


def _req(deformation, falloff="inverse", camera=OUTSIDE, **options) -> RenderRequest:
    return RenderRequest.model_validate({
        "camera": camera,
        "lights": LIGHTS if camera is OUTSIDE else LIGHTS_INSIDE, "falloff": falloff, "deformation": deformation, "options": options})


def _captured(monkeypatch, name, data, req, rasterizer):
    """The arguments of kernels.<name> in one render of ``req``."""
    seen = {}
    real = getattr(kernels, name)

    def spy(*args):
        seen["args"] = args
        return real(*args)
    monkeypatch.setattr(kernels, name, spy)
    engine.render(data, req, rasterizer)
    monkeypatch.setattr(kernels, name, real)
    return seen["args"]


def test_visible_faces_decodes_the_id_buffer_top_row_first():
    rng = np.random.default_rng(3)
    H, W = 7, 11
    ids = rng.integers(-1, 300_000, (H, W))
    rgba = np.zeros((H, W, 4), np.uint8)
    enc = np.rint(encode_ids(300_001) * 255).astype(np.uint8)
    rgba[ids >= 0] = enc[ids[ids >= 0]]
    pix, face = kernels.visible_faces(rgba[::-1].copy())  # OpenGL: bottom row first
    np.testing.assert_array_equal(decode_ids(rgba), ids)
    np.testing.assert_array_equal(pix, np.flatnonzero(ids.ravel() >= 0))
    np.testing.assert_array_equal(face, ids.ravel()[pix])


@pytest.mark.parametrize("camera", [OUTSIDE, INSIDE], ids=["outside", "inside"])
@pytest.mark.parametrize("deformation", [[], BEND], ids=["rest", "deformed"])
def test_pixel_surface_matches_the_ray_triangle_reference(monkeypatch, cyl, rasterizer, deformation, camera):
    args = _captured(monkeypatch, "pixel_surface", cyl, _req(deformation, camera=camera), rasterizer)
    pix, face, W, cx, cy, fx, fy, R_wc, origin, verts, rest, faces, face_patch, G, o, patch_n, S, slack = args
    d, x_def, x_obj, fn, bary, ij, patch, flags = kernels.pixel_surface(*args)
    vv, uu = np.divmod(pix, W)
    d_ref = normalize(np.stack([(uu - cx) / fx, (vv - cy) / fy, np.ones(len(pix))], -1) @ R_wc)
    tri = verts[faces[face]]
    bary_ref, t = shading.ray_triangle_bary(origin, d_ref, tri[:, 0], tri[:, 1], tri[:, 2])
    x_obj_ref = np.einsum("nj,njk->nk", bary_ref, rest[faces[face]])
    p = face_patch[face]
    ij_ref = np.einsum("nij,nj->ni", G[p], x_obj_ref - o[p])
    fn_ref = normalize(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
    back_ref = (np.sum(fn_ref * d_ref, 1) > 0) & (np.sum(patch_n[p] * d_ref, 1) > 0)
    off_ref = np.any((ij_ref < -slack) | (ij_ref > S - 1 + slack), axis=1)
    assert not (flags & kernels.NOT_FINITE).any()
    np.testing.assert_allclose(d, d_ref, atol=1e-12)
    np.testing.assert_allclose(bary, bary_ref, atol=1e-9)
    np.testing.assert_allclose(x_def, origin + t[:, None] * d_ref, atol=1e-9)
    np.testing.assert_allclose(x_obj, x_obj_ref, atol=1e-9)
    np.testing.assert_allclose(fn, fn_ref, atol=1e-12)
    np.testing.assert_allclose(ij, ij_ref, atol=1e-9)
    np.testing.assert_array_equal(patch, p)
    np.testing.assert_array_equal((flags & kernels.BACK) != 0, back_ref)
    np.testing.assert_array_equal((flags & kernels.OFF_GRID) != 0, off_ref)
    if camera is INSIDE:
        assert back_ref.mean() > 0.5


def test_pixel_surface_flags_degenerate_faces():
    verts = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])  # a zero-area face
    args = (np.array([0]), np.array([0]), 1, 0.0, 0.0, 1.0, 1.0, np.eye(3), np.array([0.5, 0, -1.0]), verts, verts,
            np.array([[0, 1, 2]]), np.array([0]), np.zeros((1, 2, 3)), np.zeros((1, 3)), np.array([[0.0, 0, 1]]),
            4, 1.0)
    flags = kernels.pixel_surface(*args)[-1]
    assert flags[0] & kernels.NOT_FINITE


def _reference_shade(args) -> np.ndarray:
    """Vectorised numpy version of kernels.shade_pixels (same arguments), returning (N, 3)."""
    (out, pix, patch, code, ij, x_def, bary, face, flags, S, texel_ok, record, p_exp, diffuse, lobe, t_ref, use_mean,
     coef, fade,
     nl_patch, spec_patch, texel_phong, cof, rest_vn, def_vn, faces, deformed, cam, kind, lvec, lcol, falloff,
     lamp_distance, shadow) = args
    K = coef.shape[2]
    rows, cols, w = shading.bilinear_taps(ij, S)
    taps = rows * S + cols
    w = w * texel_ok[patch[:, None], taps]
    ws = w.sum(1, keepdims=True)
    w = np.where(ws > 0, w / np.where(ws > 0, ws, 1), 0.25)
    rec = np.einsum("nt,ntr->nr", w, record[patch[:, None], taps][..., :12 + 3 * K].astype(np.float64))
    kd, ks, tn, mean = rec[:, 0:3], rec[:, 3:6], rec[:, 6:9], rec[:, 9:12]
    E = rec[:, 12:].reshape(-1, K, 3)
    if texel_phong:
        if deformed:
            corners = faces[face]
            vn1 = np.einsum("nj,njk->nk", bary, rest_vn[corners])
            vn2 = np.einsum("nj,njk->nk", bary, def_vn[corners])
            tn = np.einsum("nij,nj->ni", cof[patch], tn)
            vn1 = np.einsum("nij,nj->ni", cof[patch], vn1)
            tn = np.einsum("nij,nj->ni", shading.minimal_rotation(vn1, vn2), normalize(tn))
        tn = normalize(tn)
        tn = np.where(((flags & kernels.BACK) != 0)[:, None], -tn, tn)
        v = normalize(cam[None] - x_def)
    total = np.zeros((len(pix), 3))
    for k in range(len(kind)):
        if kind[k] == kernels.POINT:
            seg = lvec[k][None] - x_def
            r = lamp_distance / np.linalg.norm(seg, axis=1)
            g = {0: np.ones_like(r), 1: r, 2: r * r}[falloff]
            l = normalize(seg)  # noqa: E741
        else:
            g = np.ones(len(pix))
            l = np.broadcast_to(lvec[k], x_def.shape)  # noqa: E741
        resid = np.einsum("nk,nkc->nc", coef[code, k], E) + (mean if use_mean else 0.0)
        if texel_phong:
            nv = np.sum(tn * v, 1)
            nl, rv = phong_factors_from_cosines(np.sum(tn * l, 1), nv, np.sum(l * v, 1))
            hv = half_vector_terms(l, v, tn, t_ref[code])
            cos = reflectance.Cosines(nl=nl, rv=rv, nv=nv, nh=hv[0], ht=hv[1], hb=hv[2])
            sp = np.zeros_like(nl)
            for li in range(len(reflectance.LOBES)):  # every lobe of the registry (core.reflectance)
                sp = np.where(lobe[patch] == li, reflectance.specular(li, p_exp[patch], cos), sp)
            for mi in range(1, len(reflectance.DIFFUSE_MODELS)):
                nl = np.where(diffuse[patch] == mi, reflectance.diffuse_term(mi, nl, nv), nl)
        else:
            nl, sp = nl_patch[code, k], spec_patch[code, k]
        val = nl[:, None] * kd + sp[:, None] * ks + fade[code, k][:, None] * resid
        total += (g * shadow[:, k] / 255.0)[:, None] * lcol[k][None] * val
    return total


@pytest.mark.parametrize("camera", [OUTSIDE, INSIDE], ids=["outside", "inside"])
@pytest.mark.parametrize("deformation", [[], BEND], ids=["rest", "deformed"])
@pytest.mark.parametrize("store", ["cyl", "cyl_texel", "cyl_texel_coupled"])
@pytest.mark.parametrize("falloff", ["inverse", "inverse_square", "none"])
def test_shade_pixels_matches_the_numpy_reference(monkeypatch, request, rasterizer, store, deformation, falloff,
                                                   camera):
    data = request.getfixturevalue(store)
    args = list(_captured(monkeypatch, "shade_pixels", data, _req(deformation, falloff, camera), rasterizer))
    args[0] = np.zeros_like(args[0])
    kernels.shade_pixels(*args)
    got = args[0][args[1]]
    ref = _reference_shade(args)
    assert np.abs(ref).max() > 0.05  # the scene is lit
    assert args[17].shape[2] > 0  # and the residual is part of it
    if store == "cyl_texel_coupled":  # every diffuse model and every lobe is among the shaded patches
        assert set(np.unique(args[13][args[2]])) == set(range(len(reflectance.DIFFUSE_MODELS)))
        lobes = set(np.unique(args[14][args[2]]).tolist())
        every = set(range(len(reflectance.LOBES)))
        assert lobes == every if camera is OUTSIDE else len(lobes) >= len(every) - 1  # inside: fewer patches
    np.testing.assert_allclose(got, ref, atol=2e-5, rtol=1e-4)


def test_shepard_coefficients_match_core_interp():
    rng = np.random.default_rng(7)
    P, M, K, L = 40, 24, 6, 3
    emb = rng.normal(size=(P, M, 4))
    valid = rng.random((P, M)) > 0.3
    valid[0] = False  # no sample at all: zero coefficients
    valid[1] = False
    valid[1, :3] = True  # fewer samples than the neighbourhood
    coeffs = rng.normal(size=(P, M, K)).astype(np.float32)
    vis = np.arange(P)[::-1].copy()
    q = rng.normal(size=(P, L, 4))
    q[5, 1] = emb[vis[5], np.flatnonzero(valid[vis[5]])[0]]  # a query exactly on a sample
    for k in (interp.DEFAULT_K, 3, M + 5):
        w = interp.shepard_weights(emb[vis], valid[vis], q, k)
        ref = interp.interpolate(coeffs[vis][:, :, :4], w)
        got = kernels.shepard_coefficients(emb, valid, coeffs, vis, q, k, 4, 1e-9)
        np.testing.assert_allclose(got, ref, atol=1e-9)
    np.testing.assert_allclose(got[5, 1], coeffs[vis[5], np.flatnonzero(valid[vis[5]])[0], :4], atol=1e-6)


def test_patch_phong_specular_factors_follow_the_lobe_of_each_patch(monkeypatch, rasterizer, cyl, cyl_lobes):
    """Patch Phong (the engine, not the kernel, computes the per-patch factors): a patch on an anisotropic
    or GGX lobe gets its core.reflectance formula of the half vector in its frame; Phong patches get max(r·v, 0)^p,
    the same as in a store without lobes."""
    req = _req([], "none")
    base = _captured(monkeypatch, "shade_pixels", cyl, req, rasterizer)
    args = _captured(monkeypatch, "shade_pixels", cyl_lobes, req, rasterizer)
    patch, code, spec, lobe = args[2], args[3], args[20], args[14]
    assert set(np.unique(lobe[patch])) == set(range(len(reflectance.LOBES)))
    cam = np.asarray(req.camera.position, float)
    for n in np.unique(code, return_index=True)[1]:  # one pixel per (patch, side)
        p, c = patch[n], code[n]
        if args[8][n] & kernels.BACK:
            continue
        F, x = cyl_lobes.frame[p], cyl_lobes.centre[p]
        for k, li in enumerate(req.lights):
            ldir = normalize(np.asarray(li.position, float) - x) if li.position is not None \
                else normalize(np.asarray(li.direction, float))
            l_loc, v_loc = F @ ldir, F @ normalize(cam - x)
            h = normalize(l_loc + v_loc)
            if lobe[p] == reflectance.index("phong"):
                assert spec[c, k] == pytest.approx(base[20][c, k], abs=1e-12)
            else:  # the lobe's own formula (core.reflectance) from the half vector in the patch frame
                cos = reflectance.Cosines(nl=l_loc[2], nv=v_loc[2], nh=h[2], ht=h[0], hb=h[1])
                want = reflectance.specular(int(lobe[p]), cyl_lobes.p_exp[p], cos)
                assert spec[c, k] == pytest.approx(float(want), rel=1e-9, abs=1e-12)
