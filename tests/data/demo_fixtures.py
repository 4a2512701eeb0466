"""Synthetic episodes for the data tests (no simulator needed)."""

from __future__ import annotations

import numpy as np

from savla.data import Episode


def make_episode(length: int, task: str = "pick_cube", size: int = 8, seed: int = 0, perturb: str | None = None) -> Episode:
    """An episode of random images/proprio and actions whose values encode the step index."""
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, (length, 7)).astype(np.float32)
    actions[:, 0] = np.arange(length) / 100.0  # step index readable from the action
    dones = np.zeros(length, bool)
    dones[-1] = True
    proprio = rng.normal(size=(length, 7)).astype(np.float32)
    proprio[:, 6] = rng.uniform(0, 1, length)
    return Episode(
        agentview=rng.integers(0, 256, (length, size, size, 3), dtype=np.uint8),
        wrist=rng.integers(0, 256, (length, size, size, 3), dtype=np.uint8),
        proprio=proprio,
        actions=actions,
        rewards=dones.astype(np.float32),
        dones=dones,
        task=task,
        instruction=f"do {task.replace('_', ' ')}",
        perturb=perturb,
    )
