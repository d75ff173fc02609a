"""Stage tests on a small simulated capture, with thresholds against the ground truth."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from lightdome.core import btf as btfmath
from lightdome.core import reflectance
from lightdome.stores.btf import BTFStore


def test_silhouettes_carving_and_alignment_match_truth(inline_store):
    q = BTFStore.open(inline_store).quality
    assert q["silhouette_iou"] > 0.95
    assert q["hull_iou"] > 0.7  # 16 views carve a loose hull
    al = q["alignment"]
    assert al["reprojection_iou"] > 0.93
    assert al["rotation_error_deg"] < 5.0
    assert al["translation_error_mm"] < 2.0
    # the truth is scored (through the truth plug-in), never stored: no truth arrays in the BTF store
    assert "truth" not in BTFStore.open(inline_store).group


def test_fit_and_compression_reconstruct_the_observations(inline_store):
    st = BTFStore.open(inline_store)
    q = st.quality
    ipp = q["images_per_patch"]
    assert ipp["fit"] == 2.0 and ipp["total"] == pytest.approx(2.0 + ipp["pca"])
    assert 0 < ipp["pca"] <= st.max_rank
    # PCA stops at 1 % of the signal energy, i.e. ~10 % RMS; the clamp adds a little on outliers
    assert q["rel_error"] < 0.15
    assert st.attrs["pca_error"] == "energy"
    assert q["phong_rms"] > q["rms_error"]  # the eigen-textures add what Phong cannot express
    assert q["patches_with_data"] == st.n_patches
    assert sum(q["excluded_texel_samples"].values()) > 0
    # exponents were chosen per patch, among the candidates, and so were the diffuse models
    ggx = np.isin(st.phong["lobe"], reflectance.family("ggx").members)  # GGX: a width α, others an exponent
    assert set(np.unique(st.phong["p"][~ggx])) <= {1, 2, 4, 8, 16, 32, 64, 128}
    assert set(np.unique(st.phong["p"][ggx]).tolist()) <= set(np.float32(btfmath.DEFAULT_GGX_ALPHAS).tolist())
    assert set(np.unique(st.phong["diffuse"])) <= {0, 1}
    assert sum(q["diffuse_models"].values()) == q["patches_with_data"]
    assert st.attrs["diffuse_models"] == ["lambert", "coupled"]
    assert set(np.unique(st.phong["lobe"])) <= set(range(len(reflectance.LOBES)))
    assert st.attrs["lobes"] == list(reflectance.LOBES)
    assert sum(q["lobes"].values()) == q["patches_with_data"]


def test_patch_frames_are_orthonormal_and_consistent(inline_store):
    st = BTFStore.open(inline_store)
    F = st.frames.astype(np.float64)
    np.testing.assert_allclose(np.einsum("pij,pkj->pik", F, F), np.broadcast_to(np.eye(3), F.shape), atol=1e-5)
    stages = st.attrs["stages"]["patches"]
    assert stages["neighbour_t_angle_deg_median"] < 20.0
    lay = st.patch_layout
    assert (lay["texel_face"] >= 0).mean() > 0.9


def test_unseen_directions_are_filled_and_flagged(synth_capture, tmp_path):
    from lightdome.models.jobs import JobRequest, PipelineParams
    from lightdome.pipeline import stages
    from tests.pipeline.conftest import SMALL

    # a tight PCA tolerance gives every patch eigen-textures: fill then has samples that neighbours saw
    # (at the default, most patches of this small capture keep none, and what fill finds varies)
    out = str(tmp_path / "filled.zarr")
    stages.run_inline(JobRequest(capture=synth_capture["capture"], scan=synth_capture["scan"], out=out,
                                 params=PipelineParams(**SMALL, pack=False, pca_tolerance=1e-4)).model_dump())
    st = BTFStore.open(out)
    valid, filled, rank = st.valid, st.filled, np.asarray(st.rank)
    assert filled.any()
    assert not (filled & valid).any()  # only unseen samples are filled
    assert not filled[rank == 0].any()  # a patch without eigen-textures has no residual to fill
    assert st.quality["fill"]["filled_samples"] == int(filled.sum())


def test_report_command_prints_json(inline_store):
    out = subprocess.run([sys.executable, "-m", "lightdome", "report", inline_store, "--json"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    rep = json.loads(out.stdout)
    for key in ("images_per_patch", "compression_ratio", "alignment", "silhouette_iou", "hull_iou", "timings_s"):
        assert key in rep
    assert set(rep["images_per_patch"]) >= {"fit", "pca", "total", "no_clamp", "pca_only"}


def test_report_carries_each_stage_and_each_workers_peak_memory(inline_store, tmp_path):
    from lightdome.pipeline import stages

    rep = BTFStore.open(inline_store).quality
    peak = rep["peak_rss_mib"]
    assert set(peak) >= {"prepare", "silhouettes", "carve", "align", "patches", "blocks", "fill"}
    assert all(v > 0 for v in peak.values())
    # inline: one process ran every stage, and its high-water mark only grows
    (worker,) = rep["workers_peak_rss_mib"]
    assert worker.endswith(f":{os.getpid()}") and rep["workers_peak_rss_mib"][worker] == max(peak.values())
    # on workers the chord hands fill the block tasks' results: a skipped (redelivered) block has no figures
    st = BTFStore.open(inline_store)
    copy = str(tmp_path / "copy.zarr")
    shutil.copytree(inline_store, copy)
    figures = stages.record_blocks({"out": copy}, [{"block": 0, "peak_rss_mib": 300.5, "worker": "a:1"},
                                                   {"block": 1, "peak_rss_mib": 410.0, "worker": "b:2"},
                                                   {"block": 2, "peak_rss_mib": 350.0, "worker": "a:1"},
                                                   {"block": 3, "patches": 0, "skipped": True}, None])
    assert figures == {"peak_rss_mib": 410.0, "workers": {"a:1": 350.0, "b:2": 410.0}}
    blocks = BTFStore.open(copy).attrs["stages"]["blocks"]
    assert blocks["workers"] == figures["workers"] and st.attrs["stages"]["blocks"] != blocks
    rep2 = stages.quality_report(BTFStore.open(copy))
    assert rep2["peak_rss_mib"]["blocks"] == 410.0 and rep2["workers_peak_rss_mib"]["b:2"] == 410.0


def test_extraction_is_at_unit_irradiance_and_nominal_exposure(synth_capture, inline_store, tmp_path):
    """Samples are divided by the capture lamp's falloff at each texel and by the frame's relative exposure
    (docs/stores.md, Radiometry): the same pixels recorded without falloff, or at twice the exposure, give
    samples larger by exactly (D/d)² at that texel, or half as large."""
    import shutil

    from lightdome.core.conventions import lamp_position, object_rotation
    from lightdome.pipeline import stages
    from lightdome.stores.capture import CaptureStore

    st = BTFStore.open(inline_store)
    rad = st.attrs["radiometry"]
    assert rad["convention"] == "unit_irradiance" and rad["capture_falloff"] == "inverse_square"
    params = st.provenance["parameters"]
    cap = CaptureStore.open(synth_capture["capture"], mode="r")
    Y, W, *_ = stages.extract_block(cap, st, 0, 12, params)
    alt = tmp_path / "alt.zarr"
    shutil.copytree(synth_capture["capture"], alt)
    c2 = CaptureStore.open(str(alt), mode="r+")
    c2.group.attrs["lamp"] = {**c2.attrs["lamp"], "falloff": "none"}
    exp = np.asarray(c2.group["exposure_ms"][...])
    nominal, _ = stages.nominal_exposure_of(c2)
    exp2 = exp.copy()
    exp2[0] = 2 * nominal  # frame 0 claims twice the nominal exposure (same pixels)
    c2.group["exposure_ms"][...] = exp2
    assert stages.nominal_exposure_of(c2)[0] == nominal
    Y2, W2, *_ = stages.extract_block(c2, st, 0, 12, params)
    assert np.array_equal(W, W2) and W.any()
    pos = np.asarray(st.group["patches/texel_position"][0:12], np.float64).reshape(12, -1, 3)
    D = float(cap.attrs["lamp"]["distance_mm"])
    poses = cap.measured_poses()
    for m in range(cap.n_frames):
        if not W[:, m].any():
            continue
        L = object_rotation(*poses[m, :3]).T @ lamp_position(poses[m, 3], D)
        w = (D / np.linalg.norm(L - pos, axis=-1)) ** 2  # (12, T)
        gain = 2.0 * nominal / exp[m] if m == 0 else 1.0
        ok = W[:, m] & (Y[:, m].max(-1) > 5)
        np.testing.assert_allclose(Y2[:, m][ok], (Y[:, m] * (w / gain)[..., None])[ok], rtol=1e-4)
        assert np.ptp(w[ok]) > 1e-3  # the weight differs from texel to texel


def test_clipped_pixels_are_kept_at_their_value_or_excluded_on_request(synth_capture, inline_store):
    """A pixel at or above ``saturation`` is an observation at its clipped value by default (the brightest
    part of a highlight) and, with ``saturated = "exclude"``, dropped and counted as saturated."""
    from lightdome.pipeline import stages
    from lightdome.stores.capture import CaptureStore

    st = BTFStore.open(inline_store)
    cap = CaptureStore.open(synth_capture["capture"], mode="r")
    params = {**st.provenance["parameters"], "saturation": 60}  # low enough that many pixels count as clipped
    Yk, Wk, _, ek, *_ = stages.extract_block(cap, st, 0, 12, {**params, "saturated": "keep"})
    Yx, Wx, _, ex, *_ = stages.extract_block(cap, st, 0, 12, {**params, "saturated": "exclude"})
    sat = stages.EXCLUSION_KINDS.index("saturated")
    assert ek[:, sat].sum() == 0 and ex[:, sat].sum() > 0
    assert (Wx <= Wk).all() and (Wk & ~Wx).sum() == ex[:, sat].sum()
    np.testing.assert_array_equal(Yk[Wx], Yx[Wx])  # the unclipped observations are the same
    assert (Yk[Wk & ~Wx] > 0).all()  # the clipped ones carry their (bright) value


def test_frames_come_from_a_bounded_per_process_cache(synth_capture, monkeypatch):
    import numpy as np

    from lightdome.pipeline.stages import common
    from lightdome.stores.capture import CaptureStore

    cap = CaptureStore.open(synth_capture["capture"], mode="r")
    direct = np.asarray(cap.read("images"))
    monkeypatch.setenv("LIGHTDOME_FRAME_CACHE_MIB", "0")  # over the budget: streamed, nothing kept
    common._frame_cache.clear()
    assert np.array_equal(np.stack(list(common._frames(cap))), direct) and not common._frame_cache
    monkeypatch.setenv("LIGHTDOME_FRAME_CACHE_MIB", "64")
    first = np.stack(list(common._frames(cap)))
    assert np.array_equal(first, direct) and common._frame_cache["images"].shape == direct.shape
    kept = common._frame_cache["images"]
    assert np.array_equal(np.stack(list(common._frames(cap))), direct)
    assert common._frame_cache["images"] is kept  # decoded once
    common._frame_cache.clear()
