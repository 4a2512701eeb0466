"""A behaviour-cloning term beside PPO: the flow-matching loss of the trainable expert on demo chunks.

On-policy RL reinforces only what the policy already does sometimes: a start it never solves (a
large robot-initial-state or camera perturbation) gives every play the same failure and no
gradient. Demos of such starts (the scripted expert solves them from the simulator's state) give
the expert a target there: each PPO minibatch adds ``coef`` x the SFT loss of one demo batch, so
RL keeps the demo behaviour within reach while it improves on it. The frozen encoders' outputs for
every demo frame are cached once (as in SFT); the noise and flow times of each demo batch are drawn
from the update's own generator, so a resumed run replays the same demo batches.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from savla.data.dataset import ChunkDataset
from savla.data.demo_batches import DemoBatches
from savla.errors import SavlaError
from savla.models.policy import FlowDraws
from savla.utils.cache_dir import cache_location

log = logging.getLogger(__name__)


@dataclass
class DemoLossConfig:
    """``rl.demo_loss``: off unless ``coef`` > 0 and ``demos`` name demo files."""

    coef: float = 0.0
    """Weight of the demo flow-matching loss in every PPO minibatch's loss (0 = off)."""
    demos: list[str] = field(default_factory=list)
    """Demo files (``savla demos collect``, e.g. with ``--perturb robot_init:3``)."""
    tasks: list[str] = field(default_factory=list)
    """Demo tasks to use; empty = every task in the files."""
    batch_size: int = 64
    """Demo chunks per minibatch."""
    feature_cache_dir: str | None = field(default_factory=lambda: cache_location("sft_features", "runs/cache/sft_features"))
    """Where the frozen encoders' outputs of the demo frames are kept (shared with SFT); None = memory only."""

    def __post_init__(self) -> None:
        if self.coef < 0:
            raise ValueError("demo_loss.coef must be >= 0")
        if self.batch_size < 1:
            raise ValueError("demo_loss.batch_size must be >= 1")

    @property
    def enabled(self) -> bool:
        return self.coef > 0


class DemoFlowLoss:
    """``coef`` x the policy's flow-matching loss on a demo batch drawn with a given generator."""

    def __init__(self, cfg: DemoLossConfig, policy: Any) -> None:
        if not cfg.demos:  # checked here, not in the config: an experiment fills the files in after resolving it
            raise SavlaError("demo_loss.coef > 0 needs demo files: set demo_loss.demos=[path.hdf5, ...]")
        missing = [p for p in cfg.demos if not Path(p).is_file()]
        if missing:
            raise SavlaError(f"demo_loss.demos: no such file {missing[0]}; collect one with `savla demos collect`")
        self.cfg, self.policy = cfg, policy
        dataset = ChunkDataset(cfg.demos, horizon=int(policy.cfg.horizon), image_size=policy.cfg.image_size,
                               tasks=cfg.tasks or None)
        # EfficientNet and spatial features are cached; a ViT backbone (trained in SFT, frozen in RL) runs on the images
        self.data = DemoBatches(dataset, policy, list(cfg.demos), tasks=cfg.tasks, feature_cache_dir=cfg.feature_cache_dir)
        log.info("demo loss: %d chunks from %d demos, coef %g", len(self.data.train_idx), dataset.num_episodes, cfg.coef)

    def draws(self, batch: dict[str, Any], gen: torch.Generator) -> FlowDraws:
        """The policy's own noise and flow times for ``batch``, seeded from ``gen``."""
        b, h, a = batch["actions"].shape
        return self.policy.seeded_flow_draws(b, h, a, gen)

    def __call__(self, gen: torch.Generator) -> torch.Tensor:
        """The weighted loss of one demo batch (differentiable in the policy's trainable parameters)."""
        pick = torch.randint(len(self.data.train_idx), (self.cfg.batch_size,), generator=gen).numpy()
        batch = self.data.batch(self.data.train_idx[pick])
        loss, _ = self.policy.loss(batch, self.draws(batch, gen))
        return self.cfg.coef * loss
