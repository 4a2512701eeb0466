"""Advantages over chunk-level transitions (one place, imported by PPO): GAE, and a group-relative
baseline over repeated plays of one start (``ppo.advantage=group``).

Every transition t of env n carries the value of the state it *leads to* (``next_values``):
the next chunk's observation while the episode goes on, the final observation when the episode was
cut by a time limit (or by the end of the rollout), anything when it terminated (masked out).
Keeping that explicit is what makes truncation bootstrap and termination differ by one flag.
"""

from __future__ import annotations

import torch


def gae(
    rewards: torch.Tensor,  # (T, N) chunk rewards
    values: torch.Tensor,  # (T, N) V(s_t)
    next_values: torch.Tensor,  # (T, N) V(s_{t+1}) of the same episode (final obs when truncated)
    terminated: torch.Tensor,  # (T, N) bool: s_{t+1} is terminal, no bootstrap
    episode_end: torch.Tensor,  # (T, N) bool: terminated or truncated, the recursion stops here
    gamma: float,
    gae_lambda: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and value targets (returns = advantages + values), both (T, N)."""
    not_term = 1.0 - terminated.float()
    not_end = 1.0 - episode_end.float()
    deltas = rewards + gamma * next_values * not_term - values  # (T, N)
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])  # (N,)
    for t in reversed(range(rewards.shape[0])):
        last = deltas[t] + gamma * gae_lambda * not_end[t] * last
        advantages[t] = last
    return advantages, advantages + values


def group_relative(
    rewards: torch.Tensor,  # (T, N) chunk rewards
    episode_end: torch.Tensor,  # (T, N) bool: an episode of env n ends at chunk step t
    group_ids: torch.Tensor,  # (N,) which initial state env n's first episode started from
) -> tuple[torch.Tensor, torch.Tensor]:
    """Critic-free advantages of each env's first episode: its return minus the mean return of the
    other plays of the same start (leave-one-out), given to every chunk of the episode.

    Returns (advantages, first), both (T, N); ``first`` marks the rows of each env's first episode
    (the only ones scored; a start played once has no baseline and gets advantage 0). Plays of one
    start differ only by the exploration noise, so the baseline removes the start's difficulty,
    which a critic would have to learn.
    """
    ends = episode_end.long()
    first = (torch.cumsum(ends, 0) - ends) == 0  # no episode of this env ended before step t
    ret = (rewards * first).sum(0)  # (N,)
    adv = torch.zeros_like(ret)
    for gid in torch.unique(group_ids):
        m = group_ids == gid
        k = int(m.sum())
        if k >= 2:
            adv[m] = (ret[m] - ret[m].mean()) * (k / (k - 1))  # = R_i - mean of the other k - 1
    return adv[None, :].expand_as(rewards) * first, first


def normalize(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Zero-mean, unit-std (per minibatch, as in PPO's advantage normalisation)."""
    if x.numel() < 2:
        return x - x.mean()
    return (x - x.mean()) / (x.std() + eps)
