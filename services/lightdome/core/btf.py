"""BTF maths of the paper, pure numpy: Phong regression, residual clamp, PCA to a tolerance (:mod:`.pca`), fill.

Shapes used throughout (one patch at a time):

* ``M`` samples (captured images), ``T = S*S`` texels, ``C = 3`` channels.
* ``Y``  (M, T, C) observed intensities in 8-bit units (float), ``W`` (M, T) bool: texel observed.
* ``dirs`` (M, 4): local θl, φl, θv, φv in degrees in the patch frame (n = +z of the frame).

Phong (per texel and channel, p per patch)::

    I = kd · max(n·l, 0) · D + ks · S ,   S = max(r·v, 0)^p ,   r = mirror of l about n

with D = 1 (Lambert) or another diffuse model's shape and S Phong's lobe or another specular lobe (each
described once, in :mod:`lightdome.core.reflectance`: the candidates a patch may pick).

kd and ks are found by linear least squares for every candidate exponent (and diffuse model) (ks per texel, or one per patch
shared by its texels); the patch keeps the exponent with the smallest total squared error; optionally
(``refit_outliers``) entries whose residual exceeds the clamp are dropped and Phong is fitted once more
without them. The residual ``Y - Phong`` is clamped to |r| ≤ clamp (larger values are
errors: background bleeding in at silhouette edges, noise) and compressed with an *uncentred* PCA (the
paper's eigen-textures): the smallest rank whose approximation error is below ``tolerance`` of the
signal, by default in energy: ``‖X − X_k‖_F² ≤ tolerance · ‖Y‖_F²`` over the observed entries.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import reflectance
from .pca import DEFAULT_TOLERANCE, pca_to_tolerance
from .reflectance import (
    DIFFUSE_MODELS,
    LOBES,
    Cosines,
    local_half_vector,
    phong_terms,
    view_cosines,
)

DEFAULT_EXPONENTS = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0)
DEFAULT_CLAMP = 80.0
DEFAULT_GGX_ALPHAS = reflectance.family("ggx").widths


def specular_term(lobe: int, p: float, rv, hv=None, nl=None, nv=None) -> np.ndarray:
    """The regressor of ks for the lobe ``lobe`` (:data:`LOBES`) of width ``p``: max(r·v, 0)^p from ``rv``,
    or a half-vector lobe from ``hv`` = (n·h, h_t, h_b), ``nl`` and ``nv`` (:func:`reflectance.specular`)."""
    nh, ht, hb = (None, None, None) if hv is None else hv
    return reflectance.specular(lobe, p, Cosines(nl=nl, rv=rv, nv=nv, nh=nh, ht=ht, hb=hb))


def phong_eval(kd: np.ndarray, ks: np.ndarray, p: float, dirs: np.ndarray,
               terms: tuple[np.ndarray, ...] | None = None, diffuse: int = 0, lobe: int = 0) -> np.ndarray:
    """Phong textures (M, T, C) for maps kd, ks (T, C), exponent p and sample directions (M, 4), or
    per-texel factors ``terms`` ((M, T) each: nl, rv and, for the coupled diffuse, nv, and for an
    anisotropic lobe n·h, h_t, h_b; see :func:`fit_phong`); ``diffuse`` indexes :data:`DIFFUSE_MODELS`,
    ``lobe`` :data:`LOBES`."""
    if terms is not None:
        nl0, rv = terms[0], terms[1]
        nv = terms[2] if len(terms) > 2 else None
        nl = reflectance.diffuse_term(diffuse, nl0, nv)
        sp = specular_term(lobe, p, rv, terms[3:6] if len(terms) >= 6 else None, nl0, nv)
        return nl[..., None] * kd[None] + sp[..., None] * ks[None]
    nl0, rv = phong_terms(dirs)
    nl = reflectance.diffuse_term(diffuse, nl0, view_cosines(dirs))
    sp = specular_term(lobe, p, rv, local_half_vector(dirs), nl0, view_cosines(dirs))
    return nl[:, None, None] * kd[None] + sp[:, None, None] * ks[None]


@dataclass
class PhongFit:
    kd: np.ndarray  # (T, C)
    ks: np.ndarray  # (T, C)
    p: float
    sse: float


def fit_phong(Y: np.ndarray, W: np.ndarray, dirs: np.ndarray,
              exponents=DEFAULT_EXPONENTS, bound_mask: np.ndarray | None = None,
              max_value: float = 510.0, terms: tuple[np.ndarray, np.ndarray] | None = None) -> PhongFit:
    """Least-squares kd, ks per texel and channel, p per patch (the exponent with the smallest error).

    Coefficients are kept non-negative: where the 2×2 system is singular, the highlight was never sampled or
    a coefficient comes out negative, only one term is fitted (kd alone, or ks alone if kd < 0). A specular
    term whose peak ``ks`` (its value at the mirror direction, r·v = 1) exceeds ``max_value`` (default
    2 × full scale) is not identifiable either — a highlight seen only on its flank, extrapolated to its
    peak — and gets kd alone: so a fit never explodes away from the samples (texels with ks of 1e4 made
    renders at new directions blow up). Texels never seen near a highlight (no sample of ``bound_mask``,
    default ``W``, with r·v > 0) get kd alone too.

    ``terms`` (optional): per-texel Phong factors (max(n·l,0), max(r·v,0)), each (M, T), with each texel's
    own normal and directions (``phong_normals = "texel"``); default: the patch's, from ``dirs``.
    One patch of :func:`fit_phong_batch`.
    """
    Y = np.asarray(Y, dtype=np.float64)
    M, T, _ = Y.shape
    nl, rv = _factors(np.asarray(dirs)[None], None if terms is None else (terms[0][None], terms[1][None]), T)
    kd, ks, p, sse = fit_phong_batch(Y[None].transpose(0, 2, 3, 1), np.asarray(W)[None].transpose(0, 2, 1),
                                     nl, rv, exponents,
                                     None if bound_mask is None else np.asarray(bound_mask)[None].transpose(0, 2, 1),
                                     max_value)
    return PhongFit(kd[0], ks[0], float(p[0]), float(sse[0]))


def _factors(dirs: np.ndarray, terms, T: int) -> tuple[np.ndarray, np.ndarray]:
    """Phong factors (B, T, M) (texel-major) from per-texel ``terms`` ((B, M, T) each) or, without them,
    the patch directions ``dirs`` (B, M, 4)."""
    if terms is not None:
        return tuple(np.ascontiguousarray(np.asarray(t, np.float64).transpose(0, 2, 1)) for t in terms[:2])
    nl, rv = phong_terms(dirs)
    B, M = nl.shape
    return np.broadcast_to(nl[:, None, :], (B, T, M)), np.broadcast_to(rv[:, None, :], (B, T, M))


def _half_vector_factors(dirs: np.ndarray, terms, T: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(n·h, h_t, h_b), each (B, T, M) texel-major, from ``terms[3:6]`` ((B, M, T) each) or ``dirs``
    (B, M, 4) (the patch frame: t = x, b = y, n = z)."""
    if terms is not None:
        if len(terms) < 6:
            raise ValueError("an anisotropic lobe needs terms = (nl, rv, nv, n·h, h_t, h_b)")
        return tuple(np.ascontiguousarray(np.asarray(t, np.float64).transpose(0, 2, 1)) for t in terms[3:6])
    B, M = np.shape(dirs)[:2]
    return tuple(np.broadcast_to(c[:, None, :], (B, T, M)) for c in local_half_vector(dirs))


@dataclass(frozen=True)
class FitSums:
    """The sums every candidate fit of the same observations (``Yt`` (B, T, C, M), ``Wt`` (B, T, M)) and
    diffuse regressor ``nlt`` (B, T, M) shares: computed once, not once per lobe and width tried."""

    Wb: np.ndarray
    Yw: np.ndarray  # Yt with the unobserved entries zeroed
    yy: np.ndarray  # (B, T, C) Σ_m y²
    nlw: np.ndarray  # nlt with the unobserved entries zeroed
    saa: np.ndarray  # (B, T) Σ_m nl²
    say: np.ndarray  # (B, T, C) Σ_m y·nl

    @classmethod
    def of(cls, Yt: np.ndarray, Wt: np.ndarray, nlt: np.ndarray, kd_support=0.0) -> FitSums:
        """``kd_support`` (scalar or (B,)): see :func:`kd_prior`; 0 fits every texel's kd on its own."""
        Yt = np.asarray(Yt, dtype=np.float64)
        Wb = np.asarray(Wt, dtype=bool)
        # W is 0/1, so with the unobserved entries zeroed in the factors every weighted sum is a plain one
        Yw = Yt * Wb[:, :, None, :]
        nlw = np.multiply(nlt, Wb)
        yy = np.einsum("btcm,btcm->btc", Yw, Yw)
        saa = np.einsum("btm,btm->bt", nlw, nlw)
        say = np.einsum("btcm,btm->btc", Yw, nlw)
        if np.any(np.asarray(kd_support) > 0):
            yy, saa, say = kd_prior(yy, saa, say, Wb.any(axis=2), kd_support)
        return cls(Wb, Yw, yy, nlw, saa, say)


def kd_prior(yy: np.ndarray, saa: np.ndarray, say: np.ndarray, observed: np.ndarray, support) -> tuple:
    """The sums with a prior on kd for texels whose diffuse regressor was seen too little to fix it.

    A texel observed only at grazing angles (n·l of 0.1 in one or two samples: the feet of the stuffed dog,
    seen over the platform's rim) gets kd = y / (n·l) from almost nothing: up to 4× white there, a white
    blob in every render from the front. A texel with Σ (n·l·D)² = ``saa`` below ``support`` (per patch,
    (B,) or scalar: in units of the regressor's own square, so 0.25 is one sample at n·l = ½) gets a
    pseudo-observation of weight ``support − saa`` at its patch's typical kd — the median over the patch's
    texels that reached the support (the pooled y·n·l / (n·l)² of all its texels where none did). That is
    ridge regression towards the patch: a well-seen texel is untouched, a barely seen one takes mostly the
    patch's kd, and every candidate fit built on these sums (both coefficients, ks shared or not, each lobe)
    sees the same prior. Unobserved texels (``observed`` False) get none (``fill`` gives them a look)."""
    support = np.broadcast_to(np.asarray(support, np.float64), saa.shape[:1])[:, None]  # (B, 1)
    lam = np.where(observed, np.maximum(support - saa, 0.0), 0.0)  # (B, T)
    if not lam.any():
        return yy, saa, say
    est = say / np.where(saa > 1e-12, saa, 1.0)[..., None]  # (B, T, C) each texel's own kd
    typical = say.sum(axis=1) / np.maximum(saa.sum(axis=1), 1e-12)[:, None]  # (B, C) pooled
    good = observed & (saa >= support)
    for b in np.flatnonzero(good.any(axis=1) & lam.any(axis=1)):
        typical[b] = np.median(est[b, good[b]], axis=0)
    typical = np.maximum(typical, 0.0)[:, None, :]
    return (yy + lam[..., None] * typical ** 2, saa + lam, say + lam[..., None] * typical)


def fit_phong_batch(Yt: np.ndarray, Wt: np.ndarray, nlt: np.ndarray, rvt: np.ndarray, exponents=DEFAULT_EXPONENTS,
                    bound_mask: np.ndarray | None = None, max_value: float = 510.0, ks_per: str = "texel",
                    sums: FitSums | None = None, kd_support=0.0):
    """:func:`fit_phong` for B patches at once, in texel-major layout: ``Yt`` (B, T, C, M), ``Wt``
    (B, T, M) bool, ``nlt``, ``rvt`` (B, T, M) Phong factors, ``bound_mask`` (B, T, M). Returns kd, ks
    (B, T, C), p (B,) and the total squared error (B,) of each patch.

    Samples are the last axis so that the projections of the observations on the regressors of every
    exponent are one batched matrix product ((C, M) · (M, 1 + E) per texel).

    ``ks_per="patch"``: one specular coefficient per patch and channel, shared by its texels, with kd per
    texel (the least-squares optimum of both, in closed form). A sharp highlight is seen by a texel in
    few samples, if any; a per-texel ks is fitted to those few (or to none) and predicts new directions
    badly, where a shared ks pools every texel's view of the lobe (leave-out error on the simulated can:
    −10 to −14 %). The stored maps keep their shape: ks is the same at every texel of the patch.

    ``sums``: :meth:`FitSums.of` (Yt, Wt, nlt), when several fits share them (the lobes tried in turn).
    ``kd_support``: the prior on barely seen texels' kd (:func:`kd_prior`), where ``sums`` is not given.
    """
    if ks_per not in ("texel", "patch"):
        raise ValueError(f"ks_per must be 'texel' or 'patch', not {ks_per!r}")
    if sums is None:
        sums = FitSums.of(Yt, Wt, nlt, kd_support)
    Wb, Yw, yy, nlw, saa, say = sums.Wb, sums.Yw, sums.yy, sums.nlw, sums.saa, sums.say
    B = Yw.shape[0]
    # Σ W·nl·b = Σ nlw·bw, Σ W·b² = Σ bw², Σ W·b·y = Σ bw·y, with bw = (W·rv)^p
    E = len(exponents)
    # every regressor in one preallocated (B, T, E, M) array: temporaries of this size cost more in
    # page faults than in arithmetic
    A = np.empty(Wb.shape[:2] + (E, Wb.shape[2]))
    rvw = np.multiply(rvt, Wb)
    p_prev = None
    for e, p in enumerate(exponents):
        if p_prev is not None and p == 2 * p_prev:  # the default exponents double: square the previous
            np.multiply(A[:, :, e - 1], A[:, :, e - 1], out=A[:, :, e])
        elif p == 1:  # a lobe's own regressor (fitted at "exponent" 1): pow() would only copy it, slowly
            A[:, :, e] = rvw
        else:
            np.power(rvw, p, out=A[:, :, e])
        p_prev = p
    # (B, T, C, E): Σ_m y·b_e; one batched product for several exponents, einsum's loop for one
    proj = np.einsum("btcm,btm->btc", Yw, A[:, :, 0])[..., None] if E == 1 else np.matmul(Yw, A.transpose(0, 1, 3, 2))
    # largest specular factor each texel was seen at (b = rv^p is monotonic in rv, so its max is rv_max^p)
    rv_seen = np.max(rvw if bound_mask is None else np.where(np.asarray(bound_mask, bool), rvt, 0.0), axis=2)
    best_kd = best_ks = None
    best_p = np.zeros(B)
    best_sse = np.full(B, np.inf)
    for e, p in enumerate(exponents):
        bw = A[:, :, e]
        sab = np.einsum("btm,btm->bt", nlw, bw)
        sbb = np.einsum("btm,btm->bt", bw, bw)
        sby = proj[..., e]
        det = saa * sbb - sab * sab
        # the specular term is only identifiable if some samples lie near the highlight and the two
        # regressors are not collinear; otherwise (or if a coefficient comes out negative) fit one term
        ok = (det > 1e-6 * np.maximum(saa * sbb, 1e-30)) & (sbb > 1e-6 * np.maximum(saa, 1e-30))
        kd_only = say / np.where(saa > 1e-12, saa, 1.0)[..., None] * (saa > 1e-12)[..., None]
        ok &= rv_seen ** p > 0
        if ks_per == "patch":
            kd, ks = _shared_ks(saa, sab, sbb, say, sby, ok, kd_only, max_value)
        else:
            safe = np.where(ok, det, 1.0)[..., None]
            kd = (sbb[..., None] * say - sab[..., None] * sby) / safe
            ks = (saa[..., None] * sby - sab[..., None] * say) / safe
            ks_only = sby / np.where(sbb > 1e-12, sbb, 1.0)[..., None] * (sbb > 1e-12)[..., None]
            two = ok[..., None] & (kd >= 0) & (ks >= 0) & (ks <= max_value)
            use_ks_only = ~two & (kd < 0) & ok[..., None] & (ks_only > 0) & (ks_only <= max_value)
            kd = np.where(two, kd, np.where(use_ks_only, 0.0, kd_only))
            ks = np.where(two, ks, np.where(use_ks_only, ks_only, 0.0))
        # SSE = yy - 2 kd say - 2 ks sby + kd² saa + 2 kd ks sab + ks² sbb
        sse = (yy - 2 * kd * say - 2 * ks * sby + kd * kd * saa[..., None]
               + 2 * kd * ks * sab[..., None] + ks * ks * sbb[..., None])
        total = np.sum(np.maximum(sse, 0.0), axis=(1, 2))
        # the first exponent wins ties (reruns and other block sizes give the same choice)
        better = total < best_sse - 1e-9 * np.maximum(total, 1.0)
        if best_kd is None:
            best_kd, best_ks = kd, ks
        else:
            best_kd = np.where(better[:, None, None], kd, best_kd)
            best_ks = np.where(better[:, None, None], ks, best_ks)
        best_p = np.where(better, float(p), best_p)
        best_sse = np.where(better, total, best_sse)
    assert best_kd is not None
    return best_kd, best_ks, best_p, best_sse


def _shared_ks(saa, sab, sbb, say, sby, ok, kd_only, max_value):
    """kd (B, T, C) per texel and ks (B, T, C), constant over each patch's texels, minimising the patch's
    squared error. With kd_t = (say_t − ks·sab_t) / saa_t eliminated, the error is a parabola in ks whose
    minimum is Σ_t (sby_t − sab_t·say_t/saa_t) / Σ_t (sbb_t − sab_t²/saa_t). Only texels whose specular
    regressor is identifiable (``ok``) count; the others get kd alone. ks is kept in [0, max_value] and kd
    non-negative."""
    seen = saa > 1e-12
    inv = np.where(seen, 1.0 / np.where(seen, saa, 1.0), 0.0)
    use = (ok & seen)[..., None]
    num = np.sum(np.where(use, sby - (sab * inv)[..., None] * say, 0.0), axis=1)  # (B, C)
    den = np.sum(np.where(ok & seen, sbb - sab * sab * inv, 0.0), axis=1)  # (B,)
    ks = np.where(den[:, None] > 1e-9, num / np.where(den > 1e-9, den, 1.0)[:, None], 0.0)
    ks = np.clip(ks, 0.0, max_value)[:, None, :]  # (B, 1, C)
    kd = np.where(use, (say - sab[..., None] * ks) * inv[..., None], kd_only)
    kd = np.maximum(kd, 0.0)
    return kd, np.where(use, np.broadcast_to(ks, kd.shape), 0.0)


def clamp_residual(R: np.ndarray, clamp: float | None) -> np.ndarray:
    """Residuals clipped to |r| ≤ clamp (None: unchanged)."""
    return R if clamp is None else np.clip(R, -clamp, clamp)


@dataclass
class PatchCompression:
    """Everything the store keeps for one patch, plus the figures of the paper's table."""

    kd: np.ndarray  # (T, C)
    ks: np.ndarray  # (T, C)
    p: float
    basis: np.ndarray  # (k, T, C)
    coeffs: np.ndarray  # (M, k), zero rows for samples that were not valid
    rank: int
    rank_no_clamp: int
    rank_pca_only: int
    rel_error: float  # reconstruction error vs observations (unclamped), relative to the signal
    rms_error: float  # RMS reconstruction error over observed entries, 8-bit units
    phong_rms: float  # RMS error of Phong alone
    n_clamped: int  # residual entries clamped
    diffuse: int = 0  # the patch's diffuse model, an index into DIFFUSE_MODELS
    lobe: int = 0  # the patch's specular lobe, an index into LOBES


def compress_patch(Y: np.ndarray, W: np.ndarray, valid: np.ndarray, dirs: np.ndarray, *,
                   clamp: float | None = DEFAULT_CLAMP, tolerance: float = DEFAULT_TOLERANCE,
                   max_rank: int | None = None, exponents=DEFAULT_EXPONENTS,
                   measure: str = "energy", terms: tuple[np.ndarray, np.ndarray] | None = None,
                   ks_per: str = "texel", refit_outliers: bool = True,
                   diffuse: tuple[str, ...] = ("lambert",), lobes: tuple[str, ...] = ("phong",),
                   widths: dict[str, tuple[float, ...]] | None = None,
                   kd_support: float = 0.0) -> PatchCompression:
    """Phong fit, clamp and PCA of one patch; also the ranks without clamping and with PCA alone.

    ``Y`` (M, T, C), ``W`` (M, T) texel observed, ``valid`` (M,) the sample counts for this patch,
    ``dirs`` (M, 4), ``terms`` optional per-texel Phong factors (see :func:`fit_phong`). Unobserved texels
    of a valid sample are treated as a zero residual (Phong there). One patch of :func:`compress_block`.
    """
    return compress_block(np.asarray(Y)[None], np.asarray(W)[None], np.asarray(valid)[None],
                          np.asarray(dirs)[None], clamp=clamp, tolerance=tolerance, max_rank=max_rank,
                          exponents=exponents, measure=measure,
                          terms=None if terms is None else tuple(t[None] for t in terms), ks_per=ks_per,
                          refit_outliers=refit_outliers, diffuse=diffuse, lobes=lobes, widths=widths,
                          kd_support=kd_support)[0]


def _adopt(better: np.ndarray, candidate: tuple, current: tuple) -> tuple:
    """Per patch, a candidate fit's values (kd, ks, width, error, lobe, regressor) where ``better`` (B,) says
    it wins, the current ones elsewhere (each broadcast along its own trailing axes)."""
    return tuple(np.where(better.reshape(better.shape + (1,) * (np.ndim(c) - 1)), n, c)
                 for n, c in zip(candidate, current, strict=True))


def compress_block(Y: np.ndarray, W: np.ndarray, valid: np.ndarray, dirs: np.ndarray, *,
                   clamp: float | None = DEFAULT_CLAMP, tolerance: float = DEFAULT_TOLERANCE,
                   max_rank: int | None = None, exponents=DEFAULT_EXPONENTS,
                   measure: str = "energy", terms: tuple[np.ndarray, np.ndarray] | None = None,
                   ks_per: str = "texel", refit_outliers: bool = True,
                   diffuse: tuple[str, ...] = ("lambert",), lobes: tuple[str, ...] = ("phong",),
                   widths: dict[str, tuple[float, ...]] | None = None,
                   kd_support: float = 0.0) -> list[PatchCompression]:
    """:func:`compress_patch` for B patches: ``Y`` (B, M, T, C), ``W`` (B, M, T), ``valid`` (B, M),
    ``dirs`` (B, M, 4), ``terms`` (B, M, T) each (nl, rv and, for the coupled diffuse, nv). The Phong fits
    run on the whole block at once; the PCA per patch. Patches without a valid sample get an empty
    result (rank 0, zero maps).

    ``diffuse``: the candidate diffuse models (names of :data:`DIFFUSE_MODELS`); each patch keeps the one
    whose best exponent gives the smaller squared error, the first on a tie (so ("lambert",) is plain
    Phong, the paper's model). ``lobes``: the families of :data:`reflectance.FAMILIES` to try, "phong"
    always; each other family's lobes (``"aniso"``: aniso_t and aniso_b, ``"ggx"``: ggx and ggx_schlick) at
    each of its widths (``widths[family]``, default :attr:`reflectance.Family.widths`), in registry order,
    with the patch's diffuse model and the family's rules (bound on ks, margin, censoring); the half-vector
    lobes need ``terms`` = (nl, rv, nv, n·h, h_t, h_b), or ``dirs``."""
    Y = np.asarray(Y)
    B, M, T, C = Y.shape
    valid = np.asarray(valid, dtype=bool)
    seen = valid.any(axis=0)
    if 0 < seen.sum() < M:
        # a sample that no patch of the block counts adds nothing to any sum of the fits or the PCA: fit
        # without it (a side patch of the can is valid in a quarter of the frames: the fits took 2.5× as
        # long with all of them), then give the coefficients their rows back
        out = compress_block(Y[:, seen], np.asarray(W)[:, seen], valid[:, seen], np.asarray(dirs)[:, seen],
                             clamp=clamp, tolerance=tolerance, max_rank=max_rank, exponents=exponents,
                             measure=measure, terms=None if terms is None else tuple(np.asarray(t)[:, seen] for t in terms),
                             ks_per=ks_per, refit_outliers=refit_outliers, diffuse=diffuse, lobes=lobes,
                             widths=widths, kd_support=kd_support)
        for pc in out:
            coeffs = np.zeros((M, pc.rank))
            coeffs[seen] = pc.coeffs
            pc.coeffs = coeffs
        return out
    models = [DIFFUSE_MODELS.index(m) if m in DIFFUSE_MODELS else -1 for m in diffuse]
    if not models or min(models) < 0:
        raise ValueError(f"diffuse models must be a non-empty subset of {DIFFUSE_MODELS}, not {diffuse!r}")
    # texel-major layout (B, T, C, M): samples last, see fit_phong_batch
    Yt = np.ascontiguousarray(Y.transpose(0, 2, 3, 1), dtype=np.float64)
    Wt = np.ascontiguousarray((np.asarray(W, dtype=bool) & valid[..., None]).transpose(0, 2, 1))
    nl_lambert, rvt = _factors(np.asarray(dirs, np.float64), terms, T)
    nvt = None
    if terms is None:
        nvt = np.broadcast_to(view_cosines(dirs)[:, None, :], (B, T, M))
    elif len(terms) > 2:
        nvt = np.asarray(terms[2], np.float64).transpose(0, 2, 1)
    kd = ks = None
    p = best_sse = np.zeros(B)
    model = np.full(B, models[0], np.int64)
    regressors = {mi: reflectance.diffuse_term(mi, nl_lambert, nvt) for mi in models}  # kd's, per model
    # kd_prior's support in units of each model's regressor head-on (n·l = n·v = 1) squared
    head = np.array([float(reflectance.diffuse_term(mi, np.ones(1), np.ones(1))[0]) ** 2
                     for mi in range(len(DIFFUSE_MODELS))])
    for mi in models:
        kd_m, ks_m, p_m, sse_m = fit_phong_batch(Yt, Wt, regressors[mi], rvt, exponents, ks_per=ks_per,
                                                 kd_support=kd_support * head[mi])
        if kd is None:
            kd, ks, p, best_sse = kd_m, ks_m, p_m, sse_m
            continue
        better = sse_m < best_sse - 1e-9 * np.maximum(best_sse, 1.0)
        kd = np.where(better[:, None, None], kd_m, kd)
        ks = np.where(better[:, None, None], ks_m, ks)
        p, best_sse = np.where(better, p_m, p), np.where(better, sse_m, best_sse)
        model = np.where(better, mi, model)
    # each patch's own diffuse regressor from here on (prediction, refit, PCA)
    nlt = nl_lambert
    for mi in set(model.tolist()) - {reflectance.diffuse_index("lambert")}:
        nlt = np.where((model == mi)[:, None, None], regressors[mi], nlt)
    lobe = np.zeros(B, np.int64)
    spec = rvt ** p[:, None, None]  # (B, T, M) each patch's specular regressor
    names = reflectance.FAMILY_NAMES
    bad = set(lobes) - set(names)
    if bad:
        raise ValueError(f"lobes must be among {', '.join(map(repr, names[:-1]))} and {names[-1]!r}, "
                         f"not {sorted(bad)}")
    families = [f for f in reflectance.FAMILIES[1:] if f.name in lobes]  # [0] is Phong's, fitted above
    needs = {n for f in families for li in f.members for n in reflectance.lobe(li).needs}
    hv = _half_vector_factors(dirs, terms, T) if needs & {"nh", "ht", "hb"} else (None, None, None)
    cos = Cosines(nl=nl_lambert, rv=rvt, nv=nvt, nh=hv[0], ht=hv[1], hb=hv[2])

    def predict(kd, ks, nlt, spec):
        return nlt[:, :, None, :] * kd[..., None] + spec[:, :, None, :] * ks[..., None]

    # clipped observations (terms[6], from the extraction) are lower bounds: a censored family's lobe (GGX)
    # is fitted without them and scored with them censored (only a prediction below the clipped value is
    # an error), against the other lobes scored the same way
    sat = None
    if terms is not None and len(terms) > 6:
        sat = np.ascontiguousarray(np.asarray(terms[6], bool).transpose(0, 2, 1)) & Wt
        sat = sat if sat.any() else None

    def censored_sse(kd, ks, spec):
        err = Yt - predict(kd, ks, nlt, spec)
        err *= Wt[:, :, None, :]
        np.maximum(err, 0.0, out=err, where=sat[:, :, None, :])
        return np.einsum("btcm,btcm->b", err, err)

    if sat is not None:
        # the clipped entries, few: a censored candidate's error is its fit's own (closed-form) error over
        # the other observations plus theirs, computed where they are only
        sb, st, sm = np.nonzero(sat)
        y_sat, nl_sat = Yt[sb, st, :, sm], nlt[sb, st, sm]

        def sat_sse(kd, ks, spec):
            err = np.maximum(y_sat - kd[sb, st] * nl_sat[:, None] - ks[sb, st] * spec[sb, st, sm][:, None], 0.0)
            return np.bincount(sb, weights=np.einsum("nc,nc->n", err, err), minlength=B)

    support = kd_support * head[model]  # (B,) each patch's, for its diffuse model
    sums = {False: FitSums.of(Yt, Wt, nlt, support)}
    if sat is not None:
        sums[True] = FitSums.of(Yt, Wt & ~sat, nlt, support)
    widths = widths or {}
    for fam in families:
        censor = fam.censored and sat is not None
        score = censored_sse(kd, ks, spec) if censor else best_sse
        for li in fam.members:
            for w in widths.get(fam.name, fam.widths):
                S = reflectance.specular(li, float(w), cos)
                kd_m, ks_m, _, sse_m = fit_phong_batch(Yt, sums[censor].Wb, nlt, S, (1.0,),
                                                       max_value=fam.max_value, ks_per=ks_per,
                                                       sums=sums[censor])
                if censor:
                    sse_m = sse_m + sat_sse(kd_m, ks_m, S)
                # against another family's lobe it must win by its margin, among its own the smaller error
                bar = score if fam.margin is None else np.where(np.isin(lobe, fam.members), score,
                                                                 fam.margin * score)
                better = sse_m < bar - 1e-9 * np.maximum(bar, 1.0)
                if better.any():
                    kd, ks, p, score, lobe, spec = _adopt(better, (kd_m, ks_m, float(w), sse_m, li, S),
                                                          (kd, ks, p, score, lobe, spec))
        if not censor:
            best_sse = score

    mask = Wt[:, :, None, :]
    pred = predict(kd, ks, nlt, spec)
    # a censored lobe's prediction above a clipped observation is no error (the residual there is zero)
    fams = [reflectance.family_of(i) for i in range(len(LOBES))]
    censored = np.array([f.censored for f in fams])
    cens = None if sat is None else (sat & censored[lobe][:, None, None])[:, :, None, :]
    R0 = np.where(mask, Yt - pred, 0.0)  # plain least squares, for the "no clamp" figure
    if cens is not None:
        R0 = np.where(cens & (R0 < 0), 0.0, R0)
    if clamp is not None and refit_outliers:
        # residuals beyond the clamp are errors, not appearance: refit Phong without them, where enough
        # entries remain (at least half of the observed ones); Phong patches choose their exponent again,
        # others keep lobe and width (Family.refit: anisotropic ones refit kd and ks, GGX keeps its fit)
        inl = Wt & (np.abs(R0).max(axis=2) <= clamp)
        refit = inl.sum(axis=(1, 2)) >= 0.5 * Wt.sum(axis=(1, 2))
        mode = np.array([f.refit for f in fams])[lobe]
        r_ph, r_an = refit & (mode == "exponent"), refit & (mode == "coefficients")
        if r_ph.any():
            kd2, ks2, p2, _ = fit_phong_batch(Yt[r_ph], inl[r_ph], nlt[r_ph], rvt[r_ph], exponents,
                                              bound_mask=Wt[r_ph], ks_per=ks_per, kd_support=support[r_ph])
            kd[r_ph], ks[r_ph], p[r_ph] = kd2, ks2, p2
            spec[r_ph] = rvt[r_ph] ** p2[:, None, None]
        if r_an.any():
            kd2, ks2, _, _ = fit_phong_batch(Yt[r_an], inl[r_an], nlt[r_an], spec[r_an], (1.0,),
                                             bound_mask=Wt[r_an], ks_per=ks_per, kd_support=support[r_an])
            kd[r_an], ks[r_an] = kd2, ks2
        if refit.any():
            pred[refit] = predict(kd[refit], ks[refit], nlt[refit], spec[refit])
    R = np.where(mask, Yt - pred, 0.0)
    if cens is not None:
        R = np.where(cens & (R < 0), 0.0, R)
    Rc = clamp_residual(R, clamp)
    Yobs = np.where(mask, Yt, 0.0)
    out = []
    for b in range(B):
        rows = np.flatnonzero(valid[b])

        def samples(a, rows=rows):  # (T, C, M) → rows = samples, columns = t·C + c
            return a[:, :, rows].reshape(T * C, len(rows)).T

        signal = float(np.sqrt(np.sum(Yobs[b] ** 2)))
        pca = pca_to_tolerance(samples(Rc[b]), signal, tolerance, max_rank, measure)
        pca_nc = pca_to_tolerance(samples(R0[b]), signal, tolerance, max_rank, measure)
        pca_only = pca_to_tolerance(samples(Yobs[b]), signal, tolerance, max_rank, measure)
        coeffs = np.zeros((M, pca.rank))
        coeffs[rows] = pca.coeffs
        recon = pred[b] + (coeffs @ pca.basis).T.reshape(T, C, M)
        err = np.where(mask[b], Yt[b] - recon, 0.0)
        n_obs = max(int(Wt[b].sum()) * C, 1)
        out.append(PatchCompression(
            kd=kd[b], ks=ks[b], p=float(p[b]), basis=pca.basis.reshape(pca.rank, T, C), coeffs=coeffs,
            rank=pca.rank, rank_no_clamp=pca_nc.rank, rank_pca_only=pca_only.rank,
            rel_error=float(np.sqrt(np.sum(err ** 2)) / max(signal, 1e-12)),
            rms_error=float(np.sqrt(np.sum(err ** 2) / n_obs)),
            phong_rms=float(np.sqrt(np.sum(R[b] ** 2) / n_obs)),
            n_clamped=int(np.sum(np.abs(R[b]) > clamp)) if clamp is not None else 0,
            diffuse=int(model[b]), lobe=int(lobe[b]),
        ))
    return out


def reconstruct(kd, ks, p, dirs, basis, coeffs, mean=None, terms=None, diffuse: int = 0,
                lobe: int = 0) -> np.ndarray:
    """Texture(s) of a patch: Phong + mean + Σ_k coeffs·basis.

    ``kd``, ``ks`` (..., C) texel maps (any texel shape), ``dirs`` (4,) or (M, 4), ``basis`` (K, ...same
    as kd), ``coeffs`` (K,) or (M, K). ``terms``: per-texel Phong factors (nl, rv[, nv]), each (M, ...texel
    shape) (stores with per-texel normals; n·h, h_t, h_b after them for an anisotropic lobe), instead of
    the patch's from ``dirs``; ``diffuse`` the patch's diffuse model (:data:`DIFFUSE_MODELS`), ``lobe`` its
    specular lobe (:data:`LOBES`). Returns the texture(s) in 8-bit units (float, not clipped).
    """
    dirs = np.asarray(dirs, dtype=np.float64)
    single = dirs.ndim == 1
    dirs2 = dirs[None] if single else dirs
    coeffs2 = np.atleast_2d(np.asarray(coeffs, dtype=np.float64))
    kd = np.asarray(kd, np.float64)
    ks = np.asarray(ks, np.float64)
    if terms is None:
        nl, rv = phong_terms(dirs2)
        extra = (slice(None),) + (None,) * kd.ndim
        sp = specular_term(lobe, p, rv, local_half_vector(dirs2), nl, view_cosines(dirs2))[extra]
        nl = reflectance.diffuse_term(diffuse, nl, view_cosines(dirs2))[extra]
    else:
        t3 = [np.asarray(t, np.float64)[..., None] for t in terms]
        nv = t3[2] if len(t3) > 2 else None
        nl = reflectance.diffuse_term(diffuse, t3[0], nv)
        sp = specular_term(lobe, p, t3[1], t3[3:6] if len(t3) >= 6 else None, t3[0], nv)
    out = nl * kd[None] + sp * ks[None]
    basis = np.asarray(basis, np.float64)
    if basis.shape[0]:
        out = out + np.tensordot(coeffs2[:, :basis.shape[0]], basis, axes=(1, 0))
    if mean is not None:
        out = out + np.asarray(mean, np.float64)[None]
    return out[0] if single else out


def fill_from_neighbours(valid: np.ndarray, neighbours: list[np.ndarray], bases: list[np.ndarray],
                         coeffs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Coefficients for samples a patch never saw, from the residual textures of its neighbours.

    ``valid`` (P, M), ``neighbours[p]`` indices of patch p's neighbours, ``bases[p]`` (k_p, D) its
    orthonormal eigen-textures (flattened), ``coeffs`` (P, M, K), or per patch (M, k) with k ≥ k_p (a
    list: the padding beyond each patch's rank, most of a (P, M, K) array, need not be in memory). For an
    invalid (p, m), the residual textures of the neighbours that saw sample m are averaged and projected
    onto p's basis. Only valid neighbour samples are used, so running it twice gives the same result.
    Returns (coeffs of the same layout, float64; filled).
    """
    P, M = valid.shape
    if isinstance(coeffs, np.ndarray):
        out = np.array(coeffs, dtype=np.float64, copy=True)
    else:
        out = [np.array(c, dtype=np.float64, copy=True) for c in coeffs]
    filled = np.zeros((P, M), dtype=bool)
    for p in range(P):
        kp = bases[p].shape[0]
        missing = np.flatnonzero(~valid[p])
        if missing.size == 0 or kp == 0:
            continue
        for m in missing:
            acc, n = None, 0
            for q in neighbours[p]:
                if not valid[q, m] or bases[q].shape[0] == 0:
                    continue
                tex = coeffs[q][m, :bases[q].shape[0]] @ bases[q]
                acc = tex if acc is None else acc + tex
                n += 1
            if n:
                out[p][m, :kp] = bases[p] @ (acc / n)
                filled[p, m] = True
    return out, filled
