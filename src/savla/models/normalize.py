"""Action / proprio normalisation as torch buffers, derived from :class:`savla.data.stats.NormStats`.

The statistics themselves (and their JSON file) belong to ``savla.data.stats``; the policy only
needs an affine map ``x_norm = (x - offset) / scale`` per dimension on its own device. The map is
read off the stats through their public ``normalize`` so both sides can never disagree.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from savla.data.stats import ArrayStats, NormMode, NormStats


def affine_of(stats: ArrayStats, mode: NormMode) -> tuple[np.ndarray, np.ndarray]:
    """(offset, scale) with ``stats.normalize(x) == (x - offset) / scale``."""
    zero = np.zeros((1, stats.dim), dtype=np.float64)
    one = np.ones((1, stats.dim), dtype=np.float64)
    n0 = stats.normalize(zero, mode)[0]  # = -offset / scale
    n1 = stats.normalize(one, mode)[0]  # = (1 - offset) / scale
    scale = 1.0 / (n1 - n0)
    return -n0 * scale, scale


class Normalizer(nn.Module):
    """Affine normaliser of one quantity (actions or proprio) with non-persistent buffers."""

    def __init__(self, stats: ArrayStats, mode: NormMode) -> None:
        super().__init__()
        offset, scale = affine_of(stats, mode)
        self.register_buffer("offset", torch.as_tensor(offset, dtype=torch.float32), persistent=False)  # (D,)
        self.register_buffer("scale", torch.as_tensor(scale, dtype=torch.float32), persistent=False)  # (D,)

    def normalize(self, x: Tensor) -> Tensor:
        return (x.float() - self.offset) / self.scale

    def unnormalize(self, x: Tensor) -> Tensor:
        return x * self.scale + self.offset


def identity_stats(action_dim: int, proprio_dim: int) -> NormStats:
    """Stats that normalise nothing (offset 0, scale 1): for tests and untrained policies."""

    def unit(d: int) -> ArrayStats:
        z, o = np.zeros(d), np.ones(d)
        return ArrayStats(mean=z, std=o, min=-o, max=o, q01=-o, q99=o)

    return NormStats(action=unit(action_dim), proprio=unit(proprio_dim), num_samples=0)
