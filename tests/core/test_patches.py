"""Pure patch maths: smoothed vertex normals of a noisy scan."""

from __future__ import annotations

import numpy as np

from lightdome.core.patches import smoothed_vertex_normals


def _sphere(n_lat=40, n_lon=80, r=30.0):
    th = np.linspace(0.05, np.pi - 0.05, n_lat)
    ph = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    T, P = np.meshgrid(th, ph, indexing="ij")
    v = r * np.stack([np.sin(T) * np.cos(P), np.cos(T), np.sin(T) * np.sin(P)], -1).reshape(-1, 3)
    faces = []
    for i in range(n_lat - 1):
        for j in range(n_lon):
            a, b = i * n_lon + j, i * n_lon + (j + 1) % n_lon
            c, d = a + n_lon, b + n_lon
            faces += [[a, b, c], [b, d, c]]
    return v, np.array(faces)


def _angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1, 1)))


def test_smoothing_removes_scan_noise_from_the_normals():
    v, f = _sphere()
    true_n = v / np.linalg.norm(v, axis=1, keepdims=True)
    noisy = v + np.random.default_rng(0).normal(scale=0.3, size=v.shape)
    raw = smoothed_vertex_normals(noisy, f, 0.0)
    smooth = smoothed_vertex_normals(noisy, f, 6.0)
    np.testing.assert_allclose(np.linalg.norm(smooth, axis=1), 1.0, atol=1e-12)
    assert np.median(_angle_deg(raw, true_n)) > 5.0
    assert np.median(_angle_deg(smooth, true_n)) < 0.5 * np.median(_angle_deg(raw, true_n))
    # a clean mesh keeps its normals (the sphere's curvature is far larger than the radius)
    clean = smoothed_vertex_normals(v, f, 6.0)
    assert np.median(_angle_deg(clean, true_n)) < 1.0


def test_no_radius_gives_the_area_weighted_vertex_normals():
    v, f = _sphere(10, 20)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length 2 × area
    ref = np.zeros_like(v)
    for k in range(3):
        np.add.at(ref, f[:, k], fn)
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    np.testing.assert_allclose(smoothed_vertex_normals(v, f, 0.0), ref, atol=1e-12)
