"""Silhouettes against the simulator's true masks on a dark-capped can, and the fill of never-seen texels."""

from __future__ import annotations

import numpy as np
import pytest

from lightdome.pipeline import stages
from lightdome.stores.btf import BTFStore
from lightdome.stores.capture import CaptureStore

# untilted and 30°-tilted views round the can, both lamp angles of paper-72
POSES = [[a, b, 0.0, lam] for a, b, lam in ((-165, 0, 30), (-75, 0, 60), (15, 0, 30), (105, 30, 60),
                                            (-135, 30, 30), (45, 30, 60))]


def _capture(tmp_path_factory, scene) -> CaptureStore:
    from lightdome.sim.direct_capture import write_capture

    out = tmp_path_factory.mktemp("sil") / "cap.zarr"
    return write_capture(scene, POSES, str(out), backgrounds_lambda=(30.0, 60.0), include_scan=False,
                         width=160, height=120)


@pytest.fixture(scope="module")
def dark_capture(tmp_path_factory) -> CaptureStore:
    return _capture(tmp_path_factory, "can-dark")


@pytest.fixture(scope="module")
def can_capture(tmp_path_factory) -> CaptureStore:
    return _capture(tmp_path_factory, "can")


def _ious(cap: CaptureStore, method: str) -> np.ndarray:
    poses = cap.measured_poses()
    labels = np.asarray(cap.group["truth/labels"][...])
    sigma = stages.difference_sigma(cap)
    out = []
    for i in range(cap.n_frames):
        image = cap.image(i)
        if method == "noise":
            plate, backdrop = stages._plate(cap, poses[i, 3], 25.0, sigma, 4.0)
            m = stages.silhouette_mask_noise(image, plate, backdrop, sigma)
        else:
            plate, backdrop = stages._plate(cap, poses[i, 3], 25.0)
            m = stages.silhouette_mask(image, plate, 25.0, 3, backdrop)
        out.append(stages.iou(m, labels[i] == 1))
    return np.asarray(out)


def test_plate_noise_sigma_recovers_the_camera_noise():
    rng = np.random.default_rng(0)
    plates = np.clip(np.rint(40 + rng.normal(0, [1.5, 2.0, 3.0], (2, 120, 160, 3))), 0, 255).astype(np.uint8)
    plates[:, 60:, 70:80] = 5  # a dark post: edges, not noise
    assert stages.plate_noise_sigma(plates) == pytest.approx([1.5, 2.0, 3.0], rel=0.12)


def test_noise_silhouettes_find_dark_caps_the_threshold_loses(dark_capture):
    old, new = _ious(dark_capture, "threshold"), _ious(dark_capture, "noise")
    # the caps (albedo 0.06) and the paper's dark print before a backdrop of their grey: the max-channel
    # threshold of 25 loses them, the noise model (σ ≈ 1.3 levels measured on the plates) does not
    assert old.mean() < 0.7
    assert new.mean() > 0.9 and new.min() > 0.8


def test_noise_silhouettes_are_no_worse_on_the_standard_can(can_capture):
    old, new = _ious(can_capture, "threshold"), _ious(can_capture, "noise")
    assert new.mean() > 0.9
    assert new.mean() >= old.mean() - 0.01


def _plane_store(tmp_path) -> BTFStore:
    """Four 4×4 patches side by side on the plane z = 0 (1 mm texels); patch 3 never seen, patch 0 has a
    never-seen corner."""
    P, S = 4, 4
    store = BTFStore.create(str(tmp_path / "fill.zarr"), attrs={})
    store.init_arrays(n_patches=P, patch_size=S, n_samples=2, block_size=2, max_rank=1)
    g = store.group
    i, j = np.meshgrid(np.arange(S), np.arange(S), indexing="ij")
    pos = np.zeros((P, S, S, 3), np.float32)
    for p in range(P):
        pos[p, ..., 0] = p * S + i
        pos[p, ..., 1] = j
    g["patches/texel_position"][...] = pos
    g["patches/texel_normal"][...] = np.broadcast_to(np.float32([0, 0, 1]), (P, S, S, 3))
    g["patches/texel_face"][...] = np.zeros((P, S, S), np.int32)
    g["patches/centre"][...] = pos.mean(axis=(1, 2))
    obs = np.full((P, S, S), 3, np.int16)
    obs[3] = 0
    obs[0, :2, :2] = 0
    g.create_array("samples/texel_observations", shape=(P, S, S), chunks=(2, S, S), dtype="int16", fill_value=0)
    g["samples/texel_observations"][...] = obs
    kd = np.zeros((P, S, S, 3), np.float32)
    kd[0], kd[1], kd[2] = 40.0, 44.0, 48.0
    kd[obs == 0] = 0.0  # what the fit leaves where nothing was seen
    g["phong/kd"][...] = kd
    g["phong/ks"][...] = np.where(obs[..., None] > 0, 5.0, 0.0).astype(np.float32)
    g["phong/p"][...] = np.float32([8, 8, 32, 0])
    g["phong/lobe"][...] = np.uint8([0, 0, 2, 0])
    return store


def test_fill_gives_never_seen_texels_the_appearance_of_their_neighbours(tmp_path):
    store = _plane_store(tmp_path)
    fig = stages.fill_unseen_texels(store)
    assert fig["filled_texels"] == 16 + 4 and fig["filled_patches"] == 1
    g = store.group
    kd, ks = np.asarray(g["phong/kd"][...]), np.asarray(g["phong/ks"][...])
    filled = np.asarray(g["samples/texel_filled"][...])
    assert filled[3].all() and filled[0, :2, :2].all() and filled.sum() == 20
    # the hole in patch 0 takes patch 0's look, the blind patch 3 its neighbour patch 2's (nearest first)
    assert np.allclose(kd[0, :2, :2], 40.0, atol=1.0)
    assert np.all((kd[3] > 44.0) & (kd[3] <= 48.0))
    assert np.allclose(ks[filled], 5.0)
    assert g["phong/p"][3] == 32 and g["phong/lobe"][3] == 2
    # observed texels are untouched, and running it again changes nothing (the counts decide)
    assert np.all(kd[1] == 44.0) and np.all(kd[2] == 48.0)
    stages.fill_unseen_texels(store)
    assert np.array_equal(np.asarray(g["phong/kd"][...]), kd)


def test_fill_prefers_neighbours_facing_the_same_way(tmp_path):
    store = _plane_store(tmp_path)
    g = store.group
    # patch 2 turns to face sideways: patch 3 (facing +z) must take patch 1's look although 2 is nearer
    nrm = np.asarray(g["patches/texel_normal"][...])
    nrm[2] = [1.0, 0.0, 0.0]
    g["patches/texel_normal"][...] = nrm
    stages.fill_unseen_texels(store)
    kd = np.asarray(g["phong/kd"][...])
    assert np.allclose(kd[3], 44.0, atol=0.5)
    assert g["phong/p"][3] == 8
