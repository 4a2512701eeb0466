"""Corrective demos: the expert's episode executed with noisy actions, its own actions recorded as labels."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from savla import envs
from savla.envs.experts import POSE_DIMS, ActionNoise, run_expert_episode
from savla.errors import SavlaError


class _Executed(gym.Wrapper):
    """Records the actions the env is stepped with."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.executed: list[np.ndarray] = []

    def step(self, action):
        self.executed.append(np.array(action, dtype=np.float32))
        return self.env.step(action)


def _play(noise: ActionNoise | None, seed: int = 0) -> tuple[list[np.ndarray], list[np.ndarray], object]:
    base = envs.make_env("left-cube-plate", image_size=8)
    env = _Executed(base)
    labels: list[np.ndarray] = []
    try:
        out = run_expert_episode(env, envs.make_expert(base), seed=seed, options={"sample": 0}, noise=noise,
                                 on_step=lambda obs, a, r, d: labels.append(np.array(a)))
    finally:
        env.close()
    return labels, env.executed, out


def test_noise_moves_the_executed_actions_and_the_labels_are_the_experts_own():
    noise = ActionNoise(std=0.5, hold=3, steps=6)
    labels, executed, out = _play(noise)
    assert out.success and len(labels) == len(executed) == out.steps
    diff = np.stack(executed) - np.stack(labels)  # (T, 7)
    assert np.abs(diff[:6, :POSE_DIMS]).max() > 0.05  # the first steps are pushed
    np.testing.assert_array_equal(diff[6:], 0.0)  # then executed as chosen
    np.testing.assert_array_equal(diff[:, POSE_DIMS], 0.0)  # never the gripper
    assert np.abs(np.stack(executed)).max() <= 1.0  # clipped to the action box
    # each draw held for 3 steps: the unclipped noise repeats within a block (checked where no clip bit)
    push = noise.sampler(0)
    assert push is not None
    np.testing.assert_array_equal(push(0), push(2))
    assert not np.array_equal(push(2), push(3))
    np.testing.assert_array_equal(push(6), 0.0)
    # the labels are the expert's answers to where the push left the hand: not the clean episode's labels
    clean_labels, clean_executed, clean = _play(None)
    np.testing.assert_array_equal(np.stack(clean_labels), np.stack(clean_executed))
    assert clean.success and not np.allclose(clean_labels[3], labels[3])
    hand = np.array([g["eef_pos"] for g in out.geometries[:8]])
    clean_hand = np.array([g["eef_pos"] for g in clean.geometries[:8]])
    assert np.linalg.norm(hand - clean_hand, axis=1).max() > 0.02  # the push displaced the hand by centimetres


def test_noise_is_reproducible_per_episode_seed_and_off_when_asked():
    a, b = ActionNoise(std=0.3, hold=2).sampler(5), ActionNoise(std=0.3, hold=2).sampler(5)
    assert a is not None and b is not None
    for step in range(10):
        np.testing.assert_array_equal(a(step), b(step))
    other = ActionNoise(std=0.3, hold=2).sampler(6)
    assert other is not None and not np.array_equal(a(0), other(0))
    assert ActionNoise().sampler(0) is None and not ActionNoise().active
    assert ActionNoise(std=0.5, fraction=0.0).sampler(0) is None
    noisy = sum(ActionNoise(std=0.5, fraction=0.5).sampler(s) is not None for s in range(200))
    assert 70 < noisy < 130  # about half the episodes
    labels, executed, _ = _play(ActionNoise(std=0.0, hold=3))
    np.testing.assert_array_equal(np.stack(labels), np.stack(executed))


@pytest.mark.parametrize("kwargs", [{"std": -0.1}, {"hold": 0}, {"steps": -1}, {"fraction": 1.5}])
def test_bad_noise_settings_are_one_line_errors(kwargs):
    with pytest.raises(SavlaError, match="action noise needs"):
        ActionNoise(**kwargs)
