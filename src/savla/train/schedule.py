"""The learning-rate schedule every trainer here uses: linear warm-up, then cosine decay.

One definition for SFT, spatial-encoder pretraining and its distillation, so that a schedule
setting means the same thing in each of their configs.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol


class WarmupCosine(Protocol):
    """The fields :func:`lr_at` reads (SFTConfig, SpatialPretrainConfig, SpatialDistillConfig)."""

    lr: float
    warmup_steps: int
    steps: int
    min_lr_ratio: float


def lr_at(step: int, cfg: WarmupCosine) -> float:
    """Linear warm-up, then cosine decay from ``lr`` to ``lr * min_lr_ratio``."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(cfg.steps - cfg.warmup_steps, 1)
    cos = 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))
    return cfg.lr * (cfg.min_lr_ratio + (1.0 - cfg.min_lr_ratio) * cos)


@dataclass(frozen=True)
class _Unit:
    warmup_steps: int
    steps: int
    min_lr_ratio: float
    lr: float = 1.0


def lr_factor(cfg: WarmupCosine) -> Callable[[int], float]:
    """The schedule as a multiple of ``cfg.lr`` (what ``torch.optim.lr_scheduler.LambdaLR`` takes)."""
    unit = _Unit(cfg.warmup_steps, cfg.steps, cfg.min_lr_ratio)
    return lambda step: lr_at(step, unit)
