"""Vector envs batch observations (Text instruction included) and geometry infos per key."""

from __future__ import annotations

import numpy as np
import pytest

from savla.envs import contract, make_vector_env
from savla.errors import SavlaError

TASKS = ["left-cube-plate", "can-left-plate"]


def _check_batch(venv):
    obs, info = venv.reset(seed=[0, 1])
    assert obs["agentview"].shape == (2, 16, 16, 3) and obs["agentview"].dtype == np.uint8
    assert obs["proprio"].shape == (2, contract.PROPRIO_DIM)
    assert list(obs["instruction"]) == [
        "pick up the left red cube and place it on the plate",
        "pick up the blue can and place it on the left plate",
    ]
    assert info["geometry"]["eef_pos"].shape == (2, 3)
    actions = np.zeros((2, contract.ACTION_DIM), np.float32)
    actions[:, 0] = [1.0, -1.0]
    obs, reward, terminated, truncated, info = venv.step(actions)
    assert reward.shape == (2,) and terminated.shape == (2,)
    assert info["geometry"]["success"].shape == (2,) and info["geometry"]["success"].dtype == bool
    assert info["geometry"]["eef_pos"][0, 0] > info["geometry"]["eef_pos"][1, 0]  # moved opposite ways
    return obs


def test_sync_vector_env():
    venv = make_vector_env(TASKS, image_size=16, asynchronous=False)
    try:
        _check_batch(venv)
    finally:
        venv.close()


def test_async_vector_env_matches_sync():
    sync = make_vector_env(TASKS, image_size=16, asynchronous=False, perturb="camera:2")
    asyn = make_vector_env(TASKS, image_size=16, asynchronous=True, perturb="camera:2")
    try:
        a = _check_batch(sync)
        b = _check_batch(asyn)
        np.testing.assert_array_equal(a["agentview"], b["agentview"])
        np.testing.assert_array_equal(a["proprio"], b["proprio"])
    finally:
        sync.close()
        asyn.close()


def test_vector_env_bad_input():
    with pytest.raises(SavlaError):
        make_vector_env([])
    with pytest.raises(SavlaError):
        make_vector_env(["nope"])


def test_per_env_reset_options_as_lists():
    """One options dict reaches every env; list entries are picked by the env's index."""
    venv = make_vector_env(["left-cube-plate", "left-cube-plate"], image_size=16, asynchronous=False)
    try:
        obs, info = venv.reset(seed=[3, 3], options={"sample": [5, 5], "perturb": [None, "camera:4"]})
        assert list(info["sample"]) == [5, 5]
        np.testing.assert_array_equal(info["geometry"]["obj_pos"][0], info["geometry"]["obj_pos"][1])
        assert not np.array_equal(obs["agentview"][0], obs["agentview"][1])
        with pytest.raises(SavlaError):
            venv.reset(seed=0, options={"sample": [1, 2, 3][:1]})
    finally:
        venv.close()


def test_expert_actions_through_the_vector_api():
    """Workers carry their own expert: demos can be collected from a vector env."""
    venv = make_vector_env(["left-cube-plate", "green-can-plate"], image_size=8, asynchronous=False)
    try:
        venv.reset(seed=[0, 1])
        done = np.zeros(2, bool)
        for _ in range(120):
            actions = np.stack(venv.call("expert_action"))  # (2, 7)
            _, _, terminated, _, info = venv.step(actions)
            done |= terminated
            if done.all():
                break
        assert done.all()
    finally:
        venv.close()
