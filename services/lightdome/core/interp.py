"""Interpolation of per-sample data (residual PCA coefficients) between captured directions.

Each sample m of a patch was captured with local light and view directions (θl, φl, θv, φv). The render
service asks for the coefficients at a new pair of directions. The captured directions are scattered in
4-D and, for a capture at one lamp angle λ, lie on a curved 3-D manifold of that space (the angle between
l and v is λ for every sample), so a triangulation of the raw angles is degenerate and most queries fall
outside its hull.

Parameterisation
    A direction (θ, φ) becomes the point (sin θ cos φ, sin θ sin φ) of the unit disk (the projection of
    the hemisphere onto the tangent plane): no seam at φ = ±180°, no singularity at the pole θ = 0, and
    Euclidean distances there approximate angular distances. The pair (l, v) becomes the point
    ``(w·(l + v), l − v)`` of R⁴ (2-D projections), a linear, invertible change of (lx, ly, vx, vy) that
    weighs the half-vector direction (l + v), which places highlights, ``w = HALF_VECTOR_WEIGHT`` times
    more than the difference (Rusinkiewicz's half/difference idea); on the simulated can it gains
    0.1–0.4 dB over w = 1 at held-out views.

Schemes (``weights(...)`` returns (…, M) weights that sum to 1 over the valid samples)
    ``shepard`` (default)
        Modified Shepard weights with an adaptive radius: with d₁ ≤ … the distances to the valid samples
        and R = d_{k+1} the distance to the (k+1)-th nearest one, ``w_i ∝ ((R − d_i)_+ / (R · d_i))²``.
        The weight of the sample that enters or leaves the k-neighbourhood is exactly zero at that
        moment and R is itself a continuous function of the query, so the weights are continuous
        everywhere (C⁰), reproduce a sample exactly at its own direction, need no triangulation, work for
        samples on a lower-dimensional manifold and extrapolate gracefully (a convex combination of the
        nearest samples) outside their hull.
    ``barycentric``
        Barycentric weights on a Delaunay triangulation of the valid samples in the same R⁴ (Qhull, joggled
        for degenerate sets; one triangulation per patch, built once and cached by the caller). Linear and
        continuous inside the hull; outside it (frequent with one-λ captures) the Shepard weights are used,
        so it is continuous only inside the hull.
    ``nearest``
        All weight on the nearest valid sample (discontinuous; the baseline the paper improves on).
"""

from __future__ import annotations

import numpy as np

SCHEMES = ("shepard", "barycentric", "nearest")
# Shepard neighbourhood: 8 beat the 5 vertices of a 4-simplex by 0.03–0.16 dB on the simulated can, cloth and
# dog (fixed and random held-out views; the can's deformed case lost 0.05–0.07 dB)
DEFAULT_K = 8
HALF_VECTOR_WEIGHT = 2.0


def _pair(lxy: np.ndarray, vxy: np.ndarray) -> np.ndarray:
    return np.concatenate([HALF_VECTOR_WEIGHT * (lxy + vxy), lxy - vxy], axis=-1)


def embed(dirs_deg: np.ndarray) -> np.ndarray:
    """(…, 4) local (θl, φl, θv, φv) in degrees → (…, 4) points of the parameter space."""
    d = np.deg2rad(np.asarray(dirs_deg, dtype=np.float64))
    sl, sv = np.sin(d[..., 0]), np.sin(d[..., 2])
    lxy = np.stack([sl * np.cos(d[..., 1]), sl * np.sin(d[..., 1])], axis=-1)
    vxy = np.stack([sv * np.cos(d[..., 3]), sv * np.sin(d[..., 3])], axis=-1)
    return _pair(lxy, vxy)


def embed_vectors(l_local: np.ndarray, v_local: np.ndarray) -> np.ndarray:
    """Same parameterisation from unit vectors in the patch frame (…, 3) (n = +z)."""
    return _pair(np.asarray(l_local)[..., :2], np.asarray(v_local)[..., :2])


def _distances(samples: np.ndarray, valid: np.ndarray, query: np.ndarray) -> np.ndarray:
    """(P, Q, M) distances from the queries (P, Q, 4) to the samples (P, M, 4); inf for invalid samples."""
    diff = query[:, :, None, :] - samples[:, None, :, :]
    d = np.sqrt(np.einsum("pqmk,pqmk->pqm", diff, diff))
    return np.where(valid[:, None, :], d, np.inf)


def shepard_weights(samples: np.ndarray, valid: np.ndarray, query: np.ndarray, k: int = DEFAULT_K,
                    eps: float = 1e-9) -> np.ndarray:
    """Continuous modified-Shepard weights (P, Q, M) of every sample for every query.

    ``samples`` (P, M, 4) embedded sample directions, ``valid`` (P, M) bool, ``query`` (P, Q, 4).
    Patches without any valid sample get all-zero weights.
    """
    d = _distances(samples, valid, query)
    P, Q, M = d.shape
    n_valid = valid.sum(axis=1)  # (P,)
    if M == 0:
        return np.zeros((P, Q, 0))
    kk = int(min(k, M))
    # R = distance to the (k+1)-th nearest valid sample; with ≤ k valid samples use a radius that covers
    # them all (their max distance plus a margin), which is still continuous in the query.
    srt = np.sort(d, axis=-1)
    if kk < M:
        R = srt[..., kk]
    else:
        R = np.full((P, Q), np.inf)
    finite_max = np.max(np.where(np.isfinite(srt), srt, -np.inf), axis=-1)
    few = ~np.isfinite(R)
    R = np.where(few, 2.0 * np.maximum(finite_max, 0.0) + 1.0, R)
    Rb = R[..., None]
    with np.errstate(invalid="ignore", divide="ignore"):
        w = (np.maximum(Rb - d, 0.0) / (Rb * np.maximum(d, eps))) ** 2
    w = np.where(np.isfinite(d), w, 0.0)
    # a query exactly on a sample: that sample alone
    exact = d <= eps
    any_exact = exact.any(axis=-1, keepdims=True)
    w = np.where(any_exact, exact.astype(float), w)
    s = w.sum(axis=-1, keepdims=True)
    w = np.where(s > 0, w / np.where(s > 0, s, 1.0), 0.0)
    w[n_valid == 0] = 0.0
    return w


def nearest_weights(samples: np.ndarray, valid: np.ndarray, query: np.ndarray) -> np.ndarray:
    """One-hot weights (P, Q, M) on the nearest valid sample (zeros where a patch has none)."""
    d = _distances(samples, valid, query)
    idx = np.argmin(d, axis=-1)
    w = np.zeros(d.shape)
    np.put_along_axis(w, idx[..., None], 1.0, axis=-1)
    w[valid.sum(axis=1) == 0] = 0.0
    return w


class DelaunayCache:
    """Per-patch Delaunay triangulations of the embedded valid samples, built on first use."""

    def __init__(self, samples: np.ndarray, valid: np.ndarray):
        self.samples = np.asarray(samples, dtype=np.float64)
        self.valid = np.asarray(valid, dtype=bool)
        self._tri: dict[int, object] = {}

    def get(self, p: int):
        if p not in self._tri:
            from scipy.spatial import Delaunay, QhullError

            idx = np.flatnonzero(self.valid[p])
            tri = None
            if idx.size >= 6:
                try:
                    tri = (Delaunay(self.samples[p, idx], qhull_options="QJ"), idx)
                except (QhullError, ValueError):
                    tri = None
            self._tri[p] = tri
        return self._tri[p]


def barycentric_weights(samples: np.ndarray, valid: np.ndarray, query: np.ndarray, triangulations,
                        k: int = DEFAULT_K) -> np.ndarray:
    """Barycentric weights (P, Q, M) inside each patch's triangulation, Shepard weights outside it.

    ``triangulations[p]`` is ``(scipy Delaunay, sample indices)`` for patch p or None (then Shepard only),
    e.g. from :meth:`DelaunayCache.get`.
    """
    w = shepard_weights(samples, valid, query, k)
    P, Q, M = w.shape
    for p in range(P):
        entry = triangulations[p]
        if entry is None:
            continue
        tri, idx = entry
        s = tri.find_simplex(query[p])
        inside = s >= 0
        if not inside.any():
            continue
        T = tri.transform[s[inside]]  # (n, 5, 4)
        b = np.einsum("nij,nj->ni", T[:, :4, :], query[p][inside] - T[:, 4, :])
        bary = np.concatenate([b, 1.0 - b.sum(axis=1, keepdims=True)], axis=1)
        bary = np.clip(bary, 0.0, None)
        bary /= np.maximum(bary.sum(axis=1, keepdims=True), 1e-12)
        rows = np.zeros((int(inside.sum()), M))
        verts = idx[tri.simplices[s[inside]]]  # (n, 5) sample indices
        np.put_along_axis(rows, verts, bary, axis=1)
        w[p, inside] = rows
    return w


def interpolate(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Σ_m weights[p, q, m] · values[p, m, …] → (P, Q, …)."""
    return np.einsum("pqm,pm...->pq...", weights, values)
