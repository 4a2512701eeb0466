"""Synthetic geometry trajectories (no simulator) for the reward tests."""

from __future__ import annotations

import numpy as np


def _geom(eef, obj, dest, opening, success=False) -> dict:
    return {
        "eef_pos": np.asarray(eef, np.float32),
        "obj_pos": np.asarray(obj, np.float32),
        "dest_pos": np.asarray(dest, np.float32),
        "gripper_opening": float(opening),
        "grasped": False,
        "obj_contact": False,
        "success": bool(success),
    }


def _lerp(a, b, n):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return [a + (b - a) * (i + 1) / n for i in range(n)]


def pick_place(rng: np.random.Generator | None = None, noise: float = 0.0) -> list[dict]:
    """Reach the object, close on it, carry it to the destination, open, retreat (~110 steps)."""
    rng = rng or np.random.default_rng(0)
    obj0 = np.array([0.10, 0.0, 0.02])
    dest = np.array([-0.15, 0.05, 0.02])
    eef = np.array([0.0, 0.2, 0.25])
    held = 0.45
    traj = [_geom(eef, obj0, dest, 1.0)]

    def jitter():
        return rng.normal(0.0, noise, 3) if noise else 0.0

    for p in _lerp(eef, obj0 + [0, 0, 0.10], 20) + _lerp(obj0 + [0, 0, 0.10], obj0, 10):
        traj.append(_geom(p + jitter(), obj0, dest, 1.0))
    for g in np.linspace(1.0, held, 6)[1:]:
        traj.append(_geom(obj0 + jitter(), obj0, dest, g))
    for _ in range(3):
        traj.append(_geom(obj0, obj0, dest, held))
    path = _lerp(obj0, obj0 + [0, 0, 0.1], 8) + _lerp(obj0 + [0, 0, 0.1], dest + [0, 0, 0.1], 25) + _lerp(dest + [0, 0, 0.1], dest, 8)
    for p in path:
        traj.append(_geom(p, p, dest, held, success=False))
    for g in np.linspace(held, 1.0, 5)[1:]:
        traj.append(_geom(dest, dest, dest, g, success=g > 0.9))
    for p in _lerp(dest, dest + [0, 0, 0.15], 20):
        traj.append(_geom(p + jitter(), dest, dest, 1.0, success=True))
    return traj


def grasp_then_drop() -> list[dict]:
    """Grasp the object, lift it, open the gripper away from the destination, hover."""
    obj0 = np.array([0.10, 0.0, 0.02])
    dest = np.array([-0.15, 0.05, 0.02])
    held = 0.45
    traj = [_geom(obj0 + [0, 0, 0.05], obj0, dest, 1.0)]
    for p in _lerp(obj0 + [0, 0, 0.05], obj0, 5):
        traj.append(_geom(p, obj0, dest, 1.0))
    for g in np.linspace(1.0, held, 4)[1:]:
        traj.append(_geom(obj0, obj0, dest, g))
    for p in _lerp(obj0, obj0 + [0, 0, 0.08], 10):
        traj.append(_geom(p, p, dest, held))
    top = obj0 + [0, 0, 0.08]
    for i, g in enumerate(np.linspace(held, 1.0, 3)[1:]):
        traj.append(_geom(top, top - [0, 0, 0.03 * (i + 1)], dest, g))  # the object falls
    for _ in range(15):
        traj.append(_geom(top, obj0, dest, 1.0))  # rests on the table, away from the destination
    return traj


def hover_chatter(steps: int = 200, seed: int = 0) -> list[dict]:
    """The eef bobs in and out of grasp range around a resting object with a chattering gripper."""
    rng = np.random.default_rng(seed)
    obj = np.array([0.10, 0.0, 0.02])
    dest = np.array([-0.15, 0.05, 0.02])
    traj = []
    for t in range(steps):
        dz = 0.03 + 0.03 * np.sin(t * 1.3)  # 0 .. 6 cm above the object: in and out of grasp_distance
        opening = float(np.clip(rng.choice([0.3, 0.5, 0.95, 1.0]) + rng.normal(0, 0.02), 0, 1))
        traj.append(_geom(obj + [rng.normal(0, 0.004), 0, dz], obj, dest, opening))
    return traj
