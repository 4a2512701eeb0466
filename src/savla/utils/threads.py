"""Torch's intra-op thread count for one block of work.

A closed-loop rollout is chaotic: the float summation order of a matmul, which follows the thread
count, changes the last bits of an action, and over a hundred steps that can flip an episode's
outcome. Evaluations therefore pin the count; rollouts pick the fastest for their phase.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` intra-op torch threads (0: leave the count), then restore it."""
    prev = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(prev)
