"""Geometry of the pipeline (numpy, OpenCV, Open3D): voxel carving and the carved hull's masks, the
one ray-casting-scene builder and mask rendering by ray casting, the platform's triangles, and the
scan's registration (global starts, robust point-to-plane ICP)."""

from __future__ import annotations

import numpy as np

from lightdome.core.camera import PinholeCamera
from lightdome.core.conventions import object_rotation
from lightdome.stores.raycast import raycast_scene


def iou(a: np.ndarray, b: np.ndarray) -> float:
    u = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / u) if u else 1.0


def carve_volume(masks: np.ndarray, poses: np.ndarray, cam: PinholeCamera, res: int, half: float,
                 tolerance: int = 0):
    """Occupancy (res,res,res) of voxel centres on [-half, half]³ (object frame) inside every mask, or
    outside at most ``tolerance`` of them (a part missed by a few silhouettes survives)."""
    g = (np.arange(res) + 0.5) / res * 2 * half - half
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    pts = np.stack([X, Y, Z], -1).reshape(-1, 3)
    occ = np.ones(len(pts), bool)
    misses = np.zeros(len(pts), np.int32)
    H, W = cam.height, cam.width
    for i in range(len(masks)):
        R = object_rotation(*poses[i, :3])
        idx = np.flatnonzero(occ)
        uv, z = cam.project(pts[idx] @ R.T)
        u = np.round(uv[:, 0]).astype(np.int64)
        v = np.round(uv[:, 1]).astype(np.int64)
        inside = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (z > 0)
        keep = np.zeros(len(idx), bool)
        keep[inside] = masks[i][v[inside], u[inside]]
        misses[idx[~keep]] += 1
        occ[idx[~keep]] = misses[idx[~keep]] <= tolerance
    return occ.reshape(res, res, res), g


def hull_masks(occ: np.ndarray, g: np.ndarray, cam: PinholeCamera, poses: np.ndarray, dist: float) -> np.ndarray:
    """Where the carved volume projects in every frame (voxel centres splatted, then closed)."""
    import cv2

    step = g[1] - g[0]
    idx = np.argwhere(occ)
    pts = g[idx]
    px = max(1, int(np.ceil(step * cam.fx / dist)))  # one voxel in pixels
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 3, 2 * px + 3))
    out = np.zeros((len(poses), cam.height, cam.width), bool)
    for i, pose in enumerate(poses):
        uv, z = cam.project(pts @ object_rotation(*pose[:3]).T)
        u = np.round(uv[:, 0]).astype(int)
        v = np.round(uv[:, 1]).astype(int)
        ok = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height) & (z > 0)
        m = np.zeros((cam.height, cam.width), np.uint8)
        m[v[ok], u[ok]] = 1
        out[i] = cv2.morphologyEx(cv2.dilate(m, k), cv2.MORPH_CLOSE, k) > 0
    return out


def render_masks(vertices, faces, cam: PinholeCamera, poses: np.ndarray, step: int = 1) -> np.ndarray:
    """Masks of the mesh (object frame) seen under each pose, by ray casting every ``step``-th pixel."""
    import open3d as o3d

    scene = raycast_scene(vertices, faces)
    origin, dirs = cam.pixel_rays()
    dirs = dirs[::step, ::step]
    h, w = dirs.shape[:2]
    out = np.zeros((len(poses), h, w), bool)
    for i, pose in enumerate(poses):
        R = object_rotation(*pose[:3])
        d = dirs.reshape(-1, 3) @ R
        o = np.broadcast_to(R.T @ origin, d.shape)
        t = scene.cast_rays(o3d.core.Tensor(np.hstack([o, d]).astype(np.float32)))["t_hit"].numpy()
        out[i] = np.isfinite(t).reshape(h, w)
    return out


def render_masks_moved(scene, T: np.ndarray, cam: PinholeCamera, poses: np.ndarray, step: int = 1,
                       rays: tuple[np.ndarray, np.ndarray] | None = None,
                       bounds: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Like :func:`render_masks` for the mesh moved by T (scene built once in the mesh's own frame):
    the rays are moved by T⁻¹ instead of the mesh by T. ``rays``: ``cam.pixel_rays()`` already subsampled
    by ``step`` (the alignment scores hundreds of poses with the same camera). ``bounds``: the mesh's
    axis-aligned box (lo, hi) in its own frame; then only the pixels inside the box's projection get rays
    (every other one misses; the same masks, for a quarter of the rays on the can)."""
    import open3d as o3d

    if rays is None:
        origin, dirs = cam.pixel_rays()
        dirs = dirs[::step, ::step]
    else:
        origin, dirs = rays
    h, w = dirs.shape[:2]
    Ti = np.linalg.inv(T)
    out = np.zeros((len(poses), h, w), bool)
    corners = None
    if bounds is not None:
        lo, hi = (np.asarray(b, np.float64) for b in bounds)
        corners = transform(T, np.array([[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]]
                                         for i in (0, 1) for j in (0, 1) for k in (0, 1)]))
    for i, pose in enumerate(poses):
        R = object_rotation(*pose[:3])
        r0, r1, c0, c1 = 0, h, 0, w
        if corners is not None:
            uv, z = cam.project(corners @ R.T)
            if np.all(z > 0):  # the box's projection holds the mesh's: a cell of margin for the pixel grid
                c0, r0 = np.maximum(np.floor(uv.min(0) / step).astype(int) - 1, 0)
                c1, r1 = np.minimum(np.ceil(uv.max(0) / step).astype(int) + 2, (w, h))
                if r1 <= r0 or c1 <= c0:
                    continue
        flat = dirs[r0:r1, c0:c1].reshape(-1, 3)
        buf = np.empty((len(flat), 6), np.float32)
        buf[:, 3:] = flat @ (R @ Ti[:3, :3].T)
        buf[:, :3] = Ti[:3, :3] @ (R.T @ origin) + Ti[:3, 3]
        hit = np.isfinite(scene.cast_rays(o3d.core.Tensor(buf))["t_hit"].numpy())
        out[i, r0:r1, c0:c1] = hit.reshape(r1 - r0, c1 - c0)
    return out


def transform(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ T[:3, :3].T + T[:3, 3]


def pose_matrix(x: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.deg2rad(x[:3])).as_matrix()
    T[:3, 3] = x[3:]
    return T


def register_scan(scan_mesh, hull_v, hull_f, voxel: float, seed: int = 0, score=None, keep: int = 6):
    """FPFH + RANSAC global registration and 24 principal-axis starts, each through a coarse robust (Tukey)
    point-to-plane ICP; the ``keep`` best distinct coarse poses (by ``score(T)``, higher is better; by ICP
    fitness without it) go through the finer ICP scales. Returns [(T, fitness, rmse)]."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    hull = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(hull_v.astype(np.float64)),
                                     o3d.utility.Vector3iVector(hull_f.astype(np.int32)))
    # point sets from the vertices (not random surface samples: the store must not depend on the run)
    src = o3d.geometry.PointCloud(scan_mesh.vertices).voxel_down_sample(voxel)
    dst = o3d.geometry.PointCloud(hull.vertices).voxel_down_sample(voxel)
    kn = o3d.geometry.KDTreeSearchParamHybrid(radius=voxel * 2.5, max_nn=30)
    for pc in (src, dst):
        pc.estimate_normals(kn)
        pc.orient_normals_towards_camera_location(pc.get_center() * 0 + np.array([0.0, 0.0, 0.0]))
        # normals point inwards after orienting to the centre: flip so they point out
        pc.normals = o3d.utility.Vector3dVector(-np.asarray(pc.normals))
    fk = o3d.geometry.KDTreeSearchParamHybrid(radius=voxel * 5, max_nn=100)
    fs = reg.compute_fpfh_feature(src, fk)
    fd = reg.compute_fpfh_feature(dst, fk)
    ransac = reg.registration_ransac_based_on_feature_matching(
        src, dst, fs, fd, False, voxel * 2.0,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(voxel * 2.0)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    starts = [np.asarray(ransac.transformation)] + principal_axis_starts(np.asarray(src.points),
                                                                           np.asarray(dst.points))
    sp, dp, dn = np.asarray(src.points), np.asarray(dst.points), np.asarray(dst.normals)
    # Coarse ICP from every start on a quarter of the scan's points; only the best few distinct poses it
    # reaches are worth the finer scales (refining all 25 was most of the stage's time).
    coarse = [icp_point_to_plane(sp[::4], dp, dn, T0, voxel * 4.0, voxel * 4.0) for T0 in starts]
    ranked = sorted(range(len(coarse)), key=lambda i: (-(score(coarse[i][0]) if score else coarse[i][1]), i))
    chosen: list[np.ndarray] = []
    for i in ranked:
        T = coarse[i][0]
        if all(rotation_angle(T[:3, :3] @ U[:3, :3].T) > 2.0 or np.linalg.norm(T[:3, 3] - U[:3, 3]) > voxel
               for U in chosen):
            chosen.append(T)
        if len(chosen) == keep:
            break
    out = []
    for T in chosen:
        fitness = rmse = 0.0
        for scale, kk in ((2.0, 1.0), (1.0, 0.5)):
            T, fitness, rmse = icp_point_to_plane(sp, dp, dn, T, voxel * scale, voxel * kk * 2)
        out.append((T, fitness, rmse))
    return out


def icp_point_to_plane(src: np.ndarray, dst: np.ndarray, dst_normals: np.ndarray, T0: np.ndarray,
                       max_dist: float, tukey_k: float, iterations: int = 40):
    """Robust point-to-plane ICP with Tukey's biweight (an M-estimator, as in Wheeler's method).

    The same algorithm as ``o3d.pipelines.registration.registration_icp`` with
    ``TransformationEstimationPointToPlane(TukeyLoss(k))``, in numpy so that it is bit-for-bit
    deterministic (Open3D's parallel reductions are not, and the store must not depend on the run).
    Returns (T, fitness = share of source points with a correspondence, inlier RMSE).
    """
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    tree = cKDTree(dst)
    T = np.array(T0, dtype=np.float64)
    fitness, rmse = 0.0, 0.0
    for _ in range(iterations):
        p = src @ T[:3, :3].T + T[:3, 3]
        # one thread: for a few thousand points, starting the threads of workers=-1 cost more than the
        # query (2.2 ms instead of 1.1 ms per query on two cores; 1,500 queries per job)
        d, idx = tree.query(p, distance_upper_bound=max_dist)
        ok = np.isfinite(d)
        if ok.sum() < 6:
            break
        pp, q, n = p[ok], dst[idx[ok]], dst_normals[idx[ok]]
        r = np.sum((pp - q) * n, axis=1)
        w = np.where(np.abs(r) < tukey_k, (1 - (r / tukey_k) ** 2) ** 2, 0.0)
        fitness, rmse = float(ok.mean()), float(np.sqrt(np.mean(r ** 2)))
        A = np.hstack([np.cross(pp, n), n])
        H = A.T @ (w[:, None] * A) + 1e-9 * np.eye(6)
        x = np.linalg.solve(H, -(A.T @ (w * r)))
        D = np.eye(4)
        D[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
        D[:3, 3] = x[3:]
        T = D @ T
        if np.linalg.norm(x) < 1e-9:
            break
    return T, fitness, rmse


def principal_axis_starts(src: np.ndarray, dst: np.ndarray) -> list[np.ndarray]:
    """Starts for ICP besides RANSAC: the scan's principal axes mapped onto the hull's under each of the
    24 rotations of the cube (centre on centre).

    RANSAC on FPFH features of a blocky visual hull can fail, and a roundish object has ill-defined axes;
    these starts make the global step robust, and the silhouettes pick the right one.
    """
    from scipy.spatial.transform import Rotation

    cs, cd = src.mean(0), dst.mean(0)
    _, _, vs = np.linalg.svd(src - cs, full_matrices=False)
    _, _, vd = np.linalg.svd(dst - cd, full_matrices=False)
    vs = vs * np.linalg.det(vs)
    vd = vd * np.linalg.det(vd)
    out = []
    for G in Rotation.create_group("O").as_matrix():
        R = vd.T @ np.round(G) @ vs
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = cd - R @ cs
        out.append(T)
    return out


def rotation_angle(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def platform_triangles(platform, object_bottom_y: float) -> tuple[np.ndarray, np.ndarray]:
    """The platform's disc and post as closed triangle cylinders on the Y axis (object frame), the disc's top
    ``gap_mm`` below ``object_bottom_y``."""
    import open3d as o3d

    top = object_bottom_y - platform.gap_mm
    parts = []  # (radius, height, centre y)
    if platform.disc_radius_mm > 0:
        parts.append((platform.disc_radius_mm, platform.disc_thickness_mm, top - 0.5 * platform.disc_thickness_mm))
    if platform.post_radius_mm > 0 and platform.post_length_mm > 0:
        parts.append((platform.post_radius_mm, platform.post_length_mm,
                      top - platform.disc_thickness_mm - 0.5 * platform.post_length_mm))
    verts, faces, off = [], [], 0
    for radius, height, cy in parts:
        m = o3d.geometry.TriangleMesh.create_cylinder(radius=radius, height=height, resolution=64)
        v = np.asarray(m.vertices)[:, [0, 2, 1]] + [0.0, cy, 0.0]  # Open3D's axis is z; ours is y
        verts.append(v)
        faces.append(np.asarray(m.triangles) + off)
        off += len(v)
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    return np.concatenate(verts), np.concatenate(faces)
