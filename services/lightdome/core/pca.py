"""Uncentred PCA to a tolerance (the paper's eigen-textures), pure numpy: exact SVD for small inputs, a
randomised range finder beyond :data:`EXACT_PCA_MAX` rows and columns. Used by :mod:`lightdome.core.btf`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_TOLERANCE = 0.01


@dataclass
class PCAResult:
    basis: np.ndarray  # (k, D) orthonormal rows
    coeffs: np.ndarray  # (M, k) coefficients of every input row
    rank: int
    rel_error: float  # ‖X − X_k‖ / ‖signal‖


EXACT_PCA_MAX = 64  # up to this many rows (or columns) the SVD is exact; beyond, randomised (linear in M)


def pca_to_tolerance(X: np.ndarray, signal_norm: float, tolerance: float = DEFAULT_TOLERANCE,
                     max_rank: int | None = None, measure: str = "energy") -> PCAResult:
    """Uncentred PCA of the rows of ``X`` (M, D) with the smallest rank meeting the tolerance.

    ``measure="energy"`` (default): the smallest k with ``Σ_{i>k} s_i² ≤ tolerance · signal_norm²`` — the
    squared approximation error is below ``tolerance`` of the signal's energy (the classical "99 % of the
    energy" rule). ``measure="rms"``: ``sqrt(Σ_{i>k} s_i²) ≤ tolerance · signal_norm`` (much stricter: at
    1 % it fits camera noise). Capped at ``max_rank``. Signs are fixed (largest |component| positive) so
    reruns give identical stores. ``rel_error`` is always the RMS ratio ‖X − X_k‖ / signal_norm.

    A full SVD costs O(M²·D) and made extraction and fitting grow faster than the number of images
    (288 images: 12× the SVD time of 72). Beyond :data:`EXACT_PCA_MAX` rows and columns the leading
    components come from a randomised range finder with power iterations (Halko, Martinsson & Tropp 2011),
    O(M·D·l) for l columns, widened until the tolerance is met with room to spare. The error is computed
    exactly for the basis it returns (‖X − X VᵀV‖² = ‖X‖² − ‖X Vᵀ‖²), so the tolerance holds as stated;
    at worst the rank is one higher than an exact SVD's. The random test matrix has a fixed seed.
    """
    if measure not in ("energy", "rms"):
        raise ValueError(f"unknown PCA error measure {measure!r}")
    X = np.asarray(X, dtype=np.float64)
    M, D = X.shape
    if M == 0 or not np.any(X):
        return PCAResult(np.zeros((0, D)), np.zeros((M, 0)), 0, 0.0)
    sig = max(signal_norm, 1e-12)
    limit = np.sqrt(tolerance) * sig if measure == "energy" else tolerance * sig
    n = min(M, D)
    cap = n if max_rank is None else min(max_rank, n)
    total = float(np.einsum("ij,ij->", X, X))
    if n <= EXACT_PCA_MAX:
        _, s, vt = np.linalg.svd(X, full_matrices=False)
        energy = s ** 2
    else:
        vt, energy = _randomised_components(X, total, limit, cap)
    captured = np.concatenate([[0.0], np.cumsum(energy)])
    tail = np.sqrt(np.maximum(total - captured, 0.0))  # tail[k] = error keeping k components
    below = np.flatnonzero(tail <= limit)
    k = min(int(below[0]) if below.size else len(tail) - 1, cap)
    basis = vt[:k]
    # deterministic signs
    idx = np.argmax(np.abs(basis), axis=1)
    signs = np.sign(basis[np.arange(k), idx])
    basis = basis * np.where(signs == 0, 1.0, signs)[:, None]
    coeffs = X @ basis.T
    return PCAResult(basis, coeffs, k, float(tail[k] / sig))


def _randomised_components(X: np.ndarray, total: float, limit: float, cap: int, oversample: int = 8,
                           power_iterations: int = 2, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal leading components (l, D) of ``X`` and the energy ‖X v_i‖² each captures, with l
    widened until the error bound is met by a rank at least ``oversample`` below l (or l reaches cap)."""
    M, D = X.shape
    n = min(M, D)
    rng = np.random.default_rng(seed)
    width = min(n, 8 + oversample)
    while True:
        Q = X @ rng.standard_normal((D, width))
        Q, _ = np.linalg.qr(Q)
        for _ in range(power_iterations):  # sharpen the spectrum's decay: (X Xᵀ)^q X Ω
            Q, _ = np.linalg.qr(X.T @ Q)
            Q, _ = np.linalg.qr(X @ Q)
        _, _, vt = np.linalg.svd(Q.T @ X, full_matrices=False)
        energy = np.sum((X @ vt.T) ** 2, axis=0)  # exact energy of each component found
        tail = total - np.cumsum(energy)
        met = np.flatnonzero(np.sqrt(np.maximum(tail, 0.0)) <= limit)
        need = int(met[0]) + 1 if met.size else width + 1
        if need + oversample <= width or width >= n or width >= cap + oversample:
            return vt, energy
        width = min(n, 2 * width, cap + oversample)
