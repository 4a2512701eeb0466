"""Torch's intra-op thread count for one block of work, and how idle OpenMP threads wait.

A closed-loop rollout is chaotic: the float summation order of a matmul, which follows the thread
count, changes the last bits of an action, and over a hundred steps that can flip an episode's
outcome. Evaluations therefore pin the count; rollouts pick the fastest for their phase.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` intra-op torch threads (0: leave the count), then restore it."""
    import torch  # here, not at the top: the CLI imports this module before torch (passive_openmp_waits)

    prev = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(prev)


def passive_openmp_waits() -> None:
    """Make idle OpenMP threads sleep at once instead of spinning, unless the user chose a policy.

    torch's CPU threads (libgomp) spin after every parallel region by default. On a machine whose
    cores other jobs share, a spinning thread holds a core the other thread of the same region
    needs: SFT at two threads beside other jobs ran 0.52 steps/s spinning and 3.4 passive
    (docs/results/performance.md). libgomp reads the setting once, so this must run before torch
    is imported; it has no effect afterwards.
    """
    if "OMP_WAIT_POLICY" not in os.environ and "GOMP_SPINCOUNT" not in os.environ:
        os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
