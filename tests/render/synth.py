"""A tiny synthetic BTF store (docs/stores.md layout) for the render tests: a textured cylinder.

Patches tile the cylinder's side in azimuth × height, each S×S texels on the true surface; the Phong maps
are a stripe pattern, the residual is a rank-2 eigen-texture basis whose coefficients are smooth
functions of the sample directions (so interpolation has something to get right). Samples are the local
directions of a dome capture: α every 30° at λ = 0° and 45°, camera at +Z.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lightdome.core.conventions import lamp_direction, object_rotation, patch_frame
from lightdome.core.reflectance import LOBES, family
from lightdome.core.shading import local_to_angles
from lightdome.sim.synthetic import can_mesh
from lightdome.stores.btf import BTFStore

RADIUS, HEIGHT = 30.0, 80.0
LAMP_DISTANCE = 500.0
CAMERA_DISTANCE = 400.0


def cylinder_mesh(n_lon: int = 48, n_h: int = 8):
    return can_mesh(radius=RADIUS, height=HEIGHT, n_lon=n_lon, n_h=n_h)


def capture_poses():
    return [(a, 0.0, 0.0, lam) for lam in (0.0, 45.0) for a in range(0, 360, 30)]


def write_store(path: str | Path, *, n_az: int = 12, n_h: int = 4, S: int = 8,
                phong_normals: str = "patch", diffuse: str = "lambert", lobes: str = "phong") -> str:
    import open3d as o3d

    verts, faces = cylinder_mesh()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    P = n_az * n_h
    # texel centres on the true cylinder
    az = (np.arange(n_az)[:, None, None, None] + (np.arange(S)[None, None, :, None] + 0.5) / S) * 2 * np.pi / n_az
    y = (np.arange(n_h)[None, :, None, None] + (np.arange(S)[None, None, None, :] + 0.5) / S) * HEIGHT / n_h \
        - HEIGHT / 2
    az, y = np.broadcast_arrays(az, y)  # (n_az, n_h, S, S): i along azimuth, j along height
    pos = np.stack([RADIUS * np.sin(az), y, RADIUS * np.cos(az)], -1).reshape(P, S, S, 3)
    normal = np.stack([np.sin(az), np.zeros_like(az), np.cos(az)], -1).reshape(P, S, S, 3)
    cp = scene.compute_closest_points(o3d.core.Tensor(pos.reshape(-1, 3).astype(np.float32)))
    fid = cp["primitive_ids"].numpy().astype(np.int32)
    uv = cp["primitive_uvs"].numpy()
    bary = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], 1)
    on = cp["points"].numpy()
    centre = on.reshape(P, S * S, 3).mean(1)
    cn = normal.reshape(P, S * S, 3).mean(1)
    tangent_u = np.stack([np.cos(az), np.zeros_like(az), -np.sin(az)], -1).reshape(P, S * S, 3).mean(1)
    frame = patch_frame(cn, tangent_u)
    # material: stripes in kd, shiny bands in ks
    a_flat, y_flat = az.reshape(P, S, S), y.reshape(P, S, S)
    stripe = (np.sin(a_flat * 6) > 0).astype(float)
    band = (np.sin(y_flat * 0.15) > 0).astype(float)
    kd = np.stack([60 + 100 * stripe, 50 + 60 * band, 120 - 50 * stripe], -1).astype(np.float32)
    ks = np.repeat((30 + 40 * band)[..., None], 3, -1).astype(np.float32)
    pexp = np.full(P, 16.0, np.float32)
    # samples
    poses = capture_poses()
    M = len(poses)
    dirs = np.zeros((P, M, 4), np.float32)
    valid = np.zeros((P, M), bool)
    for m, (a, b, g, lam) in enumerate(poses):
        R = object_rotation(a, b, g)
        cam = R.T @ np.array([0, 0, CAMERA_DISTANCE])
        lamp = R.T @ (LAMP_DISTANCE * lamp_direction(lam))
        v = (cam - centre) / np.linalg.norm(cam - centre, axis=1, keepdims=True)
        lt = (lamp - centre) / np.linalg.norm(lamp - centre, axis=1, keepdims=True)
        vl = np.einsum("pij,pj->pi", frame, v)
        ll = np.einsum("pij,pj->pi", frame, lt)
        dirs[:, m, :2] = local_to_angles(ll)
        dirs[:, m, 2:] = local_to_angles(vl)
        valid[:, m] = (vl[:, 2] > 0.1) & (ll[:, 2] > 0.1)
    # residual: two smooth eigen-textures; coefficients a smooth function of the local directions
    K = 2
    basis = np.zeros((P, K, S, S, 3), np.float32)
    ii = np.linspace(-1, 1, S)
    basis[:, 0] = (np.ones((S, S, 3)) / np.sqrt(S * S * 3))
    basis[:, 1] = (ii[:, None, None] * np.ones((S, S, 3))) / np.sqrt(np.sum(ii ** 2) * S * 3)
    lv = np.deg2rad(dirs)
    coeffs = np.zeros((P, M, K), np.float32)
    coeffs[..., 0] = 60.0 * np.sin(lv[..., 0]) * np.cos(lv[..., 1])  # ∝ l_x
    coeffs[..., 1] = 40.0 * np.sin(lv[..., 2]) * np.sin(lv[..., 3])  # ∝ v_y
    coeffs[~valid] = 0.0

    st = BTFStore.create(str(path), attrs={"lamp": {"distance_mm": LAMP_DISTANCE, "intensity": 1.0},
                                           "scene_name": "synthetic-cylinder", "quality": {"mean_rank": 2.0},
                                           "phong_normals": phong_normals})
    st.init_arrays(n_patches=P, patch_size=S, n_samples=M, block_size=P, max_rank=K)
    st.write_array("mesh/vertices", verts.astype(np.float32))
    st.write_array("mesh/faces", faces)
    # "all": patches on each of the five specular lobes in turn (core.reflectance.LOBES)
    lobe = ((np.arange(P) // 2) % len(LOBES) if lobes == "all" else np.zeros(P)).astype(np.uint8)
    st.write_block(0, P, {
        "patches/texel_face": fid.reshape(P, S, S), "patches/texel_bary": bary.reshape(P, S, S, 3),
        "patches/texel_position": on.reshape(P, S, S, 3), "patches/texel_normal": normal,
        "patches/texel_inside": np.ones((P, S, S), bool), "patches/frame": frame,
        "patches/centre": centre, "samples/dirs": dirs, "samples/valid": valid,
        "phong/kd": kd, "phong/ks": ks,
        # GGX patches hold a width α in phong/p, the others an exponent
        "phong/p": np.where(np.isin(lobe, family("ggx").members), 0.2, pexp).astype(np.float32),
        # "alternate": every other patch has the coupled diffuse model (core.reflectance.DIFFUSE_MODELS)
        "phong/diffuse": (np.arange(P) % 2 if diffuse == "alternate" else np.zeros(P)).astype(np.uint8),
        "phong/lobe": lobe,
        "pca/mean": np.zeros((P, S, S, 3), np.float16),
        "pca/basis": basis.astype(np.float16), "pca/rank": np.full(P, K, np.int16), "pca/coeffs": coeffs,
    })
    st.update_attrs(status="success")
    return str(path)
