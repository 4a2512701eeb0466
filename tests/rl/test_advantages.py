"""GAE against hand-worked numbers: bootstrap on truncation, none on termination."""

from __future__ import annotations

import pytest
import torch

from savla.rl.advantages import gae, normalize


def test_gae_hand_worked() -> None:
    gamma, lam = 0.9, 0.5
    # columns: env 0 runs through (cut by the rollout end), env 1 terminates at t=1,
    # env 2 hits its time limit at t=0 (final-obs value 3.0) and starts a new episode.
    rewards = torch.tensor([[1.0, 0.0, 1.0], [0.0, 1.0, 0.0], [2.0, 0.5, 0.0]])
    values = torch.tensor([[0.5, 1.0, 0.0], [1.0, 2.0, 0.5], [1.5, 0.2, 0.5]])
    next_values = torch.tensor([[1.0, 2.0, 3.0], [1.5, 99.0, 0.5], [2.0, 0.4, 1.0]])
    terminated = torch.tensor([[False, False, False], [False, True, False], [False, False, False]])
    episode_end = torch.tensor([[False, False, True], [False, True, False], [True, True, True]])
    adv, ret = gae(rewards, values, next_values, terminated, episode_end, gamma, lam)
    expected = torch.tensor([[2.02325, 0.35, 3.7], [1.385, -1.0, 0.13], [2.3, 0.66, 0.4]])
    torch.testing.assert_close(adv, expected)
    torch.testing.assert_close(ret, expected + values)


def test_termination_is_not_bootstrapped() -> None:
    r = torch.tensor([[1.0]])
    v = torch.tensor([[0.0]])
    nv = torch.tensor([[3.0]])
    end = torch.tensor([[True]])
    trunc_adv, _ = gae(r, v, nv, torch.tensor([[False]]), end, 0.9, 0.95)
    term_adv, _ = gae(r, v, nv, torch.tensor([[True]]), end, 0.9, 0.95)
    assert trunc_adv.item() == pytest.approx(1.0 + 0.9 * 3.0)
    assert term_adv.item() == pytest.approx(1.0)


def test_lambda_one_gives_discounted_returns() -> None:
    r = torch.tensor([[1.0], [2.0], [3.0]])
    v = torch.zeros(3, 1)
    nv = torch.zeros(3, 1)
    term = torch.tensor([[False], [False], [True]])
    adv, _ = gae(r, v, nv, term, term, 0.5, 1.0)
    torch.testing.assert_close(adv[:, 0], torch.tensor([1 + 0.5 * 2 + 0.25 * 3, 2 + 0.5 * 3, 3.0]))


def test_normalize() -> None:
    x = normalize(torch.tensor([1.0, 2.0, 3.0, 10.0]))
    assert abs(x.mean().item()) < 1e-6 and abs(x.std().item() - 1) < 1e-5


def test_group_relative_hand_worked() -> None:
    from savla.rl.advantages import group_relative

    # envs 0-2 started the same episode (group 5), env 3 played its start alone (group 7).
    # env 0 ends at t=1 and plays a second episode (t=2, not scored); env 2 ends at t=0.
    rewards = torch.tensor([[1.0, 0.0, 0.5, 2.0], [1.0, 0.0, 9.0, 1.0], [7.0, 1.0, 9.0, 1.0]])
    episode_end = torch.tensor([[False, False, True, False], [True, False, False, False], [True, True, True, True]])
    adv, first = group_relative(rewards, episode_end, torch.tensor([5, 5, 5, 7]))
    # first-episode returns 2, 1, 0.5 (group 5) and 4: each minus the mean of the others in its group
    assert first.tolist() == [[True, True, True, True], [True, True, False, True], [False, True, False, True]]
    expected = torch.tensor([[1.25, -0.25, -1.0, 0.0], [1.25, -0.25, 0.0, 0.0], [0.0, -0.25, 0.0, 0.0]])
    torch.testing.assert_close(adv, expected)
