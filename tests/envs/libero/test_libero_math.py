"""Closed-form checks of the small rotation helpers (no LIBERO package needed)."""

from __future__ import annotations

import numpy as np

from savla.envs.libero.env import quat_xyzw_to_axis_angle
from savla.envs.libero.expert import DOWN, _yaw_matrix, rotation_error


def _exp(r: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vector -> matrix."""
    angle = float(np.linalg.norm(r))
    if angle < 1e-12:
        return np.eye(3)
    k = r / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * kx + (1.0 - np.cos(angle)) * kx @ kx


def test_rotation_error_closes_the_gap() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        current = _exp(rng.normal(size=3))
        target = _exp(rng.normal(size=3))
        r = rotation_error(target, current)
        assert np.linalg.norm(r) <= np.pi + 1e-9
        np.testing.assert_allclose(_exp(r) @ current, target, atol=1e-9)
    np.testing.assert_allclose(rotation_error(DOWN, DOWN), np.zeros(3))
    half_turn = rotation_error(_yaw_matrix(np.pi) @ DOWN, DOWN)  # angle pi: axis from the symmetric part
    np.testing.assert_allclose(np.abs(half_turn), [0.0, 0.0, np.pi], atol=1e-9)


def test_down_orientation_is_a_rotation_pointing_down() -> None:
    assert np.isclose(np.linalg.det(DOWN), 1.0) and np.allclose(DOWN.T @ DOWN, np.eye(3))
    assert np.allclose(DOWN[:, 2], [0.0, 0.0, -1.0])  # the gripper's approach axis points down


def test_quaternion_to_axis_angle() -> None:
    angle, axis = 2.0, np.array([1.0, 2.0, 2.0]) / 3.0
    q = np.append(axis * np.sin(angle / 2), np.cos(angle / 2))  # (x, y, z, w)
    np.testing.assert_allclose(quat_xyzw_to_axis_angle(q), axis * angle, atol=1e-12)
    np.testing.assert_allclose(quat_xyzw_to_axis_angle(-q), axis * angle, atol=1e-12)  # same rotation
    np.testing.assert_allclose(quat_xyzw_to_axis_angle(np.array([0.0, 0.0, 0.0, 1.0])), np.zeros(3))
