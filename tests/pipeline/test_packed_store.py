"""A pipeline store packed (BTFStore.pack): everything derivable is derived, the documented reconstruction
stays within a small tolerance of the unpacked store's, and the honest byte counts shrink."""

from __future__ import annotations

import shutil

import numpy as np

from lightdome.stores.btf import DERIVED, BTFStore


def test_pack_a_pipeline_store(inline_store, tmp_path):
    path = str(tmp_path / "packed.zarr")
    shutil.copytree(inline_store, path)
    st = BTFStore.open(path, "r+")
    storage = st.pack("q8", derive=True)
    st.consolidate()
    # the pipeline's texel geometry and sample directions follow from the mesh, the grid and the poses
    assert sorted(storage["derived"]) == sorted(DERIVED), storage["derive_errors"]
    ref, st = BTFStore.open(inline_store), BTFStore.open(path)
    for name in DERIVED:
        if name == "mesh/vertex_normals":  # written by pack (derived from the vertices), not the pipeline
            assert st.group[name].shape == ref.group["mesh/vertices"].shape
            assert not st.group["mesh/vertex_normals"].nchunks_initialized  # no bytes: derived on reading
            continue
        assert st.group[name].shape == ref.group[name].shape
    rank = np.asarray(ref.group["pca/rank"][...])
    valid = np.asarray(ref.group["samples/valid"][...])
    for p in np.flatnonzero(valid.any(1))[:: max(1, int(valid.any(1).sum()) // 6)]:
        m = np.flatnonzero(valid[p])
        a, b = ref.reconstruct(int(p), m), st.reconstruct(int(p), m)
        ok = np.asarray(ref.group["patches/texel_face"][int(p)]) >= 0
        assert np.abs(a - b)[:, ok].max() < 2.0, (p, rank[p])  # 8-bit units
    before, after = ref.byte_counts(), st.byte_counts()
    assert after["pixels_source"] == "silhouettes/masks" and after["frames"] == ref.n_samples
    assert after["raw_object_bytes"] == before["raw_object_bytes"] > 0
    assert after["renderer"] < before["renderer"] / 3
    assert after["compression_ratio"] > 3 * before["compression_ratio"]


def test_a_packed_store_keeps_no_coefficients_the_renderer_never_reads(inline_store, tmp_path):
    url = str(tmp_path / "p.zarr")
    shutil.copytree(inline_store, url)
    before = BTFStore.open(url)
    valid, coeffs = np.asarray(before.valid, bool), np.asarray(before._a("pca/coeffs"))
    if not np.abs(coeffs[~valid]).any():
        # fill writes coefficients for samples no texel saw where a neighbour saw them; on a capture where
        # it found none, values of the same kind stand in (they are what pack must drop)
        coeffs = np.where(~valid[..., None], 1.0, coeffs).astype(np.float32)
        BTFStore.open(url, "r+").group["pca/coeffs"][...] = coeffs
    assert np.abs(np.asarray(BTFStore.open(url)._a("pca/coeffs"))[~valid]).max() > 0
    BTFStore.open(url, "r+").pack()
    after = BTFStore.open(url)
    packed = np.asarray(after._a("pca/coeffs"))
    assert not packed[~valid].any()
    rank = np.asarray(after.rank)
    # the valid samples' residuals as the renderer reconstructs them stay those of the unpacked store, up to
    # the quantisation of the eigen-textures (3–4 bits: docs/stores.md)
    err = ref = 0.0
    for p in np.flatnonzero(rank > 0):
        k = rank[p]
        b0 = np.asarray(before._a("pca/basis", p), np.float64)[:k].reshape(k, -1)
        b1 = np.asarray(after._a("pca/basis", p), np.float64)[:k].reshape(k, -1)
        r0 = coeffs[p][valid[p]][:, :k] @ b0
        r1 = packed[p][valid[p]][:, :k] @ b1
        err, ref = err + ((r1 - r0) ** 2).sum(), ref + (r0 ** 2).sum()
    assert np.sqrt(err / ref) < 0.2, np.sqrt(err / ref)


def test_texel_faces_that_derive_differently_are_listed_not_all_kept(inline_store, tmp_path):
    """Where the closest-face query decides a few texels differently from the pipeline (ties at ridges), the
    packed store lists those texels (``patches/texel_face_fix``) instead of keeping every texel's face; a
    reader gets the pipeline's faces exactly, and packing again changes nothing."""
    url = str(tmp_path / "f.zarr")
    shutil.copytree(inline_store, url)
    st = BTFStore.open(url, "r+")
    face = np.asarray(st.group["patches/texel_face"][...])
    n_faces = st.group["mesh/faces"].shape[0]
    flat = face.reshape(-1)
    moved = np.flatnonzero(flat >= 0)[[3, 50, 400]]
    flat[moved] = (flat[moved] + n_faces // 2) % n_faces  # faces far from the texels: no derivation gives them
    st.group["patches/texel_face"][...] = face
    for round_ in range(2):
        storage = BTFStore.open(url, "r+").pack()
        assert "patches/texel_face" in storage["derived"], round_
        assert storage["derive_errors"]["patches/texel_face"] == 0.0
        assert storage["derive_errors"]["patches/texel_face_fixed_texels"] >= 3
        packed = BTFStore.open(url)
        assert not packed.group["patches/texel_face"].nchunks_initialized  # derived on reading
        np.testing.assert_array_equal(packed._a("patches/texel_face"), face)
        fix = np.asarray(packed.group["patches/texel_face_fix"][...])
        assert set(moved) <= set(fix[:, 0].tolist())
        assert packed.byte_counts()["arrays"]["patches/texel_face_fix"] > 0  # counted as the renderer's
