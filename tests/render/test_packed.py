"""Packed (quantised, compressed) BTF stores: read back as float32, render like the float32 store, and the
honest byte counts (BTFStore.byte_counts) of a local store."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from lightdome.models.render_request import RenderRequest
from lightdome.render.btfdata import load_btf
from lightdome.render.engine import render
from lightdome.stores.btf import BTFStore, quantise

from .synth import write_store

SIZE = 96
REQ = {"camera": {"position": [60, 80, 380], "fov_deg": 22, "width": SIZE, "height": SIZE},
       "lights": [{"position": [200, 250, 400], "intensity": 1.0}], "falloff": "inverse"}


@pytest.fixture(scope="module")
def packed(tmp_path_factory):
    """The texel-Phong cylinder as written (``ref``) and packed with each profile."""
    d = tmp_path_factory.mktemp("packed")
    ref = write_store(d / "ref.zarr", phong_normals="texel", diffuse="alternate", lobes="all")
    out = {"ref": ref}
    for prof in ("float16", "q16", "q8"):
        path = d / f"{prof}.zarr"
        shutil.copytree(ref, path)
        st = BTFStore.open(str(path), "r+")
        st.pack(prof)
        st.consolidate()
        out[prof] = str(path)
    return out


def test_quantise_round_trips_within_half_a_step():
    x = np.random.default_rng(0).normal(size=(4, 3, 5)) * np.array([1, 10, 0])[None, :, None]
    q, s = quantise(x, "int8", (2,))
    assert q.dtype == np.int8 and s.shape == (4, 3, 1)
    assert np.all(np.abs(q * s - x) <= s / 2 + 1e-12)
    assert np.all(q[:, 2] == 0)  # an all-zero slice: zeros (scale 1)


@pytest.mark.parametrize("prof,tol", [("float16", 0.05), ("q16", 0.01), ("q8", 0.5)])
def test_a_packed_store_reads_back_and_renders_like_the_float32_one(packed, rasterizer, prof, tol):
    st = BTFStore.open(packed[prof])
    g = st.group
    assert st.attrs["storage"]["profile"] == prof
    if prof != "float16":
        assert g["pca/basis"].dtype == np.dtype(prof.replace("q", "int")) and "pca/basis_scale" in g
    ref = BTFStore.open(packed["ref"])
    # names and shapes stay; readers get float32
    for n in ("pca/basis", "pca/coeffs", "phong/kd", "patches/texel_position"):
        assert g[n].shape == ref.group[n].shape
    a, b = load_btf(packed["ref"]), load_btf(packed[prof])
    assert b.basis.dtype == np.float32 and b.coeffs.dtype == np.float32
    # the residual textures Σ_k coeffs·basis and the Phong maps (8-bit units), and a render (0..1)
    def residual(d):
        return np.einsum("pmk,pkx->pmx", d.coeffs, d.basis.reshape(*d.basis.shape[:2], -1))

    assert np.abs(residual(a) - residual(b)).max() < tol
    assert np.abs(a.kd - b.kd).max() < tol * 2 and np.abs(a.ks - b.ks).max() < tol * 2
    req = RenderRequest.model_validate(REQ)
    ia, ib = render(a, req, rasterizer), render(b, req, rasterizer)
    np.testing.assert_array_equal(ia.mask, ib.mask)
    assert np.abs(ia.image - ib.image).max() < tol / 255 * 4


def test_byte_counts_of_a_local_store(packed):
    bc = BTFStore.open(packed["q8"]).byte_counts()
    assert bc["renderer"] == bc["appearance"] + bc["geometry"] + bc["metadata"]
    assert bc["total"] == bc["renderer"] + bc["other"]
    assert {"pca/basis", "pca/basis_scale", "patches/texel_face", "mesh/vertices"} <= set(bc["arrays"])
    # the synthetic store has no silhouette masks: the observed texels stand in for the object's pixels
    st = BTFStore.open(packed["q8"])
    assert bc["pixels_source"] == "samples/texels_seen" and bc["frames"] == st.n_samples
    # every file of the store is counted once
    import os

    on_disk = sum(os.path.getsize(os.path.join(p, f)) for p, _, fs in os.walk(packed["q8"]) for f in fs)
    assert bc["total"] == on_disk
