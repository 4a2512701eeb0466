"""A training step's forward and backward split by rows over threads: the part SFT's and the spatial
encoder's pretraining steps share (``step_threads``).

Why: at the batch sizes we train on two cores (64 chunks in SFT, 16 two-view scenes in spatial
pretraining) the step's matmuls are too small for torch's intra-op threads to keep two cores busy.
Row shards of the batch, each with its own whole forward and backward in its own thread at one
intra-op thread, run side by side instead: torch releases the GIL inside its kernels, and the
autograd engine runs a CPU backward in the calling thread, in C++.

Each shard returns its gradients through ``torch.autograd.grad`` (no thread accumulates into
``.grad``), its loss already scaled to its part of the whole batch's loss, and the pool sums them in
shard order, so the result does not depend on which thread finishes first.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import torch
from torch import Tensor, nn

Grads = tuple[Tensor | None, ...]
ShardResult = tuple[Tensor, Grads, Any]
"""What one shard's job returns: its scaled loss (0-dim, detached), its gradients, anything else (logged parts)."""


def row_shards(batch: int, shards: int) -> list[slice]:
    """``shards`` contiguous row ranges of near-equal size covering ``batch`` rows (fewer when the
    batch has fewer rows: no shard is empty)."""
    n = max(1, min(shards, batch))
    bounds = [batch * i // n for i in range(n + 1)]
    return [slice(bounds[i], bounds[i + 1]) for i in range(n)]


class ShardPool:
    """A persistent pool of ``threads`` workers, each at one intra-op torch thread, that runs one
    job per shard and leaves the summed gradients in the parameters' ``.grad``."""

    def __init__(self, params: Sequence[nn.Parameter], threads: int, name: str = "shard") -> None:
        if threads < 2:
            raise ValueError(f"a sharded step needs at least 2 threads, got {threads}")
        self.params = list(params)
        self.threads = threads
        # torch's intra-op thread count is per OS thread: each worker sets its own, once
        self.pool = ThreadPoolExecutor(threads, thread_name_prefix=name, initializer=torch.set_num_threads, initargs=(1,))

    def gradients(self, jobs: Sequence[Callable[[], ShardResult]]) -> tuple[Tensor, list[Any]]:
        """Run ``jobs`` (one per shard) in the pool; set every parameter's ``.grad`` to the sum of their
        gradients (None where no shard reaches it, as after ``backward``); return the summed loss
        and each job's extra, in shard order."""
        results = [f.result() for f in [self.pool.submit(job) for job in jobs]]  # in shard order
        loss = results[0][0]
        acc = list(results[0][1])
        for part_loss, grads, _ in results[1:]:
            loss = loss + part_loss
            both = [i for i, g in enumerate(grads) if g is not None and acc[i] is not None]
            if both:
                torch._foreach_add_([acc[i] for i in both], [grads[i] for i in both])  # type: ignore[misc]
            for i, g in enumerate(grads):
                if g is not None and acc[i] is None:
                    acc[i] = g
        for p, g in zip(self.params, acc):
            p.grad = g
        return loss, [r[2] for r in results]

    def close(self) -> None:
        self.pool.shutdown(wait=True)
