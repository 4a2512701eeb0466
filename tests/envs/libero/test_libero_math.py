"""Closed-form checks of the small rotation and distance helpers (no LIBERO package needed)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from savla.envs.libero.env import quat_xyzw_to_axis_angle
from savla.envs.libero.expert import DOWN, _distance, _yaw_matrix, rotation_error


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


def test_distance_to_a_turned_box_is_measured_in_its_own_frame() -> None:
    """A thin wall turned by 45 degrees: its bounding box would swallow points a finger fits beside."""
    yaw = np.pi / 4
    box = SimpleNamespace(geom_type=np.array([6]), geom_size=np.array([[0.10, 0.005, 0.03]]), geom_rbound=np.array([0.11]))
    data = SimpleNamespace(geom_xpos=np.array([[0.0, 0.0, 1.0]]), geom_xmat=np.array([_yaw_matrix(yaw).ravel()]))
    normal = _yaw_matrix(yaw)[:, 1]  # the wall's thin axis in world
    for gap in (0.0, 0.02, 0.05):
        point = np.array([0.0, 0.0, 1.0]) + normal * (0.005 + gap)
        assert _distance(box, data, 0, point) == pytest.approx(gap, abs=1e-9)
    above = np.array([0.0, 0.0, 1.0 + 0.03 + 0.04])
    assert _distance(box, data, 0, above) == pytest.approx(0.04, abs=1e-9)
    sphere = SimpleNamespace(geom_type=np.array([2]), geom_size=np.zeros((1, 3)), geom_rbound=np.array([0.05]))
    assert _distance(sphere, data, 0, np.array([0.2, 0.0, 5.0])) == pytest.approx(0.15)  # horizontal, conservative
