"""Critic for PPO: a small MLP on the pooled (frozen, cached) prefix features.

The value sees the same observation embedding as the action expert but none of the chain, so one
value per chunk-level decision; its input is detached, so the critic never moves the encoders.
With ``time_input`` it also reads how much of the episode's time limit has passed: the return left
from one scene depends on how many steps remain to finish the task (Pardo et al., 2018, "Time Limits
in Reinforcement Learning"), which the images do not show.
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
    time_input: bool = False
    """Also read the fraction of the episode's time limit already used (0 at the reset, 1 at the
    limit). The rollout then ends a time-limited episode with value 0 instead of bootstrapping V of
    its last observation: success counts only within the limit, in training as in evaluation. Measured in
    the quickstart: no gain over two RL seeds (+23.6 / +13.2 against +25.0 / +16.7: docs/results/rl.md)."""

    def __post_init__(self) -> None:
        if self.hidden <= 0 or self.layers <= 0:
            raise ValueError("value head hidden and layers must be positive")


class ValueHead(nn.Module):
    """V(obs) from pooled prefix features ``(B, D) -> (B,)``."""

    def __init__(self, feat_dim: int, cfg: ValueHeadConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or ValueHeadConfig()
        self.cfg = cfg
        dims = [feat_dim + int(cfg.time_input)] + [cfg.hidden] * cfg.layers
        blocks: list[nn.Module] = [nn.LayerNorm(feat_dim)]  # over the features only; the time joins after it
        for d_in, d_out in zip(dims[:-1], dims[1:]):
            blocks += [nn.Linear(d_in, d_out), nn.SiLU()]
        out = nn.Linear(dims[-1], 1)
        nn.init.zeros_(out.weight)  # start at V = 0: the first advantages are the returns
        nn.init.zeros_(out.bias)
        self.net = nn.Sequential(*blocks, out)

    def forward(self, pooled: torch.Tensor, elapsed: torch.Tensor | None = None) -> torch.Tensor:
        """``pooled`` (B, D); ``elapsed`` (B,): the fraction of the time limit used, needed with ``time_input``."""
        x = self.net[0](pooled.detach())
        if self.cfg.time_input:
            if elapsed is None:
                raise ValueError("this value head reads the episode's elapsed time (value.time_input); pass elapsed")
            x = torch.cat([x, elapsed.to(x).reshape(-1, 1)], dim=-1)
        return self.net[1:](x).squeeze(-1)  # (B,)
