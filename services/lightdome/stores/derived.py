"""Arrays a packed BTF store may keep without chunks, derived on reading from the others (docs/stores.md,
"Storage"): what each derives from, how close a derivation must come for :meth:`BTFStore.pack` to drop an
array's chunks, and the derivations themselves (:meth:`BTFStore._a` reads them through :func:`derive`)."""

from __future__ import annotations

import numpy as np

from lightdome.core.conventions import normalize
from lightdome.stores.raycast import raycast_scene
from lightdome.stores.storage import FIX_SUFFIX

# arrays a packed store may keep without chunks, derived on reading from the others (docs/stores.md,
# "Storage"): the array's attribute ``derived`` says from what
DERIVED = {
    "patches/texel_face": "the mesh face closest to the texel's grid point (patches/uv_origin, uv_axes), -1 where "
                          "that closest point is farther than half the patch side |uv_axes[0]| from it; except "
                          "the texels listed in patches/texel_face_fix (flat texel index, face)",
    "patches/texel_bary": "closest point of the texel's grid point (patches/uv_origin, uv_axes) in its face "
                          "patches/texel_face (1/3 each where the face is -1)",
    "patches/texel_position": "sum_k texel_bary[k] * mesh/vertices[mesh/faces[texel_face]][k] (0 where the face "
                              "is -1)",
    "patches/texel_normal": "unit(sum_k texel_bary[k] * mesh/vertex_normals[mesh/faces[texel_face]][k]) (the "
                            "patch normal where the face is -1)",
    "mesh/vertex_normals": "lightdome.core.patches.smoothed_vertex_normals(mesh/vertices, mesh/faces, r): the "
                           "area-weighted face normals averaged over the radius r mm (the array's attribute "
                           "smoothing_mm) around each vertex",
    "samples/dirs": "local angles in patches/frame of the unit vectors from patches/centre to "
                    "samples/lamp_position[m] (θl, φl) and samples/camera_position[m] (θv, φv)",
    **{f"patches/{n}": f"lightdome.core.patches.patch_layout(mesh/vertices, mesh/faces, mesh/face_patch, "
                       f"patch_size)['{n}']: {what}" for n, what in (
        ("frame", "rows t, b, n: n the unit area-weighted sum of the patch's face normals, t the azimuthal "
                  "direction Y × n made orthogonal to n (+X within ~15° of the poles), b = n × t"),
        ("centre", "the area-weighted mean of the patch's face centroids"),
        ("uv_origin", "centre + (u_mid - side/2)·t + (v_mid - side/2)·b, the square grid's corner over the "
                      "extent of the patch's vertices in (t, b) about the centre, side its larger width"),
        ("uv_axes", "side·t and side·b"))},
    "patches/texel_inside": "mesh/face_patch[f] == p, f the texel's face patches/texel_face, or where that is -1 "
                            "the closest face to the texel's grid point",
}
LAYOUT_ARRAYS = ("patches/frame", "patches/centre", "patches/uv_origin", "patches/uv_axes")
# how close a derived array must come to the stored one for pack to drop its chunks: faces and barycentrics
# in mm on the surface (faces: between the texel's points on a derived and a stored face where they differ;
# barycentrics: between the points they give on the same face), positions mm, normals and directions degrees
DERIVE_TOLERANCE = {"patches/texel_face": 0.05, "patches/texel_bary": 1e-3, "patches/texel_position": 0.05,
                    "patches/texel_normal": 0.2, "samples/dirs": 0.05,
                    # the pipeline computes the layout by the same formula from the same vertices: alike to
                    # float32 rounding (frame components, mm), or kept; which texels are inside: all alike
                    "patches/frame": 1e-6, "patches/centre": 1e-4, "patches/uv_origin": 1e-4,
                    "patches/uv_axes": 1e-4, "patches/texel_inside": 0}


def grid_points(uv_origin: np.ndarray, uv_axes: np.ndarray, S: int) -> np.ndarray:
    """(P, S, S, 3) texel grid points: origin + (j+½)/S·axes[0] + (i+½)/S·axes[1]."""
    f = (np.arange(S) + 0.5) / S
    o, a = np.asarray(uv_origin, np.float64), np.asarray(uv_axes, np.float64)
    return (o[:, None, None] + f[None, None, :, None] * a[:, None, None, 0]
            + f[None, :, None, None] * a[:, None, None, 1])


def closest_barycentric(x: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(N, 3) barycentric coordinates of the closest point to x (N, 3) in the triangles tri (N, 3, 3)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    e0, e1, d = b - a, c - a, x - a
    d00, d01, d11 = np.sum(e0 * e0, 1), np.sum(e0 * e1, 1), np.sum(e1 * e1, 1)
    d20, d21 = np.sum(d * e0, 1), np.sum(d * e1, 1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) > 1e-30, den, 1e-30)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    out = np.stack([1 - v - w, v, w], 1)
    outside = (out < 0).any(1)
    if outside.any():  # the nearest point of the three edges
        xo, ao, bo, co = x[outside], a[outside], b[outside], c[outside]
        best_d = np.full(len(xo), np.inf)
        best = np.zeros((len(xo), 3))
        for (p, q, i, j) in ((ao, bo, 0, 1), (bo, co, 1, 2), (co, ao, 2, 0)):
            e = q - p
            t = np.clip(np.sum((xo - p) * e, 1) / np.maximum(np.sum(e * e, 1), 1e-30), 0, 1)
            dist = np.sum((p + t[:, None] * e - xo) ** 2, 1)
            take = dist < best_d
            bc = np.zeros((len(xo), 3))
            bc[:, i], bc[:, j] = 1 - t, t
            best[take], best_d[take] = bc[take], dist[take]
        out[outside] = best
    return out


def derive(store, name: str) -> np.ndarray:
    """The :data:`DERIVED` array ``name`` of ``store`` (a :class:`~lightdome.stores.btf.BTFStore`) computed
    from the arrays it derives from, read through ``store._a`` (float32; ``patches/texel_face`` int32)."""
    if name == "mesh/vertex_normals":
        from lightdome.core.patches import smoothed_vertex_normals

        radius = float(store.group[name].attrs["smoothing_mm"])
        return smoothed_vertex_normals(np.asarray(store._a("mesh/vertices"), np.float64),
                                       np.asarray(store._a("mesh/faces")), radius).astype(np.float32)
    if name in LAYOUT_ARRAYS:
        return _layout(store)[name.split("/")[1]].astype(np.float32)
    if name == "patches/texel_inside":
        face = np.asarray(store._a("patches/texel_face"), np.int64)
        face = np.where(face >= 0, face, _closest_faces(store)[0].reshape(face.shape))
        owner = np.arange(face.shape[0])[:, None, None]
        return np.asarray(store._a("mesh/face_patch"), np.int64)[face] == owner
    if name == "samples/dirs":
        from lightdome.core.conventions import local_angles

        frame = np.asarray(store._a("patches/frame"), np.float64)[:, None]  # (P, 1, 3, 3)
        centre = np.asarray(store._a("patches/centre"), np.float64)[:, None]
        lamp = np.asarray(store._a("samples/lamp_position"), np.float64).reshape(1, -1, 3)
        cam = np.asarray(store._a("samples/camera_position"), np.float64).reshape(1, -1, 3)
        out = np.stack([*local_angles(frame, lamp - centre), *local_angles(frame, cam - centre)], -1)
    elif name == "patches/texel_face":
        S = store.patch_size
        prim, far = _closest_faces(store)
        face = np.where(far, -1, prim).astype(np.int32)
        fix = name + FIX_SUFFIX
        if fix in store.group and store.group[fix].shape[0]:  # the texels pack found derived wrongly
            at, value = np.asarray(store.group[fix][...], np.int64).T
            face[at] = value
        return face.reshape(-1, S, S)
    else:
        face = np.asarray(store._a("patches/texel_face"), np.int64)
        ok = face >= 0
        P, S = face.shape[:2]
        verts = np.asarray(store._a("mesh/vertices"), np.float64)
        faces = np.asarray(store._a("mesh/faces"), np.int64)
        bary = (np.asarray(store._a("patches/texel_bary"), np.float64) if name != "patches/texel_bary"
                else None)
        if bary is None:
            grid = grid_points(store._a("patches/uv_origin"), store._a("patches/uv_axes"), S)
            bary = np.full((P, S, S, 3), 1 / 3)
            bary[ok] = closest_barycentric(grid[ok], verts[faces[face[ok]]])
            out = bary
        elif name == "patches/texel_position":
            out = np.zeros((P, S, S, 3))
            out[ok] = np.einsum("nk,nkj->nj", bary[ok], verts[faces[face[ok]]])
        else:  # texel_normal
            vn = np.asarray(store._a("mesh/vertex_normals"), np.float64)
            out = np.broadcast_to(np.asarray(store._a("patches/frame"), np.float64)[:, None, None, 2],
                                  (P, S, S, 3)).copy()
            out[ok] = normalize(np.einsum("nk,nkj->nj", bary[ok], vn[faces[face[ok]]]))
    return out.astype(np.float32)


def _layout(store) -> dict[str, np.ndarray]:
    """The patch layout of ``store``'s mesh and face patches (cached with the derived arrays)."""
    cache = store.__dict__.setdefault("_derived_cache", {})
    if "_layout" not in cache:
        from lightdome.core.patches import patch_layout

        cache["_layout"] = patch_layout(np.asarray(store._a("mesh/vertices"), np.float64),
                                        np.asarray(store._a("mesh/faces"), np.int64),
                                        np.asarray(store._a("mesh/face_patch"), np.int64), store.patch_size)
    return cache["_layout"]


def _closest_faces(store) -> tuple[np.ndarray, np.ndarray]:
    """(prim, far), flat over the texels: the mesh face closest to each texel's grid point (Open3D), and
    whether that point is farther than half the patch side from it (cached with the derived arrays)."""
    cache = store.__dict__.setdefault("_derived_cache", {})
    if "_closest" not in cache:
        import open3d as o3d

        axes = np.asarray(store._a("patches/uv_axes"), np.float64)
        S = store.patch_size
        grid = grid_points(store._a("patches/uv_origin"), axes, S).reshape(-1, 3).astype(np.float32)
        scene = raycast_scene(store._a("mesh/vertices"), store._a("mesh/faces"))
        ans = scene.compute_closest_points(o3d.core.Tensor(grid))
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        side = np.repeat(np.linalg.norm(axes[:, 0], axis=1), S * S)
        far = np.linalg.norm(ans["points"].numpy().astype(np.float64) - grid, axis=1) > 0.5 * side
        cache["_closest"] = (prim, far)
    return cache["_closest"]
