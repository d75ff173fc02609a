"""The pipeline on the simulated dome's ``can`` (lightdome.sim.direct_capture), scored against its truth."""

from __future__ import annotations

import numpy as np
import pytest

from lightdome.stores.btf import BTFStore


@pytest.fixture(scope="module")
def can_store(tmp_path_factory) -> str:
    sim = pytest.importorskip("lightdome.sim.direct_capture")
    from lightdome.models.jobs import JobRequest, PipelineParams
    from lightdome.models.plan import builtin_plan
    from lightdome.pipeline import stages
    from lightdome.sim.scan import write_scan

    d = tmp_path_factory.mktemp("can")
    plan = builtin_plan("small-24")
    poses = [p.as_list() for p in plan.listed_poses()]
    sim.write_capture("can", poses, str(d / "can.zarr"), backgrounds_lambda=plan.background_lambdas(),
                      width=160, height=120, include_scan=False)
    scan, _ = write_scan("can", d / "scan.ply")
    spec = JobRequest(capture=str(d / "can.zarr"), scan=str(scan), out=str(d / "btf.zarr"),
                      params=PipelineParams(n_patches=64, block_size=16, voxel_resolution=48,
                                            truth_frames=4)).model_dump()
    stages.run_inline(spec)
    return str(d / "btf.zarr")


def test_can_stages_against_ground_truth(can_store):
    st = BTFStore.open(can_store)
    q = st.quality
    assert q["silhouette_iou"] > 0.9
    assert q["hull_iou"] > 0.6
    al = q["alignment"]
    # the can is symmetric about its axis (and top/bottom): the errors are taken modulo those symmetries,
    # so a free turn about the axis is no error, while the raw error against the truth may be anything
    assert al["continuous_symmetries"] == 1 and al["symmetry_used"]
    assert al["rotation_error_deg"] < 5.0
    assert al["axis_error_deg"] < 5.0
    # the axis error is part of the rotation error; the latter comes from a linearised projection (the turn
    # about the axis removed from the rotation vector), so allow a second-order difference
    assert al["rotation_error_deg"] >= 0.98 * al["axis_error_deg"] - 1e-3
    assert al["translation_error_mm"] < 2.0
    assert al["surface_rms_mm"] < 2.0 and al["surface_rms_floor_mm"] <= al["surface_rms_mm"] + 0.05
    assert al["true_surface"] == "scene mesh"
    assert "truth" not in st.group  # scores only: the truth stays with the simulated capture
    assert al["reprojection_iou"] > 0.85
    assert q["patches_with_data"] >= 0.9 * st.n_patches
    assert q["rms_error"] < q["phong_rms"]
    # reconstruction of a seen sample is close to what the camera saw (within the clamp)
    p = int(np.argmax(st.valid.sum(1)))
    m = int(np.flatnonzero(st.valid[p])[0])
    tex = st.reconstruct(p, m)
    assert np.isfinite(tex).all() and 0 <= np.median(tex) <= 255


def test_the_platform_hides_the_middle_of_the_base(can_store):
    """The capture describes the platform (a 24 mm disc under the can's 33 mm base): the texels it hides
    in every frame are holes that the fill stage fills, never fits of the disc's own colour."""
    st = BTFStore.open(can_store)
    lay = st.patch_layout
    ok = np.asarray(lay["texel_face"]) >= 0
    pos = np.asarray(lay["texel_position"], float)
    nrm = np.asarray(lay["texel_normal"], float)
    observations = np.asarray(st.group["samples/texel_observations"][...])
    filled = np.asarray(st.group["samples/texel_filled"][...])
    radius = np.hypot(pos[..., 0], pos[..., 2])
    base = ok & (nrm[..., 1] < -0.9) & (pos[..., 1] < pos[..., 1][ok].min() + 1.0)
    hidden = base & (radius < 24.0 - 2.0)
    assert hidden.sum() > 20
    # (a few texels by the disc's rim are seen once past its edge: the scan's base is not exactly flat)
    assert (observations[hidden] == 0).mean() > 0.97
    assert filled[hidden].mean() > 0.97
    # the side wall is seen as before
    side = ok & (np.abs(nrm[..., 1]) < 0.3)
    assert (observations[side] > 0).mean() > 0.9
