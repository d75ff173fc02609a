"""Capture stores rendered straight from the truth renderer (lightdome.sim.direct_capture)."""

from __future__ import annotations

import numpy as np
import pytest

from lightdome.core.camera import PinholeCamera
from lightdome.models.scene import Scene
from lightdome.sim.direct_capture import write_capture
from lightdome.sim.scenes import load_scene
from lightdome.sim.truth import TruthRenderer
from lightdome.stores.capture import CaptureStore

POSES = [[0, 0, 0, 30], [90, 20, 0, 30], [180, -20, 45, 60], [270, 0, 0, 0]]


def test_direct_capture_store_layout_and_content(tmp_path):
    url = str(tmp_path / "can.zarr")
    measured = np.asarray(POSES, float) + [0.3, -0.2, 0.1, 0.0]  # servos a little off
    write_capture("can", POSES, url, backgrounds_lambda=(0.0, 30.0), width=64, height=48, noise=False,
                  measured=measured)
    store = CaptureStore.open(url, mode="r")
    assert store.n_frames == 4 and store.written_mask().all()
    np.testing.assert_allclose(store.commanded_poses(), POSES)
    np.testing.assert_allclose(store.measured_poses(), measured)
    a = store.attrs
    assert a["status"] == "success" and a["scene_name"] == "can"
    assert a["lamp"]["distance_mm"] == 800.0 and a["lamp"]["falloff"] == "inverse_square"
    assert a["platform"]["disc_radius_mm"] == 24.0  # the can's platform, as a rig configuration says it
    scene = Scene.model_validate(a["scene"])
    assert (scene.camera.width, scene.camera.height) == (64, 48)
    cam = PinholeCamera.from_dict(a["camera"])
    truth = TruthRenderer(scene)
    assert cam.to_dict() == truth.camera().to_dict()
    # noise-free frames are the truth at the *measured* pose, rounded and saturated
    np.testing.assert_array_equal(store.image(2), truth.render_pose(*measured[2]).image)
    assert not np.array_equal(store.image(2), truth.render_pose(*POSES[2]).image)
    np.testing.assert_array_equal(store.background_for(28.0),
                                  truth.render_pose(0, 0, 0, 30, object_present=False).image)
    np.testing.assert_array_equal(store.group["truth/labels"][2], truth.render_pose(*measured[2]).labels)
    assert store.scan().startswith(b"ply\n")
    assert np.asarray(a["scan_truth"]["scan_from_object"]).shape == (4, 4)
    with pytest.raises(Exception):  # a capture never overwrites  # noqa: B017
        write_capture("can", POSES, url, width=64, height=48)


def test_noise_is_seeded_and_bounded(tmp_path):
    scene = load_scene("cloth").with_resolution(48, 48)
    a = write_capture(scene, POSES[:2], str(tmp_path / "a.zarr"), seed=5, include_scan=False)
    b = write_capture(scene, POSES[:2], str(tmp_path / "b.zarr"), seed=5, include_scan=False)
    c = write_capture(scene, POSES[:2], str(tmp_path / "c.zarr"), seed=6, include_scan=False)
    np.testing.assert_array_equal(a.image(1), b.image(1))
    diff = a.image(1).astype(float) - c.image(1).astype(float)
    assert 0.5 < np.std(diff) < 6.0  # read + shot noise, a few 8-bit levels
    truth = TruthRenderer(scene).render_pose(*POSES[1]).linear
    assert abs(np.mean(a.image(1) - np.clip(truth, 0, 255))) < 0.5


def test_the_synthetic_capture_is_the_truth_renderers_own(tmp_path):
    """lightdome.sim.synthetic renders through the one simulator: its capture is a direct capture of a scene
    (the blob as a mesh shape, no platform) whose truth renderer gives back its true masks at the measured
    poses, its plates are the backdrop, and a host without the scene's files has no truth to score by."""
    import json

    from lightdome.sim.scoring import SimTruth, missing_scene_files
    from lightdome.sim.synthetic import default_poses, write_synthetic
    from lightdome.sim.truth import LABEL_OBJECT

    poses = default_poses(4)
    r = write_synthetic(tmp_path / "blob", poses=poses, width=64, height=48)
    cap = CaptureStore.open(r["capture"], mode="r")
    a = cap.attrs
    assert a["simulation"]["generator"] == "lightdome.sim.synthetic"
    assert a["simulation"]["renderer_kind"] == "raycast"
    assert a["platform"] is None and a["scene_name"] == "synthetic-blob"
    scene = Scene.model_validate(a["scene"])
    assert scene.shape.kind == "mesh" and not scene.platform.enabled and missing_scene_files(scene) == []
    assert np.allclose(cap.commanded_poses(), poses) and np.abs(cap.measured_poses() - poses).max() < 0.5
    masks = np.load(r["true_masks"])
    assert masks.shape == (4, 48, 64) and 0.05 < masks.mean() < 0.5
    ren = TruthRenderer(scene)
    for i, p in enumerate(cap.measured_poses()):
        assert np.array_equal(ren.render_pose(*p).labels == LABEL_OBJECT, masks[i])
    plate = cap.background(0).astype(float)
    assert np.abs(plate.mean(axis=(0, 1)) - 255 * np.asarray(scene.backdrop)).max() < 1.0
    truth = json.loads(open(r["truth"]).read())
    assert truth["scene"] == "synthetic-blob" and np.asarray(truth["object_from_scan"]).shape == (4, 4)
    # the scene's mesh and textures live beside the store: elsewhere there is no truth, not an error
    (tmp_path / "blob" / "object.ply").unlink()
    assert SimTruth().object_mesh(a) is None
    assert SimTruth().object_masks("s3://elsewhere/capture.zarr", a, cap.measured_poses(), np.arange(4)) is None
