"""The render's per-pixel loops, compiled with numba.

A 512² render of the can touches ~80,000 pixels, each with four texel taps, eight eigen-textures, Phong
and a lamp sum. In numpy every one of those steps is a full-size temporary array (the render was 95 ms,
70 of them here); fused into one pass per pixel it is a few milliseconds. The maths is the one described
in :mod:`lightdome.render.engine` and docs/render.md; the numpy building blocks it fuses live in
:mod:`lightdome.core.shading` and :mod:`lightdome.core.reflectance` (``phong_factors_from_cosines``, the lobes), and the tests
compare the two.

The kernels are single-threaded and release the GIL (``nogil``): the service's concurrent renders run
them in parallel threads, and no numba threading layer (whose default one is not thread-safe) is
involved. Compiled code is cached on disk (``cache=True``; ``NUMBA_CACHE_DIR`` moves the cache), so only
the first render after an install pays the compilation (a few seconds).

The reflectance models (:mod:`lightdome.core.reflectance`) are compiled in: their store indices and
constants are module-level globals taken from the registry, which numba freezes as compile-time
constants (no copied numbers). numba's disk cache does not notice a change of another module's value,
so :func:`_check_cache` compares what the cache was compiled with against the registry at import and
drops the stale cache (tests/render/test_reflectance.py evaluates every lobe both ways).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numba.core.dispatcher import Dispatcher

from lightdome.core import reflectance

# flag bits of :func:`pixel_surface`
NOT_FINITE = 1  # degenerate face: no hit point (the pixel stays background)
OFF_GRID = 2  # the point maps outside its patch grid by more than the slack: look up the nearest texel
BACK = 4  # the pixel sees the back of its patch (face and patch both turn away from the camera)

# light kinds and falloff codes of :func:`shade_pixels`
DISTANT, POINT = 0, 1
FALLOFF_CODES = {"none": 0, "inverse": 1, "inverse_square": 2}

# the reflectance models' store indices and constants (core.reflectance), compile-time constants here
DIFFUSE_LAMBERT = reflectance.diffuse_index("lambert")
DIFFUSE_COUPLED = reflectance.diffuse_index("coupled")
LOBE_PHONG = reflectance.index("phong")
LOBE_ANISO_T = reflectance.index("aniso_t")
LOBE_ANISO_B = reflectance.index("aniso_b")
LOBE_GGX = reflectance.index("ggx")
LOBE_GGX_SCHLICK = reflectance.index("ggx_schlick")
COUPLED_NORM = reflectance.COUPLED_NORM
ANISO_RATIO = reflectance.ANISO_RATIO
GGX_F0 = reflectance.GGX_F0
MODEL_CONSTANTS = (DIFFUSE_LAMBERT, DIFFUSE_COUPLED, LOBE_PHONG, LOBE_ANISO_T, LOBE_ANISO_B, LOBE_GGX,
                   LOBE_GGX_SCHLICK, COUPLED_NORM, ANISO_RATIO, GGX_F0)


@njit(cache=True, nogil=True)
def visible_faces(rgba):
    """Decode pyrender's visibility buffer (H, W, 4) uint8, bottom row first, face index k encoded as
    k + 1 in 24-bit RGB: the flat indices (top row first) of the object pixels and the face at each."""
    H, W = rgba.shape[0], rgba.shape[1]
    n = 0
    for r in range(H):
        for c in range(W):
            if rgba[r, c, 0] | rgba[r, c, 1] | rgba[r, c, 2]:
                n += 1
    pix = np.empty(n, np.int64)
    face = np.empty(n, np.int64)
    k = 0
    for row in range(H):
        r = H - 1 - row
        for c in range(W):
            code = (np.int64(rgba[r, c, 0]) << 16) | (np.int64(rgba[r, c, 1]) << 8) | np.int64(rgba[r, c, 2])
            if code:
                pix[k] = row * W + c
                face[k] = code - 1
                k += 1
    return pix, face


@njit(cache=True, nogil=True, error_model="numpy")
def _unit(a0, a1, a2):
    s = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    if s < 1e-12:
        s = 1e-12
    return a0 / s, a1 / s, a2 / s


@njit(cache=True, nogil=True)
def _cross(a0, a1, a2, b0, b1, b2):
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@njit(cache=True, nogil=True)
def _matvec(m, p, x0, x1, x2):
    """m[p] @ (x0, x1, x2) for a stack of 3×3 matrices m."""
    return (m[p, 0, 0] * x0 + m[p, 0, 1] * x1 + m[p, 0, 2] * x2,
            m[p, 1, 0] * x0 + m[p, 1, 1] * x1 + m[p, 1, 2] * x2,
            m[p, 2, 0] * x0 + m[p, 2, 1] * x1 + m[p, 2, 2] * x2)


@njit(cache=True, nogil=True)
def _corner_mix(w, n, per_vertex, a, b, c):
    """A per-vertex 3-vector interpolated with the barycentric weights w[n] over the corners a, b, c."""
    return (w[n, 0] * per_vertex[a, 0] + w[n, 1] * per_vertex[b, 0] + w[n, 2] * per_vertex[c, 0],
            w[n, 0] * per_vertex[a, 1] + w[n, 1] * per_vertex[b, 1] + w[n, 2] * per_vertex[c, 1],
            w[n, 0] * per_vertex[a, 2] + w[n, 1] * per_vertex[b, 2] + w[n, 2] * per_vertex[c, 2])


@njit(cache=True, nogil=True, error_model="numpy")
def pixel_surface(pix, face, width, cx, cy, fx, fy, R_wc, origin, verts, rest, faces, face_patch,
                  grid_G, grid_o, patch_n, S, slack):
    """Per object pixel: its ray, the hit point on its (deformed) face, the same point on the rest mesh,
    the face's unit normal, the barycentric coordinates, the store patch and the continuous texel
    coordinate (i, j) on the patch grid, and flag bits (NOT_FINITE, OFF_GRID, BACK).

    ``pix`` (N,) flat pixel indices, ``face`` (N,) the face under each; ``verts`` the deformed vertices,
    ``rest`` the stored ones (the same array when undeformed); ``patch_n`` (P, 3) deformed patch normals.
    """
    N = pix.shape[0]
    d_out = np.empty((N, 3))
    x_def = np.empty((N, 3))
    x_obj = np.empty((N, 3))
    fn = np.empty((N, 3))
    bary = np.empty((N, 3))
    ij = np.empty((N, 2))
    patch = np.empty(N, np.int64)
    flags = np.zeros(N, np.uint8)
    for n in range(N):
        v = pix[n] // width
        u = pix[n] - v * width
        cu = (u - cx) / fx
        cv = (v - cy) / fy
        d0 = cu * R_wc[0, 0] + cv * R_wc[1, 0] + R_wc[2, 0]
        d1 = cu * R_wc[0, 1] + cv * R_wc[1, 1] + R_wc[2, 1]
        d2 = cu * R_wc[0, 2] + cv * R_wc[1, 2] + R_wc[2, 2]
        dn = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        d0 /= dn
        d1 /= dn
        d2 /= dn
        d_out[n, 0], d_out[n, 1], d_out[n, 2] = d0, d1, d2
        f = face[n]
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        # Möller–Trumbore without the inside test (the rasteriser decided the face)
        e10, e11, e12 = verts[b, 0] - verts[a, 0], verts[b, 1] - verts[a, 1], verts[b, 2] - verts[a, 2]
        e20, e21, e22 = verts[c, 0] - verts[a, 0], verts[c, 1] - verts[a, 1], verts[c, 2] - verts[a, 2]
        p0, p1, p2 = _cross(d0, d1, d2, e20, e21, e22)
        det = e10 * p0 + e11 * p1 + e12 * p2
        t0, t1, t2 = origin[0] - verts[a, 0], origin[1] - verts[a, 1], origin[2] - verts[a, 2]
        q0, q1, q2 = _cross(t0, t1, t2, e10, e11, e12)
        n0, n1, n2 = _cross(e10, e11, e12, e20, e21, e22)
        nn = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        if abs(det) < 1e-20 or nn < 1e-300:
            flags[n] = NOT_FINITE
            patch[n] = 0
            continue
        bu = (t0 * p0 + t1 * p1 + t2 * p2) / det
        bv = (d0 * q0 + d1 * q1 + d2 * q2) / det
        tt = (e20 * q0 + e21 * q1 + e22 * q2) / det
        bw = 1.0 - bu - bv
        bary[n, 0], bary[n, 1], bary[n, 2] = bw, bu, bv
        fn[n, 0], fn[n, 1], fn[n, 2] = n0 / nn, n1 / nn, n2 / nn
        for k in range(3):
            x_def[n, k] = origin[k] + tt * d_out[n, k]
            x_obj[n, k] = bw * rest[a, k] + bu * rest[b, k] + bv * rest[c, k]
        if not (math.isfinite(tt) and math.isfinite(bu) and math.isfinite(bv)):
            flags[n] = NOT_FINITE
            patch[n] = 0
            continue
        p = face_patch[f]
        patch[n] = p
        o0, o1, o2 = x_obj[n, 0] - grid_o[p, 0], x_obj[n, 1] - grid_o[p, 1], x_obj[n, 2] - grid_o[p, 2]
        gi = grid_G[p, 0, 0] * o0 + grid_G[p, 0, 1] * o1 + grid_G[p, 0, 2] * o2
        gj = grid_G[p, 1, 0] * o0 + grid_G[p, 1, 1] * o1 + grid_G[p, 1, 2] * o2
        ij[n, 0], ij[n, 1] = gi, gj
        fl = 0
        if gi < -slack or gi > S - 1 + slack or gj < -slack or gj > S - 1 + slack:
            fl |= OFF_GRID
        if (fn[n, 0] * d0 + fn[n, 1] * d1 + fn[n, 2] * d2 > 0.0
                and patch_n[p, 0] * d0 + patch_n[p, 1] * d1 + patch_n[p, 2] * d2 > 0.0):
            fl |= BACK
        flags[n] = fl
    return d_out, x_def, x_obj, fn, bary, ij, patch, flags


@njit(cache=True, nogil=True, error_model="numpy")
def shadow_rays(x, normal, kind, lvec, eps):
    """(L, N, 6) float32 rays for Open3D's occlusion test: from each surface point, nudged ``eps`` off the
    surface on the lamp's side, towards the lamp (point lamps: the segment to it, tested up to t = 1)."""
    N, L = x.shape[0], kind.shape[0]
    rays = np.empty((L, N, 6), np.float32)
    for k in range(L):
        for n in range(N):
            if kind[k] == POINT:
                s0, s1, s2 = lvec[k, 0] - x[n, 0], lvec[k, 1] - x[n, 1], lvec[k, 2] - x[n, 2]
            else:
                s0, s1, s2 = lvec[k, 0], lvec[k, 1], lvec[k, 2]
            side = s0 * normal[n, 0] + s1 * normal[n, 1] + s2 * normal[n, 2]
            sg = -1.0 if side < 0.0 else 1.0
            for c in range(3):
                o = x[n, c] + eps * sg * normal[n, c]
                rays[k, n, c] = o
                rays[k, n, 3 + c] = (lvec[k, c] - o) if kind[k] == POINT else lvec[k, c]
    return rays


@njit(cache=True, nogil=True)
def _coupled(nl, nv):
    """core.reflectance.coupled_diffuse for one pair of cosines."""
    a = min(max(nl, 0.0), 1.0)
    b = min(max(nv, 0.0), 1.0)
    return (1.0 - (1.0 - 0.5 * a) ** 5) * (1.0 - (1.0 - 0.5 * b) ** 5) * COUPLED_NORM


@njit(cache=True, nogil=True)
def _aniso(h0, h1, h2, n0, n1, n2, t0, t1, t2, p, lobe):
    """core.reflectance.anisotropic_lobe for one (unnormalised) half vector, unit normal and tangent
    reference."""
    h0, h1, h2 = _unit(h0, h1, h2)
    hz = h0 * n0 + h1 * n1 + h2 * n2
    if hz <= 0.0:
        return 0.0
    tn = t0 * n0 + t1 * n1 + t2 * n2
    a0, a1, a2 = _unit(t0 - tn * n0, t1 - tn * n1, t2 - tn * n2)
    b0, b1, b2 = _cross(n0, n1, n2, a0, a1, a2)
    ht = h0 * a0 + h1 * a1 + h2 * a2
    hb = h0 * b0 + h1 * b1 + h2 * b2
    pt, pb = (ANISO_RATIO * p, p) if lobe == LOBE_ANISO_T else (p, ANISO_RATIO * p)
    tang = ht * ht + hb * hb
    e = (pt * ht * ht + pb * hb * hb) / tang if tang > 1e-12 else 0.5 * (pt + pb)
    return math.exp(e * math.log(hz))


@njit(cache=True, nogil=True)
def _ggx(nh, nl, nv, alpha, lobe):
    """core.reflectance.ggx_lobe for one n·h, n·l, n·v."""
    if nh <= 0.0 or nl <= 0.0 or nv <= 0.0:
        return 0.0
    a2 = alpha * alpha
    d = a2 / (nh * nh * (a2 - 1.0) + 1.0)
    g = (2.0 * nl / (nl + math.sqrt(a2 + (1.0 - a2) * nl * nl))) * (2.0 / (nv + math.sqrt(a2 + (1.0 - a2) * nv * nv)))
    s = d * d * g
    if lobe == LOBE_GGX_SCHLICK:
        lh = min(max((nl + nv) / (2.0 * nh), 0.0), 1.0)
        s *= 1.0 + (1.0 / GGX_F0 - 1.0) * (1.0 - lh) ** 5
    return s


@njit(cache=True, nogil=True)
def diffuse_shape(model, nl, nv):
    """The shape D of the diffuse model ``model`` (core.reflectance.DIFFUSE_MODELS) for max(n·l, 0) and n·v:
    the diffuse regressor is max(n·l, 0)·D. A new diffuse model adds its branch here."""
    if model == DIFFUSE_COUPLED:
        return _coupled(nl, nv)
    return 1.0


@njit(cache=True, nogil=True, error_model="numpy")
def specular_lobe(lobe, width, lx0, lx1, lx2, vx0, vx1, vx2, tn0, tn1, tn2, t0, t1, t2, nl, nv, rv):
    """S of the lobe ``lobe`` (core.reflectance.LOBES) of width ``width`` for unit lamp and view directions
    l, v, unit normal n, tangent reference t, max(n·l, 0), n·v and r·v (not clamped). A new lobe adds its
    branch here (and its function above)."""
    if lobe == LOBE_PHONG:
        return math.pow(rv, width) if rv > 0.0 else 0.0
    if lobe == LOBE_GGX or lobe == LOBE_GGX_SCHLICK:
        h0, h1, h2 = _unit(lx0 + vx0, lx1 + vx1, lx2 + vx2)
        return _ggx(h0 * tn0 + h1 * tn1 + h2 * tn2, nl, nv, width, lobe)
    if lobe == LOBE_ANISO_T or lobe == LOBE_ANISO_B:
        return _aniso(lx0 + vx0, lx1 + vx1, lx2 + vx2, tn0, tn1, tn2, t0, t1, t2, width, lobe)
    return 0.0


@njit(cache=True, nogil=True)
def _compiled_constants():
    """The model constants this module's cached machine code was compiled with (see _check_cache)."""
    return (DIFFUSE_LAMBERT, DIFFUSE_COUPLED, LOBE_PHONG, LOBE_ANISO_T, LOBE_ANISO_B, LOBE_GGX,
            LOBE_GGX_SCHLICK, COUPLED_NORM, ANISO_RATIO, GGX_F0)


@njit(cache=True, nogil=True, error_model="numpy")
def shade_pixels(out, pix, patch, code, ij, x_def, bary, face, flags, S, texel_ok, record, p_exp, diffuse, lobe,
                 t_ref, use_mean, coef, fade, nl_patch, spec_patch, texel_phong, cof, rest_vn, def_vn, faces,
                 deformed, cam, kind, lvec, lcol, falloff, lamp_distance, shadow):
    """The lamp sum of every object pixel, written into ``out`` (H·W, 3) float32 at ``pix``.

    Per pixel: four bilinear taps of the patch grid (renormalised over the texels on the surface) of the
    texel ``record`` (P, S², R) — kd, ks, normal, mean, E_0 … E_{K-1}, three channels each
    (:attr:`BTFData.texel_record`: one contiguous row per texel, so a tap is two cache lines instead of
    a dozen scattered ones) —, the residual ``mean + Σ_k c_k E_k`` (``coef`` (C, L, K) per (patch, side)
    ``code`` and lamp, faded by ``fade`` (C, L) at the horizon), plus Phong: per patch (``nl_patch``,
    ``spec_patch`` (C, L), the diffuse model included) or, for ``texel_phong`` stores, per pixel with
    the interpolated texel normal, the patch's ``diffuse`` model (P,) (:func:`diffuse_shape`) and its
    specular ``lobe`` (P,) (:func:`specular_lobe`; the anisotropic ones about ``t_ref`` (C, 3), the
    (deformed) patch frame's t)
    (deformed: turned by the patch's normal map ``cof`` and the smallest rotation from the rest to the
    deformed vertex normal), times falloff · intensity · colour (``lcol``) · ``shadow`` (N, L); 8-bit
    units in, 1.0 = 255 out.
    """
    N = pix.shape[0]
    K = coef.shape[2]
    L = kind.shape[0]
    R = 12 + 3 * K
    acc = np.zeros(R)
    taps = np.empty(4, np.int64)
    w = np.empty(4)
    for n in range(N):
        p = patch[n]
        c = code[n]
        x = min(max(ij[n, 0], 0.0), S - 1.0)
        y = min(max(ij[n, 1], 0.0), S - 1.0)
        i0 = min(int(math.floor(x)), S - 2) if S > 1 else 0
        j0 = min(int(math.floor(y)), S - 2) if S > 1 else 0
        gx, gy = x - i0, y - j0
        i1, j1 = min(i0 + 1, S - 1), min(j0 + 1, S - 1)
        taps[0], taps[1], taps[2], taps[3] = i0 * S + j0, i1 * S + j0, i0 * S + j1, i1 * S + j1
        w[0], w[1], w[2], w[3] = (1 - gx) * (1 - gy), gx * (1 - gy), (1 - gx) * gy, gx * gy
        ws = 0.0
        for t in range(4):
            if not texel_ok[p, taps[t]]:
                w[t] = 0.0
            ws += w[t]
        for t in range(4):
            w[t] = w[t] / ws if ws > 0.0 else 0.25
        # everything a pixel takes from its texels, in one weighted sum of their records
        for j in range(R):
            acc[j] = 0.0
        for t in range(4):
            wt = w[t]
            q = taps[t]
            for j in range(R):
                acc[j] += wt * record[p, q, j]
        kd0, kd1, kd2, ks0, ks1, ks2 = acc[0], acc[1], acc[2], acc[3], acc[4], acc[5]
        tn0, tn1, tn2 = acc[6], acc[7], acc[8]
        m0, m1, m2 = (acc[9], acc[10], acc[11]) if use_mean else (0.0, 0.0, 0.0)
        xd0, xd1, xd2 = x_def[n, 0], x_def[n, 1], x_def[n, 2]
        vx0 = vx1 = vx2 = nv = 0.0
        if texel_phong:
            if deformed:
                f = face[n]
                a, b, cc = faces[f, 0], faces[f, 1], faces[f, 2]
                r0, r1, r2 = _corner_mix(bary, n, rest_vn, a, b, cc)
                b0, b1, b2 = _unit(*_corner_mix(bary, n, def_vn, a, b, cc))
                # the patch's Jacobian (exact for rigid motions) on the texel and the vertex normal ...
                tn0, tn1, tn2 = _unit(*_matvec(cof, p, tn0, tn1, tn2))
                v0, v1, v2 = _unit(*_matvec(cof, p, r0, r1, r2))
                # ... then the smallest rotation v → b (the change of curvature inside the patch)
                k0, k1, k2 = _cross(v0, v1, v2, b0, b1, b2)
                cs = v0 * b0 + v1 * b1 + v2 * b2
                if 1.0 + cs > 1e-9:
                    kx0, kx1, kx2 = _cross(k0, k1, k2, tn0, tn1, tn2)
                    kk0, kk1, kk2 = _cross(k0, k1, k2, kx0, kx1, kx2)
                    s = 1.0 / (1.0 + cs)
                    tn0, tn1, tn2 = tn0 + kx0 + s * kk0, tn1 + kx1 + s * kk1, tn2 + kx2 + s * kk2
            tn0, tn1, tn2 = _unit(tn0, tn1, tn2)
            if flags[n] & BACK:
                tn0, tn1, tn2 = -tn0, -tn1, -tn2
            vx0, vx1, vx2 = _unit(cam[0] - xd0, cam[1] - xd1, cam[2] - xd2)
            nv = tn0 * vx0 + tn1 * vx1 + tn2 * vx2
        o0 = o1 = o2 = 0.0
        for l in range(L):  # noqa: E741
            if kind[l] == POINT:
                s0, s1, s2 = lvec[l, 0] - xd0, lvec[l, 1] - xd1, lvec[l, 2] - xd2
                dist = math.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
                r = lamp_distance / max(dist, 1e-9)
                g = 1.0 if falloff == 0 else (r if falloff == 1 else r * r)
                lx0, lx1, lx2 = _unit(s0, s1, s2)
            else:
                g = 1.0
                lx0, lx1, lx2 = lvec[l, 0], lvec[l, 1], lvec[l, 2]
            g *= shadow[n, l]
            if g == 0.0:
                continue
            fd = fade[c, l]
            r0 = r1 = r2 = 0.0
            for k in range(K):
                ck = coef[c, l, k]
                r0 += ck * acc[12 + 3 * k]
                r1 += ck * acc[13 + 3 * k]
                r2 += ck * acc[14 + 3 * k]
            r0 += m0
            r1 += m1
            r2 += m2
            if texel_phong:
                nl = tn0 * lx0 + tn1 * lx1 + tn2 * lx2
                rv = 2.0 * nl * nv - (lx0 * vx0 + lx1 * vx1 + lx2 * vx2)
                nl = max(nl, 0.0)
                sp = specular_lobe(lobe[p], p_exp[p], lx0, lx1, lx2, vx0, vx1, vx2, tn0, tn1, tn2, t_ref[c, 0],
                                   t_ref[c, 1], t_ref[c, 2], nl, nv, rv)
                if diffuse[p] != DIFFUSE_LAMBERT:
                    nl *= diffuse_shape(diffuse[p], nl, nv)
            else:
                nl = nl_patch[c, l]
                sp = spec_patch[c, l]
            g /= 255.0
            o0 += g * lcol[l, 0] * (nl * kd0 + sp * ks0 + fd * r0)
            o1 += g * lcol[l, 1] * (nl * kd1 + sp * ks1 + fd * r1)
            o2 += g * lcol[l, 2] * (nl * kd2 + sp * ks2 + fd * r2)
        q = pix[n]
        out[q, 0], out[q, 1], out[q, 2] = o0, o1, o2


@njit(cache=True, nogil=True, error_model="numpy")
def shepard_coefficients(embedded, valid, coeffs, vis, query, k, kmax, eps):
    """``core.interp.interpolate(coeffs[vis, :, :kmax], core.interp.shepard_weights(...))`` in one pass:
    (C, L, kmax) residual coefficients of the patches ``vis`` (C,) at the embedded queries (C, L, 4),
    from the embedded sample directions (P, M, 4), their ``valid`` flags (P, M) and the stored coefficients
    (P, M, K). The same continuous modified-Shepard weights (R = distance to the (k+1)-th nearest valid
    sample; with ≤ k valid samples twice the farthest plus one; a query on a sample takes it alone); the
    tests hold the two to 1e-9."""
    C, L = query.shape[0], query.shape[1]
    M = embedded.shape[1]
    kk = min(k, M)
    out = np.zeros((C, L, kmax))
    d = np.empty(M)
    best = np.empty(kk + 1)
    for ci in range(C):
        p = vis[ci]
        for li in range(L):
            n_valid = 0
            far = -1.0
            for j in range(kk + 1):
                best[j] = np.inf
            exact = False
            for m in range(M):
                if not valid[p, m]:
                    d[m] = np.inf
                    continue
                s = 0.0
                for a in range(4):
                    t = query[ci, li, a] - embedded[p, m, a]
                    s += t * t
                dm = math.sqrt(s)
                d[m] = dm
                n_valid += 1
                far = max(far, dm)
                if dm <= eps:
                    exact = True
                if dm < best[kk]:  # insert into the sorted list of the kk + 1 nearest
                    j = kk
                    while j > 0 and best[j - 1] > dm:
                        best[j] = best[j - 1]
                        j -= 1
                    best[j] = dm
            if n_valid == 0:
                continue
            R = best[kk] if kk < M else np.inf
            if not math.isfinite(R):
                R = 2.0 * max(far, 0.0) + 1.0
            wsum = 0.0
            for m in range(M):
                dm = d[m]
                if not math.isfinite(dm):
                    continue
                if exact:
                    w = 1.0 if dm <= eps else 0.0
                else:
                    w = max(R - dm, 0.0) / (R * max(dm, eps))
                    w = w * w
                if w == 0.0:
                    continue
                wsum += w
                for q in range(kmax):
                    out[ci, li, q] += w * coeffs[p, m, q]
            if wsum > 0.0:
                for q in range(kmax):
                    out[ci, li, q] /= wsum
    return out


def _check_cache() -> None:
    """Drop this module's disk cache if it was compiled with other model constants than the registry's
    (numba keys the cache on this file alone): the kernels then compile afresh, with today's."""
    if _compiled_constants() == MODEL_CONSTANTS:
        return
    for f in list(globals().values()):
        if isinstance(f, Dispatcher) and f is not _compiled_constants:
            f._cache.flush()  # nothing is loaded yet: each kernel compiles on its first call and saves anew
    _compiled_constants.recompile()  # flushes its own entry too


_check_cache()
