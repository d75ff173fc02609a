"""Packed (quantised, compressed) BTF stores: read back as float32, render like the float32 store, and the
honest byte counts (BTFStore.byte_counts) of a local store."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from lightdome.models.render_request import RenderRequest
from lightdome.render.btfdata import load_btf
from lightdome.render.engine import render
from lightdome.stores.btf import BTFStore, quantise, quantise_affine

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
    for prof in ("float16", "q16", "q8", "q8d", "a4d"):
        path = d / f"{prof}.zarr"
        shutil.copytree(ref, path)
        st = BTFStore.open(str(path), "r+")
        st.pack(prof.removesuffix("d"), derive=prof.endswith("d"), normal_smoothing_mm=0.0)
        st.consolidate()
        out[prof] = str(path)
    return out


def test_quantise_round_trips_within_half_a_step():
    x = np.random.default_rng(0).normal(size=(4, 3, 5)) * np.array([1, 10, 0])[None, :, None]
    q, s = quantise(x, "int8", (2,))
    assert q.dtype == np.int8 and s.shape == (4, 3, 1)
    assert np.all(np.abs(q * s.astype(np.float64) - x) <= s / 2 + 1e-12)
    assert np.all(q[:, 2] == 0)  # an all-zero slice: zeros (scale 1)
    q, s, o = quantise_affine(x + 100, "uint8", (2,), 4)
    assert q.max() <= 15 and np.all(np.abs(q * s.astype(np.float64) + o - (x + 100)) <= s / 2 + 1e-4)


@pytest.mark.parametrize("prof,tol", [("float16", 0.05), ("q16", 0.01), ("q8", 0.5), ("q8d", 0.5), ("a4d", 2.0)])
def test_a_packed_store_reads_back_and_renders_like_the_float32_one(packed, rasterizer, prof, tol):
    st = BTFStore.open(packed[prof])
    g = st.group
    assert st.attrs["storage"]["profile"] == prof.removesuffix("d")
    if prof != "float16":
        assert g["pca/basis"].dtype == (np.int16 if "16" in prof else np.int8)
        assert "pca/basis_scale" in g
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


def test_byte_counts_through_fsspec_on_s3(packed, monkeypatch):
    """The same counts for the store copied to moto's S3 server (skipped without moto[server] and s3fs)."""
    pytest.importorskip("moto")
    s3fs = pytest.importorskip("s3fs")
    import os
    import socket
    import subprocess
    import sys

    import fsspec.config
    import httpx

    from tests.conftest import wait_for

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    exe = os.path.join(os.path.dirname(sys.executable), "moto_server")
    proc = subprocess.Popen([exe, "-H", "127.0.0.1", "-p", str(port)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.STDOUT)
    try:
        url = f"http://127.0.0.1:{port}"
        wait_for(lambda: httpx.get(url, timeout=1).status_code < 500, 60, what="moto S3 server")
        opts = {"key": "test", "secret": "test", "client_kwargs": {"endpoint_url": url}}
        monkeypatch.setitem(fsspec.config.conf, "s3", opts)
        fs = s3fs.S3FileSystem(**opts)
        fs.mkdir("ldbytes")
        fs.put(packed["q8"], "ldbytes/q8.zarr", recursive=True)
        local = BTFStore.open(packed["q8"]).byte_counts()
        remote = BTFStore.open("s3://ldbytes/q8.zarr").byte_counts()
        assert remote == local
    finally:
        proc.terminate()
        proc.wait(10)


def test_pack_derives_only_what_comes_back_within_tolerance(packed):
    """The synthetic store's texel positions are its barycentric points: derived, no chunks kept. Its
    normals are the true cylinder's (not the mesh's interpolated vertex normals, up to 3.75° off) and it has
    no grid (uv_origin, uv_axes) nor sample positions: those stay stored."""
    import os

    st = BTFStore.open(packed["q8d"])
    storage = st.attrs["storage"]
    assert storage["derived"] == ["patches/texel_position"]
    assert storage["derive_errors"]["patches/texel_normal"] > 1.0
    assert not os.path.exists(os.path.join(packed["q8d"], "patches", "texel_position", "c"))
    ref = BTFStore.open(packed["ref"])
    ok = ref.group["patches/texel_face"][...] >= 0
    pos, pos0 = st._a("patches/texel_position"), ref._a("patches/texel_position")
    assert pos.shape == pos0.shape and np.abs(pos - pos0)[ok].max() < 1e-2
