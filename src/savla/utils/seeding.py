"""Per-episode random streams: an evaluation replays exactly whatever else the process ran before.

The chain's noise (x_1 of the deterministic ODE, every step's noise of a sampled chain) is drawn
from a generator owned by the episode, keyed by its env seed, never from torch's global stream,
whose state depends on what ran earlier in the process (other evaluations, training).
"""

from __future__ import annotations

import numpy as np
import torch


def episode_generator(key: int) -> torch.Generator:
    """The chain-noise generator of the episode with env seed ``key`` (decorrelated from that seed)."""
    state = np.random.SeedSequence([int(key), 0x5A7A]).generate_state(1, dtype=np.uint64)[0]
    return torch.Generator().manual_seed(int(state))


class EpisodeGenerators:
    """One generator per live episode; finished episodes' generators are dropped."""

    def __init__(self) -> None:
        self.live: dict[int, torch.Generator] = {}

    def for_batch(self, episodes: list[int | None]) -> list[torch.Generator | None]:
        """The generator of each worker's episode (None for an idle worker), created on first use."""
        self.live = {k: g for k, g in self.live.items() if k in episodes}
        return [None if key is None else self.live.setdefault(key, episode_generator(key)) for key in episodes]
