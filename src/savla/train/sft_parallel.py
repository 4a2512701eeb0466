"""One SFT optimiser step's forward and backward, split by rows over threads (``SFTConfig.step_threads``).

Why: at batch 64 the step's matmuls are too small for torch's intra-op threads to keep two cores
busy (two threads ran ~1.2 cores, docs/results/performance.md). Row shards of the batch, each
with its own whole forward and backward in its own thread at one intra-op thread, run side by
side instead: torch releases the GIL inside its kernels, and the autograd engine runs a CPU
backward in the calling thread, in C++.

Each shard returns its gradients through ``torch.autograd.grad`` (no thread accumulates into
``.grad``), its loss scaled by its share of the batch's loss weight, so that the sum the caller
forms, in shard order, is the gradient of the whole batch's masked-mean loss. The noise and flow
times are drawn for the whole batch first, in the calling thread and in the RNG order of the
unsplit loss, so a seeded run is the same whatever the thread count or the threads' timing, up to
float rounding of the split sums.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import torch
from torch import Tensor, nn

from savla.models.policy import FlowDraws, FlowPolicyBase

Grads = tuple[Tensor | None, ...]


def row_shards(batch: int, shards: int) -> list[slice]:
    """``shards`` contiguous row ranges of near-equal size covering ``batch`` rows (fewer when the
    batch has fewer rows: no shard is empty)."""
    n = max(1, min(shards, batch))
    bounds = [batch * i // n for i in range(n + 1)]
    return [slice(bounds[i], bounds[i + 1]) for i in range(n)]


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
        if threads < 2:
            raise ValueError(f"ShardedStep needs at least 2 threads, got {threads}")
        self.policy = policy
        self.params = list(params)
        self.threads = threads
        self.autocast = autocast
        # torch's intra-op thread count is per OS thread: each worker sets its own, once
        self.pool = ThreadPoolExecutor(threads, thread_name_prefix="sft-shard", initializer=torch.set_num_threads, initargs=(1,))

    def _shard(self, batch: dict[str, Any], draws: FlowDraws, weight: float) -> tuple[Tensor, Grads]:
        """Loss and gradients of one shard, both scaled by ``weight`` (runs in a worker)."""
        with torch.enable_grad():
            with self.autocast():
                loss, _ = self.policy.loss(batch, draws)
            scaled = loss * weight  # backward outside autocast, as the one-thread step's
            grads = torch.autograd.grad(scaled, self.params, allow_unused=True)
        return scaled.detach(), grads

    def gradients(self, batch: dict[str, Any]) -> Tensor:
        """Set every parameter's ``.grad`` to the gradient of ``batch``'s loss; return that loss
        (0-dim, detached). Parameters no shard reaches keep ``.grad = None``, as after ``backward``."""
        b, h, a = batch["actions"].shape
        draws = self.policy.flow_draws(b, h, a)  # the whole batch's, here: independent of N and of thread timing
        shards = row_shards(b, self.threads)
        weights = shard_weights(batch, shards)
        futures = [self.pool.submit(self._shard, shard_batch(batch, rows), draws.rows(rows), w) for rows, w in zip(shards, weights)]
        results = [f.result() for f in futures]  # in shard order: the sums below do not depend on which finishes first
        loss = results[0][0]
        acc = list(results[0][1])
        for part_loss, grads in results[1:]:
            loss = loss + part_loss
            both = [i for i, g in enumerate(grads) if g is not None and acc[i] is not None]
            if both:
                torch._foreach_add_([acc[i] for i in both], [grads[i] for i in both])  # type: ignore[misc]
            for i, g in enumerate(grads):
                if g is not None and acc[i] is None:
                    acc[i] = g
        for p, g in zip(self.params, acc):
            p.grad = g
        return loss

    def close(self) -> None:
        self.pool.shutdown(wait=True)
