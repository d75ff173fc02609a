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
