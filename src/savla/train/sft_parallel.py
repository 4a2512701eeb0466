"""One SFT optimiser step's forward and backward, split by rows over threads (``SFTConfig.step_threads``).

The threads, the row shards and the summing of their gradients are :mod:`savla.train.sharded`'s;
here is what is SFT's own: each shard's loss is scaled by its share of the batch's loss weight, so
that the sum is the gradient of the whole batch's masked-mean loss (two threads ran ~1.2 cores
with intra-op threads alone at batch 64, docs/results/performance.md). The noise and flow times are
drawn for the whole batch first, in the calling thread and in the RNG order of the unsplit loss, so
a seeded run is the same whatever the thread count or the threads' timing, up to float rounding of
the split sums.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from savla.models.policy import FlowDraws, FlowPolicyBase
from savla.train.sharded import Grads, ShardPool, row_shards

__all__ = ["ShardedStep", "row_shards", "shard_weights"]


def shard_weights(batch: dict[str, Any], shards: Sequence[slice]) -> list[float]:
    """Each shard's share of the batch's loss normaliser.

    ``loss`` is a masked mean: summed squared error over valid action steps divided by their
    count (every element when the batch has no ``action_mask``). A shard's own mean times its
    share of the count is its part of the batch's mean; a shard with no valid step has loss 0.
    """
    mask = batch.get("action_mask")
    if mask is None:
        total = sum(s.stop - s.start for s in shards)
        return [(s.stop - s.start) / total for s in shards]
    counts = [int(mask[s].sum()) for s in shards]  # valid action steps per shard
    total = sum(counts)
    return [c / total if total else 0.0 for c in counts]


def shard_batch(batch: dict[str, Any], rows: slice) -> dict[str, Any]:
    """The rows ``rows`` of every entry (tensors with a leading batch dim, lists of strings)."""
    return {k: v[rows] for k, v in batch.items()}


class ShardedStep:
    """A persistent pool of ``threads`` workers, each at one intra-op torch thread, that computes
    one batch's loss gradient shard by shard; :meth:`gradients` leaves it in the parameters' ``.grad``."""

    def __init__(self, policy: FlowPolicyBase, params: Sequence[nn.Parameter], threads: int,
                 autocast: Callable[[], contextlib.AbstractContextManager]) -> None:
        """``autocast``: a fresh context of the step's precision; autocast (like grad mode) is
        per thread, so each worker enters its own."""
        self.policy = policy
        self.params = list(params)
        self.threads = threads
        self.autocast = autocast
        self.pool = ShardPool(self.params, threads, name="sft-shard")

    def _shard(self, batch: dict[str, Any], draws: FlowDraws, weight: float) -> tuple[Tensor, Grads, None]:
        """Loss and gradients of one shard, both scaled by ``weight`` (runs in a worker)."""
        with torch.enable_grad():
            with self.autocast():
                loss, _ = self.policy.loss(batch, draws)
            scaled = loss * weight  # backward outside autocast, as the one-thread step's
            grads = torch.autograd.grad(scaled, self.params, allow_unused=True)
        return scaled.detach(), grads, None

    def gradients(self, batch: dict[str, Any]) -> Tensor:
        """Set every parameter's ``.grad`` to the gradient of ``batch``'s loss; return that loss
        (0-dim, detached). Parameters no shard reaches keep ``.grad = None``, as after ``backward``."""
        b, h, a = batch["actions"].shape
        draws = self.policy.flow_draws(b, h, a)  # the whole batch's, here: independent of N and of thread timing
        shards = row_shards(b, self.threads)
        weights = shard_weights(batch, shards)
        jobs = [lambda r=rows, w=w: self._shard(shard_batch(batch, r), draws.rows(r), w) for rows, w in zip(shards, weights)]
        loss, _ = self.pool.gradients(jobs)
        return loss

    def close(self) -> None:
        self.pool.close()
