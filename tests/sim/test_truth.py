"""Ground-truth renderer: conventions to the pixel, the lamp where λ says, shadows, backdrop, requests."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from lightdome.core.conventions import lamp_position, object_rotation
from lightdome.models.scene import Scene
from lightdome.sim.scenes import load_scene
from lightdome.sim.truth import LABEL_BACKDROP, LABEL_OBJECT, TruthRenderer

MATTE = {"name": "matte", "albedo": {"source": "constant", "value": [0.5, 0.5, 0.5]},
         "specular": {"strength": 0.0}}


def _scene(primitives, width=320, height=240, voxel=0.5) -> Scene:
    return Scene.model_validate({
        "name": "test", "shape": {"kind": "composite", "voxel_mm": voxel, "blend_mm": 0.0,
                                  "primitives": primitives},
        "materials": [MATTE], "platform": {"enabled": False}, "backdrop": [0.1, 0.2, 0.3],
        "camera": {"width": width, "height": height, "read_noise": 0, "shot_noise": 0}})


MARKERS = np.array([[30.0, 20.0, 0.0], [-25.0, -15.0, 5.0], [5.0, 25.0, -20.0]])


@pytest.fixture(scope="module")
def markers():
    return TruthRenderer(_scene([{"kind": "ellipsoid", "center": c.tolist(), "radii": [3, 3, 3]}
                                 for c in MARKERS]))


@pytest.mark.parametrize("pose", [(0, 0, 0), (30, 20, 40), (-70, 45, 10), (120, -30, -60)])
def test_known_pose_puts_known_point_at_known_pixel(markers, pose):
    """Each marker's blob is centred where conventions.object_rotation and the camera put its centre."""
    img = markers.render_pose(*pose, 0.0)
    cam = markers.camera()
    centres = (MARKERS - markers.mesh.centre_offset) @ object_rotation(*pose).T
    expected, _ = cam.project(centres)
    blobs, n = ndimage.label(img.labels == LABEL_OBJECT)
    found = np.array(ndimage.center_of_mass(np.ones_like(blobs), blobs, range(1, n + 1)))[:, ::-1]
    for e in expected:
        if not (0 <= e[0] < cam.width and 0 <= e[1] < cam.height):
            continue
        d = np.min(np.linalg.norm(found - e, axis=1))
        # occlusion between markers can clip a blob; all three are apart in these poses
        assert d < 0.35, (pose, e, found)


def test_image_axes(markers):
    """At pose 0 the marker at +X, +Y is right of and above the image centre (world +Y is image up)."""
    img = markers.render_pose(0, 0, 0, 0)
    cam = markers.camera()
    p = MARKERS[0] - markers.mesh.centre_offset
    (u, v), _ = cam.project(p)
    assert u > cam.cx + 20 and v < cam.cy - 10
    assert img.labels[int(round(v)), int(round(u))] == LABEL_OBJECT


@pytest.fixture(scope="module")
def wall():
    """A matte wall facing the camera with a ball 30 mm in front of it."""
    return TruthRenderer(_scene([{"kind": "box", "center": [0, 0, 0], "radii": [60, 60, 1]},
                                 {"kind": "ellipsoid", "center": [0, 0, 30], "radii": [6, 6, 6]}],
                                voxel=1.0))


@pytest.mark.parametrize("lam", [30.0, -30.0, 50.0])
def test_lamp_at_lambda_casts_the_shadow_where_conventions_say(wall, lam):
    img = wall.render_pose(0, 0, 0, lam)
    off = wall.mesh.centre_offset
    ball = np.array([0.0, 0.0, 30.0]) - off
    lamp = lamp_position(lam, wall.scene.lamp.distance_mm)
    front_z = 1.0 - off[2]
    s = (front_z - lamp[2]) / (ball[2] - lamp[2])
    shadow = lamp + s * (ball - lamp)  # the ray lamp → ball centre meets the wall here
    cam = wall.camera()
    (u, v), _ = cam.project(shadow)
    on_wall = img.depth > np.median(img.depth[img.labels == LABEL_OBJECT]) - 2.0
    lit = np.median(img.linear[on_wall][:, 0])
    dark = on_wall & (img.linear[..., 0] < 0.2 * lit)
    assert dark.sum() > 50, "no cast shadow on the wall"
    vv, uu = np.nonzero(dark)
    assert abs(uu.mean() - u) < 1.5 and abs(vv.mean() - v) < 1.5
    assert np.sign(uu.mean() - cam.cx) == -np.sign(lam)  # lamp on +X (λ > 0) throws it to the left
    # without shadow rays there is no dark patch
    flat = wall.render_pose(0, 0, 0, lam, shadows=False)
    assert (on_wall & (flat.linear[..., 0] < 0.2 * lit)).sum() == 0


def test_brightest_point_of_a_ball_faces_the_lamp():
    r = TruthRenderer(_scene([{"kind": "ellipsoid", "center": [0, 0, 0], "radii": [40, 40, 40]}],
                             voxel=1.0))
    for lam in (0.0, 40.0):
        img = r.render_pose(0, 0, 0, lam)
        lum = np.where(img.labels == LABEL_OBJECT, img.linear[..., 0], -1)
        v, u = np.unravel_index(np.argmax(lum), lum.shape)
        # the surface point whose normal bisects camera and lamp directions (diffuse peak near normal=lamp)
        p = 40.0 * lamp_position(lam, 1.0)
        (eu, ev), _ = r.camera().project(p)
        assert abs(u - eu) < 12 and abs(v - ev) < 3


def test_backdrop_where_nothing_is_and_plates():
    r = TruthRenderer(load_scene("can").with_resolution(64, 48))
    img = r.render_pose(0, 0, 0, 30)
    bg = img.labels == LABEL_BACKDROP
    assert bg.mean() > 0.5
    backdrop = 255 * r.gain() * np.array(r.scene.backdrop)  # the self-lit backdrop, at the scene's exposure
    np.testing.assert_allclose(img.linear[bg], np.broadcast_to(backdrop, (bg.sum(), 3)), rtol=1e-6)
    plate = r.render_pose(0, 0, 0, 30, object_present=False)
    assert not (plate.labels == LABEL_OBJECT).any()
    assert (plate.labels == 2).any()  # the platform stays for the plates
    # exposure doubles everything
    dbl = r.render_pose(0, 0, 0, 30, exposure_ms=2 * r.scene.camera.exposure_ms)
    np.testing.assert_allclose(dbl.linear, 2 * img.linear, rtol=1e-5, atol=1e-4)


def test_highlights_saturate_in_8_bit():
    r = TruthRenderer(load_scene("can").with_resolution(160, 120))
    img = r.render_pose(0, 0, 0, 20)
    sat = img.linear > 255
    assert sat.any() and np.all(img.image[sat] == 255)
    obj = img.labels == LABEL_OBJECT
    assert 40 < img.linear[obj].mean() < 200  # well exposed at exposure 1, lamp intensity 1


def _request_for_pose(r, pose, lam, falloff="inverse_square", background=None):
    """The dome's view at ``pose`` expressed in the object frame: camera and lamp turned by Rᵀ."""
    R = object_rotation(*pose)
    cam = r.scene.camera
    return {"camera": {"position": (R.T @ [0, 0, cam.distance_mm]).tolist(), "look_at": [0, 0, 0],
                       "up": (R.T @ [0, 1, 0]).tolist(), "fov_deg": cam.fov_deg, "width": cam.width,
                       "height": cam.height},
            "lights": [{"position": (R.T @ lamp_position(lam, r.scene.lamp.distance_mm)).tolist()}],
            # the dome's backdrop is seen at the scene's exposure; a request's background is absolute
            "falloff": falloff, "background": background or (r.gain() * np.asarray(r.scene.backdrop)).tolist()}


@pytest.fixture(scope="module")
def can_small():
    return TruthRenderer(load_scene("can").with_resolution(96, 72))


@pytest.mark.parametrize("pose", [(0, 0, 0), (35, 25, -50)])
def test_request_reproduces_the_dome_and_turning_everything_together_changes_nothing(can_small, pose):
    r = can_small
    dome = r.render_pose(*pose, 30.0, platform=False)
    req = r.render_request(_request_for_pose(r, pose, 30.0), supersample=1)  # the dome point-samples
    diff = np.abs(dome.linear - req.linear)
    assert np.mean(diff) < 0.05 and np.quantile(diff, 0.995) < 2.0
    assert (dome.labels == req.labels).mean() > 0.998


def test_a_request_truth_is_the_mean_over_each_pixels_area(can_small):
    # supersample k: the pixel is the mean of a k×k grid of rays over its area, i.e. a point-sampled render
    # on a k-times finer grid of the same field of view, box-filtered
    r = can_small
    body = _request_for_pose(r, (35, 25, -50), 30.0)
    fine = dict(body, camera={**body["camera"], "width": body["camera"]["width"] * 3,
                              "height": body["camera"]["height"] * 3})
    point = r.render_request(fine, supersample=1).linear
    area = r.render_request(body, supersample=3)
    H, W = area.labels.shape
    np.testing.assert_allclose(area.linear, point.reshape(H, 3, W, 3, 3).mean(axis=(1, 3)), atol=1e-3)
    assert area.meta["supersample"] == 3
    # silhouette pixels labelled backdrop (fewer than half their rays hit the object) are blends
    mixed = (area.labels == 0) & (np.abs(area.linear - area.linear[0, 0]).max(-1) > 1.0)
    assert mixed.any()
    with pytest.raises(ValueError, match="supersample"):
        r.render_request(body, supersample=0)


def test_lamps_add_linearly_and_falloff(can_small):
    r = can_small
    a = {"position": [200.0, 100.0, 500.0], "intensity": 0.7}
    b = {"direction": [-0.4, 0.2, 1.0], "intensity": 0.5, "color": [1.0, 0.5, 0.2]}
    base = {"camera": {"position": [0, 50, 500], "width": 96, "height": 72, "fov_deg": 25}, "falloff": "inverse"}
    both = r.render_request({**base, "lights": [a, b]}).linear
    sa = r.render_request({**base, "lights": [a]}).linear
    sb = r.render_request({**base, "lights": [b]}).linear
    np.testing.assert_allclose(both, sa + sb, rtol=1e-5, atol=1e-3)
    # a point lamp twice as far: the centre pixel gets 1/2 (inverse) or 1/4 (inverse_square)
    D = r.scene.lamp.distance_mm
    for falloff, expect in (("inverse", 0.5), ("inverse_square", 0.25), ("none", 1.0)):
        req = {**base, "falloff": falloff, "camera": {"position": [0, 0, 500], "width": 96, "height": 72}}
        img = r.render_request({**req, "lights": [{"position": [0, 0, D]}]})
        near = img.linear[36, 48, 0]
        far = r.render_request({**req, "lights": [{"position": [0, 0, 2 * D]}]}).linear[36, 48, 0]
        z = 500.0 - img.depth[36, 48]  # the can's front, ≈ its radius
        k = {"inverse": 1, "inverse_square": 2, "none": 0}[falloff]
        assert far / near == pytest.approx(((D - z) / (2 * D - z)) ** k, rel=1e-2)
        assert ((D - z) / (2 * D - z)) ** k == pytest.approx(expect, rel=0.1)


def test_deformation_in_requests(can_small):
    r = can_small
    base = {"camera": {"position": [0, 0, 500], "width": 96, "height": 72, "fov_deg": 30},
            "lights": [{"direction": [0.2, 0.3, 1.0]}]}
    plain = r.render_request(base)
    zero = r.render_request({**base, "deformation": [{"op": "bend", "angle_deg": 0, "axis": [1, 0, 0]},
                                                     {"op": "twist", "angle_deg": 0}]})
    np.testing.assert_array_equal(plain.linear, zero.linear)
    side = {**base, "camera": {"position": [500, 0, 0], "width": 96, "height": 72, "fov_deg": 30}}
    bent = r.render_request({**side, "deformation": [{"op": "bend", "angle_deg": 60, "axis": [1, 0, 0]}]})
    changed = (bent.labels != r.render_request(side).labels).mean()
    assert changed > 0.01
    with pytest.raises(ValueError, match="vertices"):
        r.render_request({**base, "deformation": [{"op": "vertices", "positions": [[0, 0, 0]]}]})


def test_truth_command_writes_png_and_npy(tmp_path):
    import json
    import subprocess
    import sys

    import cv2

    req = {"camera": {"position": [0, 100, 500], "fov_deg": 30, "width": 48, "height": 40},
           "lights": [{"direction": [0.3, 0.5, 1.0]}, {"position": [-300, 200, 400], "intensity": 0.5}],
           "deformation": [{"op": "bend", "angle_deg": 60, "axis": [1, 0, 0]},
                           {"op": "twist", "angle_deg": 90, "axis": [0, 1, 0]}],
           "background": [0.0, 0.5, 0.0]}
    path = tmp_path / "req.json"
    path.write_text(json.dumps(req))
    for out in ("truth.png", "truth.npy"):
        res = subprocess.run([sys.executable, "-m", "lightdome", "sim", "truth", "--scene", "can", "--request",
                              str(path), "-o", str(tmp_path / out)], capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stderr
    expect = TruthRenderer("can").render_request(req)
    png = cv2.imread(str(tmp_path / "truth.png"))[..., ::-1]
    np.testing.assert_array_equal(png, expect.image)
    np.testing.assert_allclose(np.load(tmp_path / "truth.npy"), expect.linear, rtol=1e-6)
    assert tuple(png[0, 0]) == (0, 128, 0)  # the request's background
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**req, "deformation": [{"op": "melt"}]}))
    res = subprocess.run([sys.executable, "-m", "lightdome", "sim", "truth", "--scene", "can", "--request",
                          str(bad), "-o", str(tmp_path / "x.png")], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "invalid render request" in res.stderr
