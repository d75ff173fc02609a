"""Pin the conventions of docs/design.md: Euler order, λ, patch frames, local angles."""

import numpy as np
import pytest

from lightdome.core import conventions as cv


def test_alpha_turns_about_world_up():
    # +90° about +Y takes +Z (towards the camera) to +X (image right)
    R = cv.object_rotation(90, 0, 0)
    np.testing.assert_allclose(R @ [0, 0, 1], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 1, 0], atol=1e-12)


def test_beta_tilts_about_turned_x_axis():
    # β = +90° tilts the object's +Y (up) towards -Z... right-handed about +X: +Y -> +Z
    np.testing.assert_allclose(cv.object_rotation(0, 90, 0) @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    # with α = 90° first, the tilt axis is the turned X axis (world -Z), so +Y goes to +X
    np.testing.assert_allclose(cv.object_rotation(90, 90, 0) @ [0, 1, 0], [1, 0, 0], atol=1e-12)


def test_gamma_spins_about_object_axis():
    # γ spins about the object's own +Y: after a 90° tilt that axis points at the camera (+Z)
    R = cv.object_rotation(0, 90, 90)
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(R @ [1, 0, 0], cv.object_rotation(0, 90, 0) @ [0, 0, -1], atol=1e-12)


def test_order_is_y_x_y():
    a, b, g = 30.0, 40.0, 50.0
    R = cv.rot_y(np.radians(a)) @ cv.rot_x(np.radians(b)) @ cv.rot_y(np.radians(g))
    np.testing.assert_allclose(cv.object_rotation(a, b, g), R)


@pytest.mark.parametrize("angles", [(10, 20, 30), (-170, 5, 100), (45, 135, -60), (0, 90, 0), (120, 179, 15)])
def test_euler_round_trip(angles):
    R = cv.object_rotation(*angles)
    back = cv.euler_from_rotation(R)
    np.testing.assert_allclose(cv.object_rotation(*back), R, atol=1e-9)
    np.testing.assert_allclose(back, angles, atol=1e-9)


def test_euler_singularity_keeps_rotation():
    for R in (cv.object_rotation(25, 0, 40), cv.object_rotation(25, 180, 40)):
        np.testing.assert_allclose(cv.object_rotation(*cv.euler_from_rotation(R)), R, atol=1e-9)


def test_rotations_are_proper():
    rng = np.random.default_rng(1)
    for a, b, g in rng.uniform(-180, 180, (20, 3)):
        R = cv.object_rotation(a, b, g)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)


def test_lambda_is_angle_between_view_and_light():
    cam = cv.camera_position(600) / 600
    for lam in (0, 30, 90, 150):
        d = cv.lamp_direction(lam)
        assert np.degrees(np.arccos(d @ cam)) == pytest.approx(lam, abs=1e-9)
    # positive λ swings the lamp towards +X (right-handed about +Y)
    np.testing.assert_allclose(cv.lamp_position(90, 800), [800, 0, 0], atol=1e-9)


def test_patch_frame_is_right_handed_and_orthonormal():
    F = cv.patch_frame(np.array([0, 0, 2.0]), np.array([1.0, 0, 0.5]))
    np.testing.assert_allclose(F, np.eye(3), atol=1e-12)  # t = x, b = y, n = z
    rng = np.random.default_rng(0)
    n, u = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    F = cv.patch_frame(n, u)
    np.testing.assert_allclose(F @ np.swapaxes(F, -1, -2), np.broadcast_to(np.eye(3), (50, 3, 3)), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(F), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.cross(F[:, 2], F[:, 0]), F[:, 1], atol=1e-9)


def test_local_angles_known_values():
    F = np.eye(3)
    th, ph = cv.local_angles(F, np.array([0, 0, 1.0]))
    assert th == pytest.approx(0)
    th, ph = cv.local_angles(F, np.array([1.0, 0, 1.0]))
    assert (th, ph) == (pytest.approx(45), pytest.approx(0))
    th, ph = cv.local_angles(F, np.array([0, 1.0, 0]))
    assert (th, ph) == (pytest.approx(90), pytest.approx(90))
    th, ph = cv.local_angles(F, np.array([-1.0, -1e-12, 0]))
    assert -180 <= ph < 180


def test_local_angles_round_trip():
    rng = np.random.default_rng(3)
    F = cv.patch_frame(rng.normal(size=(30, 3)), rng.normal(size=(30, 3)))
    d = cv.normalize(rng.normal(size=(30, 3)))
    th, ph = cv.local_angles(F, d)
    np.testing.assert_allclose(cv.direction_from_local(F, th, ph), d, atol=1e-9)


def test_wrap_degrees():
    np.testing.assert_allclose(cv.wrap_degrees([180, -180, 190, 540, -190]), [-180, -180, -170, -180, 170])
