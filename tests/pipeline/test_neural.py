"""The neural BTF decoder of bench/bench_neural_btf.py (lightdome.pipeline.neural): trains on a tiny
synthetic set; skipped without PyTorch (the optional extra ``neural``)."""

from __future__ import annotations

import numpy as np
import pytest

from lightdome.core import btf


def test_decoder_learns_a_tiny_lambertian_set_and_counts_its_bytes():
    pytest.importorskip("torch")
    from lightdome.pipeline import neural

    rng = np.random.default_rng(0)
    P, M, T = 3, 12, 4
    dirs = np.stack([rng.uniform(0, 60, (P, M)), rng.uniform(-180, 180, (P, M)), rng.uniform(0, 60, (P, M)),
                     rng.uniform(-180, 180, (P, M))], -1)
    kd = rng.uniform(60, 200, (P, 1, T, 3))
    nl, _ = btf.phong_terms(dirs)
    Y = (nl[..., None, None] * kd).astype(np.float32)  # (P, M, T, 3)
    W = np.ones((P, M, T), bool)
    W[0, 0, 0] = False
    cfg = neural.DecoderConfig(latent_dim=3, hidden=16, layers=2, steps=400, batch=256, lr=1e-2)
    model = neural.train_decoder(Y, W, dirs, cfg)
    assert model.losses[-1] < 0.1 * model.losses[0]
    assert model.latents.shape == (P, T, 3)
    assert model.n_values() == P * T * 3 + neural.network_values(3, 16, 2)
    assert model.nbytes(2) == 2 * model.n_values()
    pred = model.rounded(np.float16).predict(np.arange(P), dirs)
    assert pred.shape == Y.shape
    rms = np.sqrt(np.mean((pred - Y) ** 2))
    assert rms < 0.5 * np.sqrt(np.mean((Y - Y.mean()) ** 2))


def test_direction_features_are_unit_light_view_and_half_vectors():
    from lightdome.pipeline import neural  # numpy only at import: no torch needed

    f = neural.direction_features(np.array([[0.0, 0.0, 90.0, 0.0]]))
    np.testing.assert_allclose(f[0, :3], [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(f[0, 3:6], [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(f[0, 6:], np.array([1, 0, 1]) / np.sqrt(2), atol=1e-6)
