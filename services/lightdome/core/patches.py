"""Cutting a triangle mesh into patches of S×S texels with tangent frames consistent across neighbours.

Pure numpy/scipy. The surface is split into ``P`` regions by k-means on face centroids (with normals
weighted in, so regions do not wrap around sharp edges); each region gets a frame (t, b, n) whose n is
the region's mean normal and whose t comes from one smooth reference field over the whole object (the
direction of increasing azimuth about the object's +Y axis, i.e. "around the can"), so neighbouring
patches have nearly the same t. The S×S texel grid spans the region's extent in its tangent plane.
Projecting the grid onto the surface (closest point on the mesh) needs a ray-casting library and is done
by the caller (``lightdome.pipeline.geometry``).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .conventions import normalize, patch_frame


def reference_tangent(normals: np.ndarray) -> np.ndarray:
    """The global texture-u field: azimuthal direction Y × n, falling back to +X near the poles."""
    n = normalize(normals)
    y = np.array([0.0, 1.0, 0.0])
    u = np.cross(np.broadcast_to(y, n.shape), n)
    weak = np.linalg.norm(u, axis=-1) < 0.25  # within ~15° of the pole: azimuth is ill-defined
    u = np.where(weak[..., None], np.array([1.0, 0.0, 0.0]), u)
    return u


def face_geometry(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centroids (F,3), unit normals (F,3), areas (F,)) of a triangle mesh."""
    v = np.asarray(vertices, dtype=np.float64)
    tri = v[np.asarray(faces)]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    return tri.mean(axis=1), normalize(cross), area


def smoothed_vertex_normals(vertices: np.ndarray, faces: np.ndarray, radius_mm: float = 0.0) -> np.ndarray:
    """Unit vertex normals (V, 3): area-weighted face normals, then diffused over the mesh's edges to
    about ``radius_mm`` (0: none).

    A range scan's vertices carry its noise (the simulated scanner's 0.3 mm on 2 mm facets tilts the face
    normals by ~10°, the vertex normals by ~5°), and Phong highlights with exponents of 30–150 are only a
    few degrees wide: the noise turns a smooth highlight into speckle at any new view. Diffusion follows the
    mesh's connectivity (one step averages every vertex with its neighbours), so the two sides of a thin
    sheet do not mix as they would in a Euclidean neighbourhood; about (radius / edge length)² steps.
    """
    from scipy.sparse import coo_matrix, diags

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    _, fn, fa = face_geometry(v, f)
    corner = f.ravel()
    vn = np.stack([np.bincount(corner, weights=np.repeat(fn[:, c] * fa, 3), minlength=len(v)) for c in range(3)],
                  axis=1)
    if radius_mm > 0 and len(f):
        edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        h = float(np.median(np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)))
        steps = int(min(np.ceil((radius_mm / max(h, 1e-9)) ** 2), 400))
        i = np.concatenate([edges[:, 0], edges[:, 1], np.arange(len(v))])
        j = np.concatenate([edges[:, 1], edges[:, 0], np.arange(len(v))])
        A = coo_matrix((np.ones(len(i)), (i, j)), shape=(len(v), len(v))).tocsr()
        A.data[:] = 1.0  # an edge shared by two faces counts once
        W = diags(1.0 / np.maximum(np.asarray(A.sum(axis=1)).ravel(), 1.0)) @ A
        vn = normalize(vn)
        for _ in range(steps):
            vn = normalize(W @ vn)
    return normalize(vn)


def cluster_faces(vertices: np.ndarray, faces: np.ndarray, n_patches: int, *, normal_weight: float = 0.5,
                  seed: int = 0, iterations: int = 12) -> np.ndarray:
    """Patch index (F,) for every face: k-means over centroids and (scaled) normals, deterministic.

    Clusters that end up empty are dropped and the labels renumbered, so the result has ≤ n_patches
    patches numbered 0..P-1 in order of their centre (sorted by y, then azimuth) for a stable layout.
    """
    cen, nrm, area = face_geometry(vertices, faces)
    scale = np.sqrt(max(area.sum(), 1e-12) / max(n_patches, 1))  # typical patch side
    feats = np.hstack([cen, normal_weight * scale * nrm])
    rng = np.random.default_rng(seed)
    k = int(min(n_patches, len(faces)))
    # farthest-point seeding: even, deterministic coverage (k-means++ would need a global RNG)
    first = int(rng.integers(len(feats)))
    seeds = [first]
    d = np.einsum("ij,ij->i", feats - feats[first], feats - feats[first])  # squared: same argmax, no sqrt
    for _ in range(1, k):
        nxt = int(np.argmax(d))
        seeds.append(nxt)
        diff = feats - feats[nxt]
        np.minimum(d, np.einsum("ij,ij->i", diff, diff), out=d)
    centroids = feats[seeds].copy()
    tree_labels = None
    for _ in range(iterations):
        tree_labels = cKDTree(centroids).query(feats)[1]
        sums = np.zeros_like(centroids)
        np.add.at(sums, tree_labels, feats)
        counts = np.bincount(tree_labels, minlength=k)
        nz = counts > 0
        centroids[nz] = sums[nz] / counts[nz, None]
    labels = cKDTree(centroids).query(feats)[1] if tree_labels is None else tree_labels
    used = np.unique(labels)
    # stable order: by height then azimuth of the region centre
    c = np.array([cen[labels == u].mean(axis=0) for u in used])
    az = np.arctan2(c[:, 0], c[:, 2])
    order = np.lexsort((np.round(az, 6), np.round(c[:, 1], 6)))
    remap = np.empty(labels.max() + 1, dtype=np.int64)
    remap[used[order]] = np.arange(len(used))
    return remap[labels].astype(np.int32)


def patch_layout(vertices: np.ndarray, faces: np.ndarray, face_patch: np.ndarray, size: int):
    """Frames and tangent-plane grids of every patch.

    Returns a dict of arrays: ``frame`` (P,3,3) rows t,b,n; ``uv_origin`` (P,3) corner of the grid;
    ``uv_axes`` (P,2,3) the grid's u and v edges (full length, so texel (i, j) centre is
    ``origin + (j+0.5)/S·axes[0] + (i+0.5)/S·axes[1]``); ``centre`` (P,3); ``grid`` (P,S,S,3) texel
    centres in the plane (i = row along v, j = column along u).
    """
    cen, nrm, area = face_geometry(vertices, faces)
    P = int(face_patch.max()) + 1
    fp = np.asarray(face_patch)
    w = area[:, None]
    nsum = np.zeros((P, 3))
    np.add.at(nsum, fp, nrm * w)
    csum = np.zeros((P, 3))
    np.add.at(csum, fp, cen * w)
    asum = np.bincount(fp, weights=area, minlength=P)
    centre = csum / np.maximum(asum, 1e-12)[:, None]
    n = normalize(nsum)
    frame = patch_frame(n, reference_tangent(n))
    # extent of each region's vertices in its tangent plane
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]  # (F,3,3)
    rel = tri - centre[fp][:, None, :]
    tu = np.einsum("fkj,fj->fk", rel, frame[fp, 0])
    tb = np.einsum("fkj,fj->fk", rel, frame[fp, 1])
    umin = np.full(P, np.inf)
    umax = np.full(P, -np.inf)
    vmin = np.full(P, np.inf)
    vmax = np.full(P, -np.inf)
    np.minimum.at(umin, fp, tu.min(axis=1))
    np.maximum.at(umax, fp, tu.max(axis=1))
    np.minimum.at(vmin, fp, tb.min(axis=1))
    np.maximum.at(vmax, fp, tb.max(axis=1))
    # a square grid (texels are square) centred on the region's extent
    side = np.maximum(umax - umin, vmax - vmin)
    side = np.where(np.isfinite(side) & (side > 0), side, 1e-3)
    uc, vc = 0.5 * (umin + umax), 0.5 * (vmin + vmax)
    t, b = frame[:, 0], frame[:, 1]
    origin = centre + (uc - side / 2)[:, None] * t + (vc - side / 2)[:, None] * b
    axes = np.stack([side[:, None] * t, side[:, None] * b], axis=1)
    f = (np.arange(size) + 0.5) / size
    grid = (origin[:, None, None, :] + f[None, None, :, None] * axes[:, None, None, 0, :]
            + f[None, :, None, None] * axes[:, None, None, 1, :])
    return {"frame": frame, "uv_origin": origin, "uv_axes": axes, "centre": centre, "grid": grid,
            "side": side}


def patch_neighbours(face_patch: np.ndarray, faces: np.ndarray) -> list[np.ndarray]:
    """Patches sharing a mesh vertex with each patch (adjacency of the patch graph)."""
    faces = np.asarray(faces)
    fp = np.asarray(face_patch)
    P = int(fp.max()) + 1
    nv = int(faces.max()) + 1
    pairs = set()
    # vertex -> patches touching it
    vp = np.repeat(fp, 3)
    vv = faces.reshape(-1)
    order = np.argsort(vv, kind="stable")
    vv, vp = vv[order], vp[order]
    bounds = np.flatnonzero(np.diff(vv)) + 1
    for group in np.split(vp, bounds):
        u = np.unique(group)
        if len(u) > 1:
            for a in u:
                for b in u:
                    if a != b:
                        pairs.add((int(a), int(b)))
    del nv
    out: list[list[int]] = [[] for _ in range(P)]
    for a, b in sorted(pairs):
        out[a].append(b)
    return [np.asarray(x, dtype=np.int64) for x in out]


def blocks(n_patches: int, block_size: int) -> list[tuple[int, int]]:
    """[start, stop) ranges of the patch blocks (the store's chunks along P)."""
    return [(s, min(s + block_size, n_patches)) for s in range(0, n_patches, block_size)]
