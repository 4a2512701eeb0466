"""``engine.overlap_update``: the PPO update of iteration k beside the rollout of iteration k+1.

On a CPU box the rollout's inference holds one core and the update another, so running them side
by side makes an iteration about ``max(rollout, update)`` long instead of their sum. The price is a
policy lag of one: rollout k+1 plays the weights of before update k. It acts with an
:class:`ActingCopy` (its own copy of what PPO trains: the action expert, the noise and value
heads; the frozen encoders are the learner's own objects, never copied), the update steps the
learner's parts in a background thread, and after both finish the copy takes the learner's new
weights. Buffer k+1 stores the log-probs of the policy that acted, so PPO's ratio is taken against
the policy that produced the data, and the clip bounds how far the lag can move it.

Nothing either side draws from the global RNGs (the chain noise has the collector's generator,
the minibatches the update's), and both sides run on the same fixed number of intra-op threads
(OpenMP's count is per OS thread, but ``torch.set_num_threads`` also sets MKL's, which is one per
process: two different counts would change the other side's matmuls at a moment that depends on
timing), so a seeded run gives the same numbers whatever the interleaving.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import torch
from torch import nn

from savla.rl.trained_copy import trained_parts_copy

T = TypeVar("T")


# ====================================================================== the acting copy
class ActingCopy:
    """The policy, noise head and value head the collector acts with while the learner's train."""

    def __init__(self, policy: nn.Module, noise: nn.Module, value: nn.Module) -> None:
        self.policy = trained_parts_copy(policy)
        self.noise = copy.deepcopy(noise)
        self.value = copy.deepcopy(value)
        pairs = [(self.policy, policy), (self.noise, noise), (self.value, value)]
        self._copied = [t for mine, theirs in pairs for t in _copied_tensors(mine, theirs)]

    @torch.no_grad()
    def sync(self) -> None:
        """Take the learner's current weights (every tensor this copy holds of its own)."""
        for mine, theirs in self._copied:
            mine.copy_(theirs)


def _copied_tensors(mine: nn.Module, theirs: nn.Module) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(copy's tensor, learner's tensor) for every state entry the copy does not share."""
    src = theirs.state_dict(keep_vars=True)
    return [(t, src[k]) for k, t in mine.state_dict(keep_vars=True).items() if t is not src[k]]


# ====================================================================== the update thread
@dataclass
class Beside(Generic[T]):
    """What one overlapped stretch gave: the update's monitors, the rollout's result, their times."""

    train_stats: dict[str, float]
    rollout: T | None
    """The rollout played beside the update (None when there was none: the pipeline drained)."""
    update_s: float
    rollout_s: float
    overlap_s: float
    """Seconds the update and the rollout both ran: what the overlap saved over running them in turn."""


class UpdateOverlap:
    """Runs updates in one background thread, a rollout with the acting copy beside each."""

    def __init__(self, acting: ActingCopy, update_threads: int) -> None:
        self.acting = acting
        self.update_threads = max(1, update_threads)  # the rollout's own count (MKL's count is process-wide)
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="savla-ppo-update")

    def run(self, update: Callable[[], dict[str, float]], rollout: Callable[[], T] | None) -> Beside[T]:
        """``update`` in the update thread and ``rollout`` (if any) here, then sync the acting copy.

        The update always runs in the same thread at the same thread count, drained or not, so its
        floats do not depend on whether a rollout ran beside it. An error on either side is raised
        only after both have stopped, so nothing is torn down under a running update.
        """
        future = self._executor.submit(self._timed, update)
        r0 = r1 = time.perf_counter()
        played: T | None = None
        try:
            if rollout is not None:
                played = rollout()
                r1 = time.perf_counter()
        finally:
            stats, (u0, u1) = future.result()
        self.acting.sync()
        overlap = max(0.0, min(u1, r1) - max(u0, r0)) if rollout is not None else 0.0
        return Beside(stats, played, u1 - u0, r1 - r0, overlap)

    def _timed(self, update: Callable[[], dict[str, float]]) -> tuple[dict[str, float], tuple[float, float]]:
        torch.set_num_threads(self.update_threads)  # this OS thread's own count; the rollout's is set on its side
        t0 = time.perf_counter()
        stats = update()
        return stats, (t0, time.perf_counter())

    def close(self) -> None:
        self._executor.shutdown(wait=True)
