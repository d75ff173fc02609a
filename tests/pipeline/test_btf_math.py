"""Unit tests of the pure BTF maths (lightdome.core.btf) on synthetic data with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from lightdome.core import btf, reflectance


def _dirs(M, rng):
    return np.stack([rng.uniform(0, 70, M), rng.uniform(-180, 180, M), rng.uniform(0, 70, M),
                     rng.uniform(-180, 180, M)], -1)


def test_phong_fit_recovers_known_coefficients_and_exponent():
    rng = np.random.default_rng(1)
    M, T, C = 60, 9, 3
    dirs = _dirs(M, rng)
    kd = rng.uniform(50, 200, (T, C))
    ks = rng.uniform(20, 80, (T, C))
    Y = btf.phong_eval(kd, ks, 16.0, dirs)
    fit = btf.fit_phong(Y, np.ones((M, T), bool), dirs)
    assert fit.p == 16.0
    np.testing.assert_allclose(fit.kd, kd, rtol=1e-6)
    np.testing.assert_allclose(fit.ks, ks, rtol=1e-5)


def test_phong_fit_ignores_unobserved_entries():
    rng = np.random.default_rng(2)
    M, T, C = 50, 4, 3
    dirs = _dirs(M, rng)
    kd, ks = np.full((T, C), 120.0), np.full((T, C), 30.0)
    Y = btf.phong_eval(kd, ks, 8.0, dirs)
    W = rng.random((M, T)) > 0.3
    Y[~W] = 255.0  # garbage where unobserved
    fit = btf.fit_phong(Y, W, dirs)
    np.testing.assert_allclose(fit.kd, kd, rtol=1e-6)


def test_a_highlight_seen_only_on_its_flank_does_not_explode():
    """r·v ≤ 0.3 at every sample: a huge ks would fit there and blow up at the mirror direction. The fit
    keeps 0 ≤ ks ≤ 510 (2 × full scale), so the Phong term stays bounded at every direction."""
    rng = np.random.default_rng(3)
    M, T, C = 40, 4, 3
    dirs = _dirs(M, rng)
    nl, rv = btf.phong_terms(dirs)
    flank = rv < 0.3
    p = 32.0
    Y = (nl[:, None, None] * 80.0 + (rv ** p)[:, None, None] * 5e6) * np.ones((1, T, C))  # ks = 5e6
    fit = btf.fit_phong(Y, np.broadcast_to(flank[:, None], (M, T)), dirs, exponents=(p,))
    assert np.all(fit.ks >= 0) and np.all(fit.ks <= 510.0)
    mirror = np.array([[30.0, 0.0, 30.0, 180.0]])  # v = r: r·v = 1
    assert np.all(btf.phong_eval(fit.kd, fit.ks, fit.p, mirror) <= 510.0 + fit.kd.max())


def test_per_texel_phong_terms_equal_to_the_patch_terms_give_the_same_fit():
    rng = np.random.default_rng(4)
    M, T, C = 50, 6, 3
    dirs = _dirs(M, rng)
    kd, ks = rng.uniform(50, 200, (T, C)), rng.uniform(20, 80, (T, C))
    Y = btf.phong_eval(kd, ks, 8.0, dirs)
    nl, rv = btf.phong_terms(dirs)
    terms = (np.repeat(nl[:, None], T, 1), np.repeat(rv[:, None], T, 1))
    a = btf.fit_phong(Y, np.ones((M, T), bool), dirs)
    b = btf.fit_phong(Y, np.ones((M, T), bool), dirs, terms=terms)
    assert a.p == b.p == 8.0
    np.testing.assert_allclose(b.kd, a.kd, rtol=1e-9)
    np.testing.assert_allclose(btf.phong_eval(b.kd, b.ks, b.p, dirs, terms), Y, atol=1e-6)
    # a texel lit more obliquely than the patch centre: its own terms recover its own coefficients
    terms2 = (terms[0] * np.linspace(0.6, 1.0, T)[None], terms[1])
    Y2 = btf.phong_eval(kd, ks, 8.0, dirs, terms2)
    c = btf.fit_phong(Y2, np.ones((M, T), bool), dirs, terms=terms2)
    np.testing.assert_allclose(c.kd, kd, rtol=1e-6)


def test_clamp_limits_residuals():
    r = np.array([-100.0, -10.0, 0.0, 39.0, 41.0])
    np.testing.assert_array_equal(btf.clamp_residual(r, 40), [-40, -10, 0, 39, 40])
    assert btf.clamp_residual(r, None) is r


def test_pca_rank_meets_tolerance_and_is_minimal():
    rng = np.random.default_rng(3)
    M, D = 40, 100
    X = rng.normal(size=(M, 3)) @ rng.normal(size=(3, D)) * 10 + rng.normal(size=(M, D)) * 0.01
    signal = float(np.linalg.norm(X)) * 5
    res = btf.pca_to_tolerance(X, signal, 0.01)
    assert res.rank <= 3
    approx = res.coeffs @ res.basis
    assert np.linalg.norm(X - approx) <= 0.01 * signal
    if res.rank > 0:  # one fewer component would not meet the tolerance
        fewer = res.coeffs[:, :-1] @ res.basis[:-1]
        assert np.linalg.norm(X - fewer) > 0.01 * signal
    np.testing.assert_allclose(res.basis @ res.basis.T, np.eye(res.rank), atol=1e-9)


def test_compress_patch_clamping_saves_components_on_outliers():
    rng = np.random.default_rng(4)
    M, S, C = 48, 6, 3
    T = S * S
    dirs = _dirs(M, rng)
    kd = rng.uniform(60, 180, (T, C))
    ks = rng.uniform(10, 60, (T, C))
    Y = btf.phong_eval(kd, ks, 32.0, dirs) + rng.normal(0, 0.5, (M, T, C))
    # sparse large outliers (background bleeding at an edge)
    idx = rng.random((M, T)) < 0.04
    Y[idx] += 150
    W = np.ones((M, T), bool)
    res = btf.compress_patch(Y, W, np.ones(M, bool), dirs, clamp=40, tolerance=0.01)
    assert res.rank <= res.rank_no_clamp
    assert res.n_clamped > 0
    rec = btf.reconstruct(res.kd, res.ks, res.p, dirs, res.basis, res.coeffs)
    clean = btf.phong_eval(kd, ks, 32.0, dirs)
    # away from the outliers the reconstruction is close to the clean signal
    err = np.abs(rec.reshape(M, T, C) - clean)[~idx]
    assert np.median(err) < 3.0


def test_fill_from_neighbours_projects_neighbour_textures():
    rng = np.random.default_rng(5)
    D, M, K = 12, 5, 2
    basis = np.linalg.qr(rng.normal(size=(D, K)))[0].T  # shared orthonormal basis
    coeffs = rng.normal(size=(2, M, K))
    valid = np.ones((2, M), bool)
    valid[0, 3] = False
    out, filled = btf.fill_from_neighbours(valid, [np.array([1]), np.array([0])], [basis, basis], coeffs)
    assert filled[0, 3] and filled.sum() == 1
    np.testing.assert_allclose(out[0, 3], coeffs[1, 3])
    # idempotent: filling again from the same valid samples gives the same coefficients
    out2, _ = btf.fill_from_neighbours(valid, [np.array([1]), np.array([0])], [basis, basis], out)
    np.testing.assert_allclose(out2, out)


def test_fill_from_neighbours_takes_each_patchs_coefficients_cut_to_its_rank():
    """The fill stage passes (M, rank) per patch instead of the padded (P, M, K): the same result."""
    rng = np.random.default_rng(6)
    D, M, K = 12, 6, 4
    ranks = [2, 3, 0]
    bases = [np.linalg.qr(rng.normal(size=(D, K)))[0].T[:k] for k in ranks]
    coeffs = rng.normal(size=(3, M, K))
    valid = rng.random((3, M)) > 0.4
    nb = [np.array([1, 2]), np.array([0, 2]), np.array([0, 1])]
    padded, filled = btf.fill_from_neighbours(valid, nb, bases, coeffs)
    ragged, filled2 = btf.fill_from_neighbours(valid, nb, bases, [coeffs[p, :, :k] for p, k in enumerate(ranks)])
    assert filled.any() and np.array_equal(filled, filled2)
    for p, k in enumerate(ranks):
        assert ragged[p].shape == (M, k)
        np.testing.assert_array_equal(ragged[p], padded[p, :, :k])


def _low_rank(M, D, rank, noise, rng):
    U = rng.normal(size=(M, rank)) * np.geomspace(100, 5, rank)
    return U @ np.linalg.qr(rng.normal(size=(D, rank)))[0].T + rng.normal(0, noise, (M, D))


def test_randomised_pca_meets_the_tolerance_with_the_exact_rank():
    # beyond EXACT_PCA_MAX samples the components come from a randomised range finder: the tolerance
    # still holds exactly for the basis returned, the rank is the exact SVD's (or at most one more), and
    # reruns give the same basis
    rng = np.random.default_rng(5)
    X = _low_rank(288, 588, 6, 0.5, rng)
    signal = float(np.linalg.norm(X))
    s = np.linalg.svd(X, compute_uv=False)
    tail = np.sqrt(np.append(np.cumsum((s ** 2)[::-1])[::-1], 0.0))
    for tol in (0.01, 0.001, 1e-4):
        exact_rank = int(np.argmax(tail <= np.sqrt(tol) * signal))
        r = btf.pca_to_tolerance(X, signal, tol)
        assert exact_rank <= r.rank <= exact_rank + 1
        err = np.linalg.norm(X - r.coeffs @ r.basis)
        assert err <= np.sqrt(tol) * signal * (1 + 1e-9)
        np.testing.assert_allclose(err / signal, r.rel_error, rtol=1e-6)
        np.testing.assert_allclose(r.basis @ r.basis.T, np.eye(r.rank), atol=1e-10)
        again = btf.pca_to_tolerance(X, signal, tol)
        np.testing.assert_array_equal(again.basis, r.basis)


def test_the_max_rank_caps_the_randomised_pca():
    rng = np.random.default_rng(6)
    X = rng.normal(size=(200, 300))  # full rank: the tolerance needs far more than the cap
    r = btf.pca_to_tolerance(X, float(np.linalg.norm(X)), 1e-4, max_rank=20)
    assert r.rank == 20


def test_a_block_is_compressed_as_its_patches_one_by_one():
    # compress_block fits a block of patches at once; each patch must come out as if compressed alone
    rng = np.random.default_rng(7)
    B, M, T, C = 4, 40, 9, 3
    dirs = np.stack([_dirs(M, rng) for _ in range(B)])
    kd = rng.uniform(50, 200, (B, T, C))
    ks = rng.uniform(10, 60, (B, T, C))
    Y = np.stack([btf.phong_eval(kd[b], ks[b], [8.0, 32.0, 2.0, 16.0][b], dirs[b]) for b in range(B)])
    Y += rng.normal(0, 2.0, Y.shape)
    Y[1, :5] += 150.0  # outliers (beyond the default clamp) in one patch: it is refitted without them, the others are not
    W = rng.random((B, M, T)) > 0.2
    valid = rng.random((B, M)) > 0.1
    block = btf.compress_block(Y, W, valid, dirs, max_rank=8)
    for b in range(B):
        one = btf.compress_patch(Y[b], W[b], valid[b], dirs[b], max_rank=8)
        assert block[b].p == one.p and block[b].rank == one.rank
        np.testing.assert_allclose(block[b].kd, one.kd, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(block[b].ks, one.ks, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(block[b].rms_error, one.rms_error, rtol=1e-9)
    assert [pc.p for pc in block] == [8.0, 32.0, 2.0, 16.0]


def test_each_patch_keeps_the_diffuse_model_its_observations_follow():
    """Patches rendered with the coupled diffuse come out coupled with their kd, ks and exponent; Lambert
    patches stay Lambert; with ("lambert",) every patch is Lambert (the paper's model)."""
    rng = np.random.default_rng(11)
    B, M, T, C = 4, 60, 9, 3
    dirs = np.stack([_dirs(M, rng) for _ in range(B)])
    kd = rng.uniform(50, 200, (B, T, C))
    ks = rng.uniform(10, 60, (B, T, C))
    truth = [1, 0, 1, 0]
    Y = np.stack([btf.phong_eval(kd[b], ks[b], 16.0, dirs[b], diffuse=truth[b]) for b in range(B)])
    Y += rng.normal(0, 0.5, Y.shape)
    W, valid = np.ones((B, M, T), bool), np.ones((B, M), bool)
    both = btf.compress_block(Y, W, valid, dirs, max_rank=4, diffuse=("lambert", "coupled"))
    assert [pc.diffuse for pc in both] == truth
    for b, pc in enumerate(both):
        assert pc.p == 16.0
        np.testing.assert_allclose(pc.kd, kd[b], rtol=0.02)
        # what the store keeps reconstructs the observations with the patch's own model
        rec = btf.reconstruct(pc.kd, pc.ks, pc.p, dirs[b], pc.basis, pc.coeffs, diffuse=pc.diffuse)
        assert np.sqrt(np.mean((rec - Y[b]) ** 2)) < 1.0
    lam = btf.compress_block(Y, W, valid, dirs, max_rank=4)
    assert [pc.diffuse for pc in lam] == [0, 0, 0, 0]
    assert lam[0].phong_rms > 3 * both[0].phong_rms  # Lambert cannot follow the coupled patch
    # the shape: 1 facing lamp and camera, darker towards grazing light or view, symmetric in the two
    assert reflectance.coupled_diffuse(1.0, 1.0) == 1.0
    assert reflectance.coupled_diffuse(0.2, 1.0) == reflectance.coupled_diffuse(1.0, 0.2) < reflectance.coupled_diffuse(0.6, 1.0) < 1.0
    with np.testing.assert_raises(ValueError):
        btf.compress_block(Y, W, valid, dirs, diffuse=("oren-nayar",))


def test_each_patch_keeps_the_specular_lobe_its_observations_follow():
    """Patches rendered with an anisotropic half-vector lobe (sharp across t, or across b) come out with
    that lobe and exponent; a Phong patch stays Phong; with ("phong",) every patch is Phong."""
    rng = np.random.default_rng(12)
    B, M, T, C = 3, 80, 6, 3
    dirs = np.stack([_dirs(M, rng) for _ in range(B)])
    kd = rng.uniform(50, 150, (B, T, C))
    ks = rng.uniform(60, 120, (B, T, C))
    truth = [(1, 16.0), (2, 32.0), (0, 8.0)]  # (lobe, p)
    Y = np.stack([btf.phong_eval(kd[b], ks[b], p, dirs[b], lobe=lobe) for b, (lobe, p) in enumerate(truth)])
    Y += rng.normal(0, 0.5, Y.shape)
    W, valid = np.ones((B, M, T), bool), np.ones((B, M), bool)
    got = btf.compress_block(Y, W, valid, dirs, max_rank=4, lobes=("phong", "aniso"))
    assert [(pc.lobe, pc.p) for pc in got] == truth
    for b, pc in enumerate(got):
        rec = btf.reconstruct(pc.kd, pc.ks, pc.p, dirs[b], pc.basis, pc.coeffs, lobe=pc.lobe)
        assert np.sqrt(np.mean((rec - Y[b]) ** 2)) < 1.0
    phong_only = btf.compress_block(Y, W, valid, dirs, max_rank=4)
    assert [pc.lobe for pc in phong_only] == [0, 0, 0]
    assert phong_only[0].phong_rms > 2 * got[0].phong_rms  # a round lobe cannot follow the stretched one
    # the lobe: 1 at h = n; across its sharp axis it falls faster than along the other
    tilt = np.deg2rad(10.0)
    hz, hs = np.cos(tilt), np.sin(tilt)
    across = reflectance.anisotropic_lobe(hz, hs, 0.0, 16.0, 1)  # h tilted along t: the sharp direction of aniso_t
    along = reflectance.anisotropic_lobe(hz, 0.0, hs, 16.0, 1)
    assert reflectance.anisotropic_lobe(1.0, 0.0, 0.0, 16.0, 1) == 1.0
    assert across == pytest.approx(hz ** (reflectance.ANISO_RATIO * 16.0)) and along == pytest.approx(hz ** 16.0)
    with pytest.raises(ValueError):
        btf.compress_block(Y, W, valid, dirs, lobes=("ward",))


def test_the_fit_recovers_a_ggx_lobe_and_its_width():
    """Patches rendered with a GGX lobe (without and with Schlick's Fresnel) come out with that lobe and
    its α, and ks; a Phong patch stays Phong; without "ggx" a Phong lobe cannot follow GGX's peak and tails."""
    rng = np.random.default_rng(3)
    B, M, T, C = 3, 80, 6, 3
    dirs = np.stack([_dirs(M, rng) for _ in range(B)])
    kd = rng.uniform(50, 150, (B, T, C))
    ks = rng.uniform(60, 120, (B, T, C))
    ggx, schlick = btf.LOBES.index("ggx"), btf.LOBES.index("ggx_schlick")
    truth = [(ggx, 0.15), (schlick, 0.3), (0, 8.0)]  # (lobe, α or p)
    Y = np.stack([btf.phong_eval(kd[b], ks[b], p, dirs[b], lobe=lobe) for b, (lobe, p) in enumerate(truth)])
    Y += rng.normal(0, 0.5, Y.shape)
    W, valid = np.ones((B, M, T), bool), np.ones((B, M), bool)
    got = btf.compress_block(Y, W, valid, dirs, max_rank=4, lobes=("phong", "aniso", "ggx"))
    assert [(pc.lobe, pc.p) for pc in got] == truth
    for b, pc in enumerate(got):
        np.testing.assert_allclose(pc.ks, ks[b], atol=2.0)
        rec = btf.reconstruct(pc.kd, pc.ks, pc.p, dirs[b], pc.basis, pc.coeffs, lobe=pc.lobe)
        assert np.sqrt(np.mean((rec - Y[b]) ** 2)) < 1.0
    without = btf.compress_block(Y, W, valid, dirs, max_rank=4, lobes=("phong", "aniso"))
    assert without[0].phong_rms > 4 * got[0].phong_rms and without[1].phong_rms > 4 * got[1].phong_rms
    # the lobe: 1 at n.l = n.v = n.h = 1, narrower for a smaller α; Schlick's Fresnel grows towards grazing
    assert reflectance.ggx_lobe(1.0, 1.0, 1.0, 0.2, ggx) == pytest.approx(1.0)
    assert reflectance.ggx_lobe(1.0, 1.0, 1.0, 0.2, schlick) == pytest.approx(1.0)
    nh = np.cos(np.deg2rad(10.0))
    assert reflectance.ggx_lobe(nh, 0.9, 0.9, 0.1, ggx) < reflectance.ggx_lobe(nh, 0.9, 0.9, 0.3, ggx)
    assert reflectance.ggx_lobe(1.0, 0.2, 0.2, 0.2, schlick) > 2 * reflectance.ggx_lobe(1.0, 0.2, 0.2, 0.2, ggx)
    assert reflectance.ggx_lobe(0.9, -0.1, 0.5, 0.2, ggx) == 0.0  # lamp below the horizon


def test_a_clipped_ggx_highlight_is_fitted_as_a_lower_bound():
    """A bright GGX highlight clipped at full scale (flagged in terms[6], as the extraction does): a fit
    that took the clipped values as they are would see a broad, flat lobe; censored, the patch gets GGX
    with its α and a peak ks above the clip (up to GGX_MAX_VALUE)."""
    rng = np.random.default_rng(5)
    B, M, T, C = 1, 120, 4, 3
    dirs = _dirs(M, rng)[None]
    kd = rng.uniform(20, 40, (B, T, C))
    ks = np.full((B, T, C), 900.0)
    truth = btf.phong_eval(kd[0], ks[0], 0.2, dirs[0], lobe=btf.LOBES.index("ggx"))[None]
    Y = np.minimum(truth + rng.normal(0, 0.5, truth.shape), 255.0)
    nl, rv = btf.phong_terms(dirs)
    hz, ht, hb = reflectance.local_half_vector(dirs)
    per_texel = [np.repeat(a[..., None], T, axis=2) for a in (nl, rv, btf.view_cosines(dirs), hz, ht, hb)]
    sat = Y.max(axis=3) >= 255.0
    assert sat.any()
    W, valid = np.ones((B, M, T), bool), np.ones((B, M), bool)
    got = btf.compress_block(Y, W, valid, dirs, max_rank=4, lobes=("phong", "aniso", "ggx"),
                             terms=(*per_texel, sat))[0]
    assert (btf.LOBES[got.lobe], got.p) == ("ggx", 0.2)
    np.testing.assert_allclose(got.ks, 900.0, rtol=0.05)
    uncensored = btf.compress_block(Y, W, valid, dirs, max_rank=4, lobes=("phong", "aniso", "ggx"),
                                    terms=tuple(per_texel))[0]
    assert uncensored.p != 0.2 or uncensored.lobe != got.lobe


@pytest.mark.parametrize("ks_per", ["texel", "patch"])
def test_a_texel_seen_only_at_grazing_takes_its_kd_mostly_from_its_patch(ks_per):
    """A texel observed once, at n·l = 0.1 (the dog's feet over the platform's rim), with 60 levels its
    Lambert term cannot explain (sheen) would get kd = 600: a white blob in every render from the front.
    With the prior (``kd_support``, the job's default 0.25) it takes mostly its patch's typical kd; with
    ks per texel, the texels seen well keep exactly their own."""
    rng = np.random.default_rng(11)
    M, T, C = 30, 8, 3
    dirs = np.stack([rng.uniform(0, 50, M), rng.uniform(-180, 180, M), rng.uniform(0, 50, M),
                     rng.uniform(-180, 180, M)], -1)
    grazing = 7
    dirs[grazing] = [np.degrees(np.arccos(0.1)), 0.0, 30.0, 180.0]
    kd = rng.uniform(80, 160, (T, C))
    Y = btf.phong_eval(kd, np.zeros((T, C)), 8.0, dirs)
    Y[grazing, 0] = 60.0
    W = np.ones((M, T), bool)
    W[:, 0] = False
    W[grazing, 0] = True

    def fit(support):
        return btf.compress_patch(Y, W, np.ones(M, bool), dirs, exponents=(8.0,), ks_per=ks_per,
                                  kd_support=support)

    alone, prior = fit(0.0), fit(0.25)
    np.testing.assert_allclose(alone.kd[0], 600.0, rtol=1e-6)  # y / n·l
    typical = np.median(kd[1:], axis=0)
    # ridge towards the patch: (0.1² · 600 + (0.25 − 0.1²) · typical) / 0.25
    np.testing.assert_allclose(prior.kd[0], (0.01 * 600 + 0.24 * typical) / 0.25, rtol=1e-3)
    assert prior.kd[0].max() < 200
    if ks_per == "texel":
        np.testing.assert_allclose(prior.kd[1:], alone.kd[1:], rtol=1e-9)
        np.testing.assert_allclose(prior.kd[1:], kd[1:], rtol=1e-6)
