"""A tiny flow-matching policy with the FlowMatchingPolicy interface, for the RL math tests only."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass
class DoubleConfig:
    horizon: int = 8
    n_exec: int = 5
    num_steps: int = 4
    action_dim: int = 7
    obs_dim: int = 5
    dim: int = 16


@dataclass
class DoublePrefix:
    pooled: torch.Tensor  # (B, D)

    def detach(self) -> "DoublePrefix":
        return DoublePrefix(self.pooled.detach())

    def index(self, idx: torch.Tensor) -> "DoublePrefix":
        return DoublePrefix(self.pooled[idx])

    def to(self, device: torch.device | str) -> "DoublePrefix":
        return DoublePrefix(self.pooled.to(device))

    @classmethod
    def cat(cls, items: list["DoublePrefix"]) -> "DoublePrefix":
        return cls(torch.cat([p.pooled for p in items]))


class DoublePolicy(nn.Module):
    """v = MLP(x_t, t, pooled obs) per action; each of the S chunk queries is independent."""

    bf16_prefix = True  # encode_prefix takes bf16, as FlowMatchingPolicy's

    def __init__(self, cfg: DoubleConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or DoubleConfig()
        c = self.cfg
        self.encoder = nn.Linear(c.obs_dim, c.dim)
        self.inp = nn.Linear(c.action_dim + 1 + c.dim, c.dim)
        self.mix = nn.Linear(c.dim * c.horizon, c.dim * c.horizon)
        self.out = nn.Linear(c.dim, c.action_dim)

    def encode_prefix(self, obs: torch.Tensor, *, bf16: bool = False) -> DoublePrefix:
        """``bf16``: the encoder under bfloat16 autocast, the prefix float32 (as FlowMatchingPolicy's)."""
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            return DoublePrefix(torch.tanh(self.encoder(obs)).float())

    def prefix_kv(self, prefix: DoublePrefix) -> None:
        return None

    def expert_velocity(self, prefix: DoublePrefix, x_t: torch.Tensor, t: torch.Tensor, kv: None = None):
        B, S, H, A = x_t.shape
        cond = prefix.pooled[:, None, None].expand(B, S, H, -1)
        tt = t[:, :, None, None].expand(B, S, H, 1)
        h = torch.tanh(self.inp(torch.cat([x_t, tt, cond], -1)))  # (B, S, H, D)
        h = h + torch.tanh(self.mix(h.reshape(B, S, -1))).reshape(B, S, H, -1)
        return self.out(h), h


class DoubleVLA(DoublePolicy):
    """The double with the observation side of the policy interface: proprio is the observation."""

    def preprocess(self, obs: dict) -> torch.Tensor:
        import numpy as np

        return torch.as_tensor(np.asarray(obs["proprio"], dtype=np.float32)[:, : self.cfg.obs_dim])

    def unnormalize_actions(self, a: torch.Tensor) -> torch.Tensor:
        return a
