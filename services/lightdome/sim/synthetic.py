"""A tiny simulated capture for the pipeline's stage tests and benchmarks (``write_synthetic``).

A textured, shiny object (an asymmetric "blob" or a "can") on the dome without a platform, rendered by
the one simulator: the object is a :class:`~lightdome.models.scene.Scene` (the blob as a ``mesh`` shape,
its mesh written beside the store; the can as a ``cylinder``) with a procedural stripes-and-checks albedo,
a shininess map, an anisotropic specular lobe and a sheen at grazing angles (so Phong cannot explain it
exactly), and :func:`lightdome.sim.direct_capture.write_capture` renders every frame and background plate
with :mod:`lightdome.sim.truth` (cast shadows, sensor noise, one ray per pixel). Plus a range scan of the
object in the scanner's frame with the true transform beside the PLY (``scan.truth.json``, as ``lightdome
sim scan`` writes it) and the true masks beside the store (``true_masks.npy``, read by
:class:`lightdome.sim.scoring.SimTruth`). The scene is written beside the store too (``scene.json``), so
``lightdome sim truth`` can render it.

The stage tests are calibrated on it: an asymmetric shape whose rotation the geometry alone fixes, no
platform, 16 frames at 160 × 120 written in about a second (the truth renderer at one ray per pixel).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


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


CHECK_PERIOD_MM = 25.0  # the checks' period along the object's height (Y)
N_STRIPES = 6  # stripe periods around the object


def _pattern_maps(height_mm: float, size: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """The "handmade paper" as texture images (row 0 = top, v = 1): RGB albedo in [0, 1] (stripes around,
    checks along the height) and a gray shininess map (the checks are shinier)."""
    u = (np.arange(size) + 0.5) / size
    v = 1.0 - (np.arange(size) + 0.5) / size
    U, V = np.meshgrid(u, v)
    y = V * height_mm
    stripe = 0.5 + 0.5 * np.sign(np.sin(2 * np.pi * N_STRIPES * U + 0.02 * y))
    check = 0.5 + 0.5 * np.sign(np.sin(2 * np.pi * y / CHECK_PERIOD_MM))
    albedo = np.stack([60 + 110 * stripe, 50 + 80 * check, 120 - 60 * stripe * check], -1) / 255.0
    shininess = (40 + 50 * check) / 90.0
    return albedo, shininess


def _write_png(path: Path, img: np.ndarray) -> None:
    import cv2

    a = np.clip(np.rint(np.asarray(img) * 255.0), 0, 255).astype(np.uint8)
    cv2.imwrite(str(path), a[..., ::-1] if a.ndim == 3 else a)


def synthetic_scene(out_dir: str | Path, *, shape: str = "blob", width: int = 160, height: int = 120,
                    fov_deg: float = 20.0, distance: float = 400.0, lamp_distance: float = 500.0,
                    seed: int = 0, name: str | None = None) -> dict:
    """The scene of a synthetic capture (a dict for :func:`lightdome.sim.scenes.load_scene`), writing the
    files it refers to under ``out_dir``: the blob's mesh (``object.ply``, centred on its bounding box, so
    the file's frame is the object frame) and the texture maps (``albedo.png``, ``shininess.png``)."""
    import open3d as o3d

    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    if shape == "blob":
        verts, faces = blob_mesh()
        lo, hi = verts.min(axis=0), verts.max(axis=0)
        verts = verts - 0.5 * (lo + hi)
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(faces))
        o3d.io.write_triangle_mesh(str(out / "object.ply"), mesh)
        spec = {"kind": "mesh", "path": str(out / "object.ply")}
        obj_height = float(hi[1] - lo[1])
    elif shape == "can":
        spec = {"kind": "cylinder", "radius": 33.0, "height": 120.0, "segments": 96}
        obj_height = 120.0
    else:
        raise ValueError(f"unknown synthetic shape {shape!r}: 'blob' or 'can'")
    albedo, shininess = _pattern_maps(obj_height)
    _write_png(out / "albedo.png", albedo)
    _write_png(out / "shininess.png", shininess)
    return {
        "name": name or f"synthetic-{shape}",
        "description": f"lightdome.sim.synthetic: the {shape} in shiny striped-and-checked paper, no platform",
        "shape": spec,
        "materials": [{
            "name": "synthetic-paper",
            "albedo": {"source": str(out / "albedo.png"), "resolution": 256},
            # anisotropic Ashikhmin–Shirley lobe, shinier on the checks, and a sheen at grazing angles
            # (what the former Phong-plus-rim material's rim term stood for): not a Phong surface
            "specular": {"strength": 0.08, "exponent_u": 60.0, "exponent_v": 30.0,
                         "shininess": {"source": str(out / "shininess.png"), "gray": True, "resolution": 256},
                         "min_shininess": 0.0},
            "sheen": {"strength": 0.25, "roughness": 0.4},
        }],
        "platform": {"enabled": False},
        "backdrop": [0.26, 0.29, 0.39],
        "camera": {"width": width, "height": height, "fov_deg": fov_deg, "distance_mm": distance,
                   "exposure_ms": 10.0, "reference_exposure_ms": 10.0, "read_noise": 1.0, "shot_noise": 0.0,
                   "seed": seed},
        "lamp": {"distance_mm": lamp_distance, "intensity": 1.0, "falloff": "inverse_square"},
        "base_dir": str(out),
    }


def write_synthetic(out_dir: str | Path, *, shape: str = "blob", poses: np.ndarray | None = None,
                    width: int = 160, height: int = 120, fov_deg: float = 20.0, distance: float = 400.0,
                    lamp_distance: float = 500.0, scan_transform: np.ndarray | None = None,
                    scan_noise: float = 0.05, seed: int = 0, scene_name: str | None = None) -> dict:
    """Write ``capture.zarr``, ``scan.ply`` and ``scan.truth.json`` under ``out_dir`` (and the scene,
    ``scene.json``, with its mesh and textures); returns their paths."""
    import open3d as o3d

    from lightdome.models.scene import Scene
    from lightdome.sim.direct_capture import write_capture
    from lightdome.sim.shapes import build_object_mesh
    from lightdome.stores.capture import CaptureStore

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    poses = default_poses() if poses is None else np.asarray(poses, float)
    scene = Scene.model_validate(synthetic_scene(out, shape=shape, width=width, height=height,
                                                 fov_deg=fov_deg, distance=distance,
                                                 lamp_distance=lamp_distance, seed=seed, name=scene_name))
    (out / "scene.json").write_text(scene.model_dump_json(indent=1))
    name = scene.name
    lambdas = sorted({float(x) for x in poses[:, 3]})
    rng = np.random.default_rng(seed + 99)
    measured = poses + rng.normal(0, 0.05, poses.shape)  # the servos' small mis-positioning
    cap_url = str(out / "capture.zarr")
    store = write_capture(scene, poses, cap_url, backgrounds_lambda=lambdas, measured=measured, seed=seed,
                          session=name, include_scan=False, truth_labels=True)
    store.group.attrs["simulation"] = {**store.attrs["simulation"], "generator": "lightdome.sim.synthetic",
                                       "shape": shape}
    from lightdome.sim.truth import LABEL_OBJECT

    true_masks = np.asarray(CaptureStore.open(cap_url, mode="r").group["truth/labels"][...]) == LABEL_OBJECT
    np.save(out / "true_masks.npy", true_masks)
    # the scan: the object in the scanner's frame: x_scan = T⁻¹ x_obj, noise along the surface
    if scan_transform is None:
        from lightdome.core.conventions import rot_x, rot_y
        scan_transform = np.eye(4)
        scan_transform[:3, :3] = rot_y(np.deg2rad(25)) @ rot_x(np.deg2rad(-10))
        scan_transform[:3, 3] = [12.0, -6.0, 4.0]
    T = np.asarray(scan_transform, float)
    Ti = np.linalg.inv(T)
    obj = build_object_mesh(scene)  # the object frame the renderer used
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(obj.vertices),
                                     o3d.utility.Vector3iVector(obj.faces))
    mesh.merge_close_vertices(1e-6)  # weld texture seams: a scan is one surface
    verts = np.asarray(mesh.vertices)
    sv = verts @ Ti[:3, :3].T + Ti[:3, 3] + rng.normal(0, scan_noise, verts.shape)
    mesh.vertices = o3d.utility.Vector3dVector(sv)
    mesh.compute_vertex_normals()
    scan_path = out / "scan.ply"
    o3d.io.write_triangle_mesh(str(scan_path), mesh)
    truth_path = out / "scan.truth.json"  # what lightdome.sim.scan.write_scan writes
    truth_path.write_text(json.dumps({"scan_from_object": Ti.tolist(), "object_from_scan": T.tolist(),
                                      "convention": "p_scan = R @ p_object + t; 4x4 homogeneous, mm",
                                      "scene": name}))
    return {"capture": cap_url, "scan": str(scan_path), "truth": str(truth_path),
            "true_masks": str(out / "true_masks.npy")}
