"""The one module that owns lightdome's geometric conventions. Nothing else redefines them.

Units
    Millimetres everywhere. Degrees at every API and file boundary, radians inside the maths.

World frame
    Origin at the platform's centre of rotation, +Y up, the camera on +Z looking at the origin
    (so world +X is image right and world +Y is image up).

Object pose
    R(α, β, γ) = Ry(α) · Rx(β) · Ry(γ)  — intrinsic Y-X'-Y'' proper Euler angles, matching the rig's
    mechanics: servo 1 turns the whole stage about the vertical, servo 2 tilts it about the (turned) X
    axis, servo 3 spins the object about its own (tilted) vertical axis. A point p given in the object's
    frame is at ``R @ p`` in the world. All rotations are right-handed (counter-clockwise looking down the
    axis towards the origin).

Light arm
    λ swings the lamp about world +Y: the lamp sits at ``lamp_distance · Ry(λ) · ẑ``, so λ = 0 puts the lamp
    at the camera and λ is the angle between the viewing and the lighting direction (seen from the origin).

Patch frame
    n = surface normal, t = texture-u direction projected onto the tangent plane, b = n × t. A direction d
    has local (θ, φ): θ = angle from n, φ = atan2(d·b, d·t) in [-180°, 180°). The BTF of a patch is a
    function of (θl, φl, θv, φv) in this frame.
"""

from __future__ import annotations

import numpy as np

AXES = ("alpha", "beta", "gamma", "lambda")
EULER_CONVENTION = "R = Ry(alpha) @ Rx(beta) @ Ry(gamma); intrinsic Y-X'-Y''; p_world = R @ p_object"
LAMBDA_CONVENTION = "lamp at lamp_distance * Ry(lambda) @ [0, 0, 1]; lambda=0 is the camera direction"
UNITS = {"length": "mm", "angle": "deg"}


def deg2rad(x):
    return np.deg2rad(x)


def rad2deg(x):
    return np.rad2deg(x)


def rot_x(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def object_rotation(alpha_deg: float, beta_deg: float, gamma_deg: float) -> np.ndarray:
    """Rotation taking object coordinates to world coordinates for pose (α, β, γ) in degrees."""
    a, b, g = np.deg2rad([alpha_deg, beta_deg, gamma_deg])
    return rot_y(a) @ rot_x(b) @ rot_y(g)


def euler_from_rotation(R: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`object_rotation`: (α, β, γ) in degrees with β in [0°, 180°].

    At the singularity β = 0 (or 180°) only α ± γ is defined; γ is then reported as 0.
    """
    R = np.asarray(R, dtype=float)
    # R = Ry(a) Rx(b) Ry(g):  R[1,1] = cos b,  R[0,1] = sin a sin b,  R[2,1] = cos a sin b,
    #                          R[1,0] = sin b sin g, R[1,2] = -sin b cos g
    cb = np.clip(R[1, 1], -1.0, 1.0)
    b = np.arccos(cb)
    if np.sin(b) > 1e-9:
        a = np.arctan2(R[0, 1], R[2, 1])
        g = np.arctan2(R[1, 0], -R[1, 2])
    else:
        g = 0.0
        # R = Ry(a ± g) (b=0) or Ry(a) Rx(pi) ...: recover a from the first row
        a = np.arctan2(R[0, 2], R[0, 0]) if cb > 0 else np.arctan2(-R[0, 2], R[0, 0])
    return tuple(float(v) for v in np.rad2deg([a, b, g]))


def lamp_direction(lambda_deg: float) -> np.ndarray:
    """Unit vector from the origin towards the lamp for arm angle λ (degrees)."""
    return rot_y(np.deg2rad(lambda_deg)) @ np.array([0.0, 0.0, 1.0])


def lamp_position(lambda_deg: float, lamp_distance_mm: float) -> np.ndarray:
    return lamp_distance_mm * lamp_direction(lambda_deg)


def camera_position(camera_distance_mm: float) -> np.ndarray:
    return np.array([0.0, 0.0, float(camera_distance_mm)])


def dot(a, b) -> np.ndarray:
    """Dot products over the last axis of (..., 3) vectors (einsum: several times np.sum(a * b, -1))."""
    return np.einsum("...i,...i->...", a, b)


def normalize(v: np.ndarray, axis: int = -1, eps: float = 1e-12) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    if axis in (-1, v.ndim - 1):  # the usual case, (..., 3) vectors: einsum is several times np.linalg.norm
        n = np.sqrt(dot(v, v))[..., None]
    else:
        n = np.linalg.norm(v, axis=axis, keepdims=True)
    return v / np.maximum(n, eps)


def patch_frame(normal: np.ndarray, texture_u: np.ndarray) -> np.ndarray:
    """Orthonormal frame(s) (t, b, n) as rows of a (..., 3, 3) array.

    ``t`` is ``texture_u`` projected onto the plane orthogonal to ``normal``; ``b = n × t``.
    Works on single vectors or stacks of them.
    """
    n = normalize(normal)
    u = np.asarray(texture_u, dtype=float)
    t = normalize(u - np.sum(u * n, axis=-1, keepdims=True) * n)
    b = np.cross(n, t)
    return np.stack([t, b, n], axis=-2)


def local_angles(frame: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(θ, φ) in degrees of world direction(s) in patch frame(s) given as (t, b, n) rows.

    Broadcasts: ``frame`` (..., 3, 3), ``direction`` (..., 3).
    """
    d = normalize(direction)
    local = np.einsum("...ij,...j->...i", frame, d)
    theta = np.degrees(np.arccos(np.clip(local[..., 2], -1.0, 1.0)))
    phi = np.degrees(np.arctan2(local[..., 1], local[..., 0]))
    phi = np.where(phi >= 180.0, phi - 360.0, phi)
    return theta, phi


def direction_from_local(frame: np.ndarray, theta_deg, phi_deg) -> np.ndarray:
    """World direction(s) for local (θ, φ) in degrees; inverse of :func:`local_angles`."""
    th, ph = np.deg2rad(theta_deg), np.deg2rad(phi_deg)
    local = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], axis=-1)
    return np.einsum("...ji,...j->...i", frame, local)


def wrap_degrees(angle_deg):
    """Wrap to [-180°, 180°)."""
    return (np.asarray(angle_deg, dtype=float) + 180.0) % 360.0 - 180.0
