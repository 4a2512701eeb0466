"""Critic for PPO: a small MLP on the pooled (frozen, cached) prefix features.

The value sees the same observation embedding as the action expert but none of the chain, so one
value per chunk-level decision; its input is detached, so the critic never moves the encoders.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass
class ValueHeadConfig:
    """Shape of the critic MLP."""

    hidden: int = 256
    """Width of the hidden layers."""
    layers: int = 2
    """Number of hidden layers."""

    def __post_init__(self) -> None:
        if self.hidden <= 0 or self.layers <= 0:
            raise ValueError("value head hidden and layers must be positive")


class ValueHead(nn.Module):
    """V(obs) from pooled prefix features ``(B, D) -> (B,)``."""

    def __init__(self, feat_dim: int, cfg: ValueHeadConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or ValueHeadConfig()
        self.cfg = cfg
        dims = [feat_dim] + [cfg.hidden] * cfg.layers
        blocks: list[nn.Module] = [nn.LayerNorm(feat_dim)]
        for d_in, d_out in zip(dims[:-1], dims[1:]):
            blocks += [nn.Linear(d_in, d_out), nn.SiLU()]
        out = nn.Linear(dims[-1], 1)
        nn.init.zeros_(out.weight)  # start at V = 0: the first advantages are the returns
        nn.init.zeros_(out.bias)
        self.net = nn.Sequential(*blocks, out)

    def forward(self, pooled: torch.Tensor) -> torch.Tensor:
        return self.net(pooled.detach()).squeeze(-1)  # (B,)
