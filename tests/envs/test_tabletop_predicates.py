"""Success predicates: setting the object's pose directly decides success, nothing else."""

from __future__ import annotations

import numpy as np
import pytest

from savla.envs.tabletop.predicates import in_tray, on_plate
from savla.envs.tabletop.scene import KINDS


def _settle_far_hand(env):
    """Move the open hand well away so it cannot touch the object."""
    env.robot.reset(np.array([0.3, 0.3, 0.35]), np.array([1.0, 0, 0, 0]))


@pytest.mark.parametrize("task", ["left-cube-plate", "right-cube-tray", "green-can-plate", "cube-right-tray"])
def test_object_on_destination_succeeds_elsewhere_not(small_env, task):
    env = small_env(task).unwrapped
    env.reset(seed=0)
    _settle_far_hand(env)
    half = KINDS[env.task.kind(env.task.target)].half_height
    dest = env.geometry()["dest_pos"].astype(np.float64)
    env.set_object_pos(env.task.target, dest + np.array([0, 0, half + 0.001]))
    assert env.geometry()["success"]
    # next to the destination, on the table
    env.set_object_pos(env.task.target, dest + np.array([0.15, 0.0, half - dest[2] + 0.001]))
    assert not env.geometry()["success"]
    # above the destination, in the air
    env.set_object_pos(env.task.target, dest + np.array([0, 0, half + 0.1]))
    assert not env.geometry()["success"]


def test_object_on_the_wrong_look_alike_destination_fails(small_env):
    env = small_env("can-left-plate").unwrapped  # the right plate is the wrong one
    env.reset(seed=0)
    _settle_far_hand(env)
    wrong = env.object_pos("plate_b")
    env.set_object_pos("can", wrong + np.array([0, 0, KINDS["plate"].top + 0.031]))
    assert not env.geometry()["success"]


def test_success_needs_release(small_env):
    """Held in the closed fingers over the plate is not success; after opening and leaving, it is."""
    env = small_env("left-cube-plate").unwrapped
    env.reset(seed=0)
    dest = env.geometry()["dest_pos"].astype(np.float64)
    spot = dest + np.array([0, 0, 0.0205])
    env.set_object_pos("cube_a", spot)
    env.robot.reset(spot + np.array([0, 0, -0.0005]), np.array([1.0, 0, 0, 0]))
    for _ in range(4):
        *_, info = env.step(np.array([0, 0, 0, 0, 0, 0, 1], np.float32))
    assert info["geometry"]["grasped"] and not info["success"]
    for _ in range(4):
        *_, info = env.step(np.array([0, 0, 0, 0, 0, 0, -1], np.float32))
    for _ in range(4):
        *_, info = env.step(np.array([0, 0, 1, 0, 0, 0, -1], np.float32))
    assert not info["geometry"]["grasped"] and info["success"]


def test_pure_predicates():
    plate = np.array([0.1, 0.0, 0.0])
    top = KINDS["plate"].top
    assert on_plate(np.array([0.12, 0.01, top + 0.02]), 0.02, plate)
    assert not on_plate(np.array([0.19, 0.0, top + 0.02]), 0.02, plate)
    tray = np.array([0.0, 0.0, 0.0])
    floor = KINDS["tray"].top
    assert in_tray(np.array([0.05, 0.03, floor + 0.02]), 0.02, tray, 0.0)
    assert not in_tray(np.array([0.05, 0.07, floor + 0.02]), 0.02, tray, 0.0)  # on the wall line
    assert in_tray(np.array([0.0, 0.065, floor + 0.02]), 0.02, tray, np.pi / 2)  # rotated tray: y is long
