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
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from savla.data.dataset import ChunkDataset
from savla.data.demo_batches import DemoBatches
from savla.errors import SavlaError
from savla.models.policy import FlowDraws, Prefix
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
    cache_prefix: bool = True
    """Encode every demo chunk's frozen prefix (fusion and prefix transformer on the cached features)
    once and reuse it in every minibatch (RL trains only the expert, so it never changes); about
    T x D x 4 bytes per chunk (the small fused policy: 64 MiB for 1,916 chunks). False: encode each batch anew. The small
    policy only (pi0.5 encodes each batch)."""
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
        self._cache: tuple[Prefix, torch.Tensor, torch.Tensor] | None = None  # see _encoded

    def draws(self, batch: dict[str, Any], gen: torch.Generator) -> FlowDraws:
        """The policy's own noise and flow times for ``batch``, seeded from ``gen``."""
        b, h, a = batch["actions"].shape
        return self.policy.seeded_flow_draws(b, h, a, gen)

    def _encoded(self) -> tuple[Prefix, torch.Tensor, torch.Tensor]:
        """The frozen prefix, raw actions and action mask of every training demo chunk, encoded once
        (in batches of 256, at the first call: the policy is frozen for RL by then)."""
        if self._cache is None:
            t0 = time.perf_counter()
            prefixes, actions, masks = [], [], []
            with torch.no_grad():
                for lo in range(0, len(self.data.train_idx), 256):
                    batch = self.data.batch(self.data.train_idx[lo:lo + 256])
                    prefixes.append(self.policy.encode_prefix(batch))
                    actions.append(batch["actions"])
                    masks.append(batch["action_mask"])
            self._cache = (Prefix.cat(prefixes), torch.cat(actions), torch.cat(masks))
            mb = sum(x.numel() * x.element_size() for x in self._cache[0]._rows().values()) / 2**20
            log.info("demo loss: encoded the frozen prefix of %d chunks (%.0f MiB) in %.1f s", len(self._cache[1]), mb,
                     time.perf_counter() - t0)
        return self._cache

    def __call__(self, gen: torch.Generator) -> torch.Tensor:
        """The weighted loss of one demo batch (differentiable in the policy's trainable parameters)."""
        pick = torch.randint(len(self.data.train_idx), (self.cfg.batch_size,), generator=gen).numpy()
        if self.cfg.cache_prefix and hasattr(self.policy, "flow_loss"):
            prefix, actions, masks = self._encoded()
            rows = torch.as_tensor(pick, dtype=torch.long)
            a = actions[rows]
            loss, _ = self.policy.flow_loss(prefix.index(rows), a, masks[rows], self.policy.seeded_flow_draws(*a.shape, gen))
        else:
            batch = self.data.batch(self.data.train_idx[pick])
            loss, _ = self.policy.loss(batch, self.draws(batch, gen))
        return self.cfg.coef * loss
