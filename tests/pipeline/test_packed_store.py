"""A pipeline store packed (BTFStore.pack): everything derivable is derived, the documented reconstruction
stays within a small tolerance of the unpacked store's, and the honest byte counts shrink."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from lightdome.stores.btf import DELTA_ATTR, DERIVED, LAYOUT_ARRAYS, BTFStore, DamagedStore
from lightdome.stores.storage import (
    delta_decode,
    delta_encode,
    on_vertex_grid,
    snap_to_vertex_grid,
    vertex_grid,
)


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
    # stored compact: only the valid samples' entries below each patch's rank, no (P, M, K) chunks
    assert after.group["pca/coeffs"].attrs.get("compact")
    assert not after.group["pca/coeffs"].nchunks_initialized
    assert after.group["pca/coeffs_values"].shape == (int((valid.sum(1) * rank).sum()),)
    beyond = np.arange(packed.shape[2])[None, None, :] >= rank[:, None, None]
    assert not packed[np.broadcast_to(beyond, packed.shape)].any()
    counts = after.byte_counts()["arrays"]
    assert counts["pca/coeffs_values"] > 0 and "pca/coeffs" not in counts  # counted as the renderer's
    np.testing.assert_array_equal(np.asarray(after._a("pca/coeffs", 3)), packed[3])  # one patch as all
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


def _with_sliver_texel(inline_store, url, delta):
    """A copy of ``inline_store`` where one texel sits on a sliver face (2 mm long, 0.05 mm wide, in the
    tangent plane through the texel's point) with stored barycentrics ``delta`` apart from the closest
    point's along the sliver's short side (a shift of 0.05 mm × delta on the surface). Returns the texel's
    flat index and the point its stored barycentrics give."""
    from lightdome.stores.derived import closest_barycentric, grid_points

    shutil.copytree(inline_store, url)
    st = BTFStore.open(url, "r+")
    g = st.group
    face = np.asarray(g["patches/texel_face"][...])
    bary = np.asarray(g["patches/texel_bary"][...], np.float64)
    pos = np.asarray(g["patches/texel_position"][...], np.float64)
    verts = np.asarray(g["mesh/vertices"][...], np.float64)
    faces = np.asarray(g["mesh/faces"][...])
    t = int(np.flatnonzero(face.reshape(-1) >= 0)[0])
    x = pos.reshape(-1, 3)[t]
    a, b, c = verts[faces[face.reshape(-1)[t]]]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n)
    e = (b - a) / np.linalg.norm(b - a)
    w = np.cross(n, e)
    sliver = np.stack([x - e, x + e, x + 0.05 * w])
    new_faces = np.concatenate([faces, [len(verts) + np.arange(3)]]).astype(faces.dtype)
    st.write_array("mesh/vertices", np.concatenate([verts, sliver]).astype(np.float32))
    st.write_array("mesh/faces", new_faces)
    grid = grid_points(g["patches/uv_origin"][...], g["patches/uv_axes"][...], st.patch_size).reshape(-1, 3)
    exact = closest_barycentric(grid[t][None], sliver[None].astype(np.float32).astype(np.float64))[0]
    stored = exact + delta * np.array([-0.5, -0.5, 1.0])
    face.reshape(-1)[t] = len(new_faces) - 1
    bary.reshape(-1, 3)[t] = stored
    point = stored @ sliver
    pos.reshape(-1, 3)[t] = point
    g["patches/texel_face"][...] = face
    g["patches/texel_bary"][...] = bary.astype(np.float32)
    g["patches/texel_position"][...] = pos.astype(np.float32)
    return t, point, sliver


def test_barycentrics_are_judged_by_the_point_they_give_not_on_a_sliver_face_by_themselves(inline_store,
                                                                                          tmp_path):
    """On a sliver face barycentrics are ill-conditioned: 3e-3 apart there is 0.15 µm on the surface, and
    such a texel must not keep the whole array (one of 320,723 texels kept 1.5 MB on the dog's store); a
    shift a reader would see (3e-3 on a 2 mm face, 6 µm) still keeps it."""
    url = str(tmp_path / "sliver.zarr")
    t, point, sliver = _with_sliver_texel(inline_store, url, 3e-3)
    storage = BTFStore.open(url, "r+").pack()
    assert "patches/texel_bary" in storage["derived"], storage["derive_errors"]
    assert storage["derive_errors"]["patches/texel_bary"] < 1e-3  # mm
    packed = BTFStore.open(url)
    assert not packed.group["patches/texel_bary"].nchunks_initialized
    got = np.asarray(packed._a("patches/texel_bary"), np.float64).reshape(-1, 3)[t]
    assert np.linalg.norm(got @ sliver - point) < 1e-3

    far = str(tmp_path / "moved.zarr")
    shutil.copytree(inline_store, far)
    st = BTFStore.open(far, "r+")
    face = np.asarray(st.group["patches/texel_face"][...])
    bary = np.asarray(st.group["patches/texel_bary"][...], np.float64)
    t = int(np.flatnonzero(face.reshape(-1) >= 0)[0])
    bary.reshape(-1, 3)[t] += 3e-3 * np.array([-0.5, -0.5, 1.0])  # a point moved across an ordinary face
    st.group["patches/texel_bary"][...] = bary.astype(np.float32)
    storage = BTFStore.open(far, "r+").pack()
    assert "patches/texel_bary" not in storage["derived"]
    assert storage["derive_errors"]["patches/texel_bary"] > 1e-3


def test_compact_coefficients_that_do_not_match_valid_and_rank_are_reported_damaged(inline_store, tmp_path):
    url = str(tmp_path / "c.zarr")
    shutil.copytree(inline_store, url)
    BTFStore.open(url, "r+").pack()
    g = BTFStore.open(url, "r+").group
    rank = np.asarray(g["pca/rank"][...])
    p = int(np.flatnonzero(rank > 0)[0])
    rank[p] += 1  # one more eigen-texture than the values hold
    g["pca/rank"][...] = rank
    with pytest.raises(DamagedStore, match="pca/coeffs_values"):
        BTFStore.open(url)._a("pca/coeffs")


def test_the_reports_compression_ratio_counts_the_store_as_installed(packed_store):
    """The job's report gives the ratio of the installed store, counted after its last attribute write (it
    had counted consolidated metadata written while packing, which those writes drop again)."""
    st = BTFStore.open(packed_store)
    counts = st.byte_counts()
    assert st.quality["store_data_bytes"] == pytest.approx(counts["renderer"], abs=64)  # the digits it holds
    assert st.quality["compression_ratio"] == pytest.approx(counts["compression_ratio"], rel=1e-3)


def test_the_mesh_is_stored_exactly_as_grid_steps_and_differences(inline_store, packed_store):
    """The aligned vertices lie on the vertex grid, so a packed store keeps them as uint16 steps, and it
    keeps vertices and triangles as differences between neighbouring rows; a reader gets them exactly."""
    ref, st = BTFStore.open(inline_store), BTFStore.open(packed_store)
    assert on_vertex_grid(ref._a("mesh/vertices")) is not None  # align snapped them
    arrays = st.attrs["storage"]["arrays"]
    assert arrays["mesh/vertices"]["dtype"] == "uint16" and arrays["mesh/vertices"]["delta"]
    assert arrays["mesh/faces"]["delta"] and st.group["mesh/faces"].attrs.get(DELTA_ATTR)
    for name in ("mesh/vertices", "mesh/faces"):
        np.testing.assert_array_equal(st._a(name), ref._a(name))
        stored = np.asarray(st.group[name][...])
        assert not np.array_equal(stored, np.asarray(ref.group[name][...]))  # differences, not the values
    # the patch layout follows from the mesh and the face patches by the pipeline's formula, exactly
    for name in (*LAYOUT_ARRAYS, "patches/texel_inside"):
        assert st.group[name].attrs.get("derived") and not st.group[name].nchunks_initialized, name
        np.testing.assert_array_equal(st._a(name), ref._a(name))


def test_vertex_grid_snapping_moves_a_vertex_less_than_a_micrometre_and_round_trips():
    rng = np.random.default_rng(3)
    v = rng.uniform([-33, -61, -34], [34, 61, 34], (500, 3)).astype(np.float32)
    step, _ = vertex_grid(v)
    assert step == 2.0 ** -9  # 122 mm across: 1.95 µm steps
    snapped = snap_to_vertex_grid(v)
    assert np.abs(snapped.astype(np.float64) - v).max() <= step / 2 + 1e-6
    q, step2, origin2 = on_vertex_grid(snapped)
    assert step2 == step and q.dtype == np.uint16
    np.testing.assert_array_equal(q.astype(np.float32) * np.float32(step) + origin2.astype(np.float32), snapped)
    assert on_vertex_grid(v) is None  # the raw coordinates are not on it: pack keeps them as float32
    wrap = np.array([[65535, 0, 7], [0, 65535, 7], [3, 3, 3]], np.uint16)
    assert delta_encode(wrap)[1, 0] == 1  # wraps in the dtype
    np.testing.assert_array_equal(delta_decode(delta_encode(wrap)), wrap)


def test_a_patch_layout_that_does_not_follow_from_the_mesh_is_kept(inline_store, tmp_path):
    """A frame that is not the formula's (written by something else than the pipeline) keeps its chunks,
    and the arrays derived from it are judged against it."""
    url = str(tmp_path / "f.zarr")
    shutil.copytree(inline_store, url)
    g = BTFStore.open(url, "r+").group
    frame = np.asarray(g["patches/frame"][...], np.float64)
    c, s = np.cos(0.01), np.sin(0.01)  # every frame turned 0.57° about its normal
    t, b = frame[:, 0].copy(), frame[:, 1].copy()
    frame[:, 0], frame[:, 1] = c * t + s * b, c * b - s * t
    g["patches/frame"][...] = frame.astype(np.float32)
    storage = BTFStore.open(url, "r+").pack()
    assert "patches/frame" not in storage["derived"] and storage["derive_errors"]["patches/frame"] > 1e-3
    assert "patches/centre" in storage["derived"]
    st = BTFStore.open(url)
    assert st.group["patches/frame"].nchunks_initialized
    np.testing.assert_allclose(st._a("patches/frame"), frame, atol=1e-3)  # float16 geometry aside


def test_which_samples_are_valid_is_stored_as_bits(inline_store, packed_store, tmp_path):
    ref, st = BTFStore.open(inline_store), BTFStore.open(packed_store)
    assert st.attrs["storage"]["arrays"]["samples/valid"]["bits"] == "samples/valid_bits"
    assert not st.group["samples/valid"].nchunks_initialized  # the bools themselves keep no chunks
    bits = st.group["samples/valid_bits"]
    assert bits.dtype == np.uint8 and bits.shape == (ref.n_patches, -(-ref.n_samples // 8))
    np.testing.assert_array_equal(st._a("samples/valid"), ref._a("samples/valid"))
    assert st.byte_counts()["arrays"]["samples/valid_bits"] > 0  # counted with the renderer's bytes
    # bits that do not fit the array's shape are reported, not misread
    url = str(tmp_path / "v.zarr")
    shutil.copytree(packed_store, url)
    g = BTFStore.open(url, "r+").group
    g.create_array("samples/valid_bits", shape=(ref.n_patches, -(-ref.n_samples // 8) + 1), dtype="uint8",
                   fill_value=0, overwrite=True)
    with pytest.raises(DamagedStore, match="samples/valid_bits"):
        BTFStore.open(url)._a("samples/valid")
