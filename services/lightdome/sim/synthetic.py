"""A tiny simulated capture for the pipeline's stage tests and benchmarks (``write_synthetic``).

A textured, shiny object (an asymmetric "blob" or a "can") on the dome, rendered by plain ray casting
(Open3D) with a Phong-plus-rim material (so Phong cannot explain it exactly), cast shadows, noise and
background plates, without a platform; plus a range scan of the object in the scanner's frame with the
true transform beside the PLY (``scan.truth.json``, as ``lightdome sim scan`` writes it) and the true
masks beside the store (``true_masks.npy``, read by :class:`lightdome.sim.scoring.SimTruth`). The capture
is written with :class:`lightdome.stores.capture.CaptureStore`, following docs/stores.md.

It is kept beside :mod:`lightdome.sim.direct_capture` (the simulated world's own capture) because the
pipeline's stage tests and ``bench_pipeline``'s fallback are calibrated on it: an asymmetric shape whose
rotation the geometry alone fixes, no platform, 16 frames rendered in well under a second, against the
truth renderer's textured, embossed, super-sampled scenes.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lightdome.core.camera import PinholeCamera
from lightdome.core.conventions import lamp_position, object_rotation
from lightdome.stores.capture import CaptureStore
from lightdome.stores.raycast import raycast_scene


def blob_mesh(radius: float = 30.0, n_lat: int = 24, n_lon: int = 48):
    """An asymmetric smooth closed surface (a sphere with low-order bumps), vertices (V,3), faces (F,3)."""
    lat = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    lon = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    th, ph = np.meshgrid(lat, lon, indexing="ij")
    d = np.stack([np.sin(th) * np.sin(ph), np.cos(th), np.sin(th) * np.cos(ph)], -1)
    r = radius * (1 + 0.12 * np.sin(th) ** 2 * np.cos(ph - 0.4) + 0.08 * np.cos(th)
                  + 0.05 * np.sin(2 * ph) * np.sin(th))
    stretch = np.array([1.15, 1.45, 0.7])  # elongated and flattened, so geometry fixes the rotation
    v = (d * r[..., None] * stretch).reshape(-1, 3)
    top = np.array([[0, radius * 1.08 * stretch[1], 0]])
    bot = np.array([[0, -radius * 0.92 * stretch[1], 0]])
    verts = np.vstack([v, top, bot])
    faces = []
    idx = lambda i, j: i * n_lon + (j % n_lon)  # noqa: E731
    for i in range(n_lat - 2):
        for j in range(n_lon):
            a, b, c, e = idx(i, j), idx(i, j + 1), idx(i + 1, j), idx(i + 1, j + 1)
            faces += [[a, c, b], [b, c, e]]
    t, bo = len(v), len(v) + 1
    for j in range(n_lon):
        faces.append([t, idx(0, j), idx(0, j + 1)])
        last = n_lat - 2
        faces.append([bo, idx(last, j + 1), idx(last, j)])
    return verts.astype(np.float64), np.asarray(faces, dtype=np.int32)


def can_mesh(radius: float = 33.0, height: float = 120.0, n_lon: int = 96, n_h: int = 24):
    """A closed cylinder about +Y (the paper's can), vertices and outward faces."""
    lon = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    ys = np.linspace(-height / 2, height / 2, n_h + 1)
    ring = np.stack([radius * np.sin(lon), np.zeros_like(lon), radius * np.cos(lon)], -1)
    v = np.concatenate([ring + [0, y, 0] for y in ys])
    faces = []
    for i in range(n_h):
        for j in range(n_lon):
            a, b = i * n_lon + j, i * n_lon + (j + 1) % n_lon
            c, d = a + n_lon, b + n_lon
            faces += [[a, b, c], [b, d, c]]
    ct, cb = len(v), len(v) + 1
    v = np.vstack([v, [[0, height / 2, 0]], [[0, -height / 2, 0]]])
    top0 = n_h * n_lon
    for j in range(n_lon):
        faces.append([ct, top0 + j, top0 + (j + 1) % n_lon])
        faces.append([cb, (j + 1) % n_lon, j])
    return v.astype(np.float64), np.asarray(faces, dtype=np.int32)


def _material(points: np.ndarray):
    """kd (N,3), ks (N,) and exponent of the object's "handmade paper": stripes and checks, shinier bands."""
    az = np.arctan2(points[:, 0], points[:, 2])
    y = points[:, 1]
    stripe = 0.5 + 0.5 * np.sign(np.sin(az * 6 + 0.02 * y))
    check = 0.5 + 0.5 * np.sign(np.sin(y * 0.25))
    kd = np.stack([60 + 110 * stripe, 50 + 80 * check, 120 - 60 * stripe * check], -1)
    ks = 40 + 50 * check
    return kd, ks, 24.0


def render_views(vertices, faces, camera: PinholeCamera, poses: np.ndarray, *, lamp_distance: float,
                 lamp_intensity: float = 1.0, background: np.ndarray, noise: float = 1.0, seed: int = 0):
    """Images (N,H,W,3) uint8 and true masks (N,H,W) of the object under poses (N,4) α β γ λ (deg)."""
    import open3d as o3d

    scene = raycast_scene(vertices, faces)
    origin, dirs = camera.pixel_rays()
    H, W = camera.height, camera.width
    rng = np.random.default_rng(seed)
    images, masks = [], []
    for a, b, g, lam in poses:
        R = object_rotation(a, b, g)
        o_obj = R.T @ origin
        d_obj = dirs.reshape(-1, 3) @ R  # R.T @ d per row
        rays = np.hstack([np.broadcast_to(o_obj, d_obj.shape), d_obj]).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy()
        mask = np.isfinite(t)
        n = hit["primitive_normals"].numpy()
        pts = o_obj + d_obj * np.where(mask, t, 0)[:, None]
        L = R.T @ lamp_position(lam, lamp_distance)
        to_l = L - pts
        dist = np.linalg.norm(to_l, axis=1, keepdims=True)
        ldir = to_l / np.maximum(dist, 1e-9)
        vdir = -d_obj
        nl = np.sum(n * ldir, 1)
        nv = np.sum(n * vdir, 1)
        refl = 2 * nl[:, None] * n - ldir
        rv = np.clip(np.sum(refl * vdir, 1), 0, 1)
        # cast shadows: a ray towards the lamp
        srays = np.hstack([pts + n * 0.05, ldir]).astype(np.float32)
        sh = scene.cast_rays(o3d.core.Tensor(srays[mask]))["t_hit"].numpy()
        lit = np.ones(len(pts), bool)
        lit[mask] = ~np.isfinite(sh)
        kd, ks, pexp = _material(pts)
        falloff = (lamp_distance / dist[:, 0]) ** 2 * lamp_intensity
        rim = 25.0 * (1 - np.clip(nv, 0, 1)) ** 3  # a non-Phong term
        col = (kd * np.clip(nl, 0, None)[:, None] + (ks * rv ** pexp)[:, None]) * falloff[:, None]
        col = col * lit[:, None] + 8.0 + rim[:, None]
        img = background.reshape(-1, 3).astype(np.float64).copy()
        img[mask] = col[mask]
        img += rng.normal(0, noise, img.shape)
        images.append(np.clip(np.round(img), 0, 255).astype(np.uint8).reshape(H, W, 3))
        masks.append(mask.reshape(H, W))
    return np.stack(images), np.stack(masks)


def default_poses(n: int = 16, lambdas=(0.0, 40.0), betas=(-25.0, 25.0)) -> np.ndarray:
    """α around the circle × β × λ: ``n`` poses (α, β, γ, λ) in degrees."""
    per = max(n // (len(lambdas) * len(betas)), 1)
    out = []
    for lam in lambdas:
        for b in betas:
            for k in range(per):
                out.append([k * 360.0 / per + (17.0 if b > 0 else 0.0), b, 0.0, lam])
    return np.asarray(out[:n], dtype=np.float64)


def paper72_poses() -> np.ndarray:
    """72 poses of our own (used where the rig's paper-72 plan is not available): α every 30° × β
    {-30, 0, 30} × λ {0, 45}."""
    out = [[a, b, 0.0, lam] for lam in (0.0, 45.0) for b in (-30.0, 0.0, 30.0) for a in range(0, 360, 30)]
    return np.asarray(out, dtype=np.float64)


def write_synthetic(out_dir: str | Path, *, shape: str = "blob", poses: np.ndarray | None = None,
                    width: int = 160, height: int = 120, fov_deg: float = 20.0, distance: float = 400.0,
                    lamp_distance: float = 500.0, scan_transform: np.ndarray | None = None,
                    scan_noise: float = 0.05, seed: int = 0, scene_name: str | None = None) -> dict:
    """Write ``capture.zarr``, ``scan.ply`` and ``scan.truth.json`` under ``out_dir``; returns their paths."""
    import open3d as o3d

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    verts, faces = (blob_mesh() if shape == "blob" else can_mesh())
    poses = default_poses() if poses is None else np.asarray(poses, float)
    cam = PinholeCamera.dome(distance, width, height, fov_deg)
    yy = np.linspace(0, 1, height)[:, None, None]
    xx = np.linspace(0, 1, width)[None, :, None]
    lambdas = sorted({float(x) for x in poses[:, 3]})
    plates = [np.clip(40 + 30 * yy + 20 * xx + 0.1 * lam + np.zeros((1, 1, 3)) + [0, 10, 35], 0, 255)
              .astype(np.uint8) for lam in lambdas]
    imgs = []
    for lam, plate in zip(lambdas, plates, strict=True):
        sel = poses[:, 3] == lam
        im, mk = render_views(verts, faces, cam, poses[sel], lamp_distance=lamp_distance,
                              background=plate, seed=seed + int(lam))
        imgs.append((np.flatnonzero(sel), im, mk))
    N = len(poses)
    images = np.zeros((N, height, width, 3), np.uint8)
    true_masks = np.zeros((N, height, width), bool)
    for idx, im, mk in imgs:
        images[idx] = im
        true_masks[idx] = mk
    name = scene_name or f"synthetic-{shape}"
    scene = {"name": name, "shape": shape, "generator": "lightdome.sim.synthetic", "seed": seed}
    cap_url = str(out / "capture.zarr")
    store = CaptureStore.create(cap_url, n_frames=N, height=height, width=width,
                                n_backgrounds=len(lambdas),
                                attrs={"session": name, "camera": cam.to_dict(),
                                       "lamp": {"distance_mm": lamp_distance, "intensity": 1.0},
                                       "plan": {"name": "synthetic", "poses": poses.tolist()},
                                       "scene": scene, "scene_name": name})
    for j, (lam, plate) in enumerate(zip(lambdas, plates, strict=True)):
        store.write_background(j, plate, lam)
    rng = np.random.default_rng(seed + 99)
    for i in range(N):
        measured = poses[i] + rng.normal(0, 0.05, 4)
        store.write_frame(i, images[i], poses[i], measured, 1.7e9 + i, 10.0)
    store.set_status("success")
    np.save(out / "true_masks.npy", true_masks)
    # the scan: the object in the scanner's frame: x_scan = T⁻¹ x_obj, noise along the surface
    if scan_transform is None:
        from lightdome.core.conventions import rot_x, rot_y
        scan_transform = np.eye(4)
        scan_transform[:3, :3] = rot_y(np.deg2rad(25)) @ rot_x(np.deg2rad(-10))
        scan_transform[:3, 3] = [12.0, -6.0, 4.0]
    T = np.asarray(scan_transform, float)
    Ti = np.linalg.inv(T)
    sv = verts @ Ti[:3, :3].T + Ti[:3, 3] + rng.normal(0, scan_noise, verts.shape)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(sv), o3d.utility.Vector3iVector(faces))
    mesh.compute_vertex_normals()
    scan_path = out / "scan.ply"
    o3d.io.write_triangle_mesh(str(scan_path), mesh)
    truth_path = out / "scan.truth.json"  # what lightdome.sim.scan.write_scan writes
    truth_path.write_text(json.dumps({"scan_from_object": Ti.tolist(), "object_from_scan": T.tolist(),
                                      "convention": "p_scan = R @ p_object + t; 4x4 homogeneous, mm",
                                      "scene": name}))
    return {"capture": cap_url, "scan": str(scan_path), "truth": str(truth_path),
            "true_masks": str(out / "true_masks.npy")}
