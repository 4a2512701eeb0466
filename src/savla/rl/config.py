"""The RL fine-tuning run's config: one dataclass composed of the sections each module owns.

Presets in ``configs/rl/*.yaml`` are short diffs over these defaults; the CLI resolves
defaults <- preset <- ``key=value`` overrides and saves the result in the run folder.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from savla.models.noise import NoiseConfig
from savla.models.value import ValueHeadConfig
from savla.rewards.config import DenseRewardConfig
from savla.rl.demo_loss import DemoLossConfig
from savla.rl.engines.config import EngineConfig
from savla.rl.ppo import PPOConfig
from savla.rl.rollout import RolloutConfig
from savla.utils.device import check_device


@dataclass
class RewardSection:
    """The config switch ``reward: sparse|dense`` and the dense reward's constants."""

    kind: Literal["sparse", "dense"] = "dense"
    """sparse: success bonus only; dense: phase progress (Reach -> Place -> Leave) plus the bonus."""
    dense: DenseRewardConfig = field(default_factory=DenseRewardConfig)
    """Phase machine thresholds and weights (``success_bonus`` also sets the sparse reward)."""

    def __post_init__(self) -> None:
        if self.kind not in ("sparse", "dense"):
            raise ValueError(f"reward.kind must be sparse or dense, got {self.kind!r}")


@dataclass
class RLConfig:
    """A PPO fine-tuning run of a flow-matching policy over its denoising chain."""

    seed: int = 0
    """Seeds weights of new heads, chain noise, episode choice and env resets."""
    iterations: int = 100
    """PPO iterations (one rollout + update each); also SCAN's training step k."""
    checkpoint_every: int = 10
    """Write a resumable checkpoint every this many iterations (and after the last)."""
    keep_checkpoints: int = 2
    """How many of the newest checkpoints to keep on disk."""
    device: str = "auto"
    """Torch device of the policy, heads and PPO update: auto (CUDA when available), cpu, cuda or
    cuda:N. The update runs in float32 on every device: PPO's ratio compares log-probs of the
    rollout and of the update, and bf16 rounding would move it off 1 before any step."""
    torch_threads: int = 1
    """Intra-op threads of the learner process; env workers run on the other cores (0 = torch default).
    With ``engine.overlap_update`` the whole process takes the rollout's inference count instead."""
    tensorboard: bool = True
    """Also write TensorBoard events beside metrics.jsonl."""
    max_nonfinite_iterations: int = 3
    """Stop after this many iterations in a row whose every PPO minibatch had a non-finite loss or
    gradient (each such update is skipped and counted in ``train/nonfinite_skipped``; a skipped
    iteration writes no checkpoint, so the newest one is the last good state to resume from)."""
    reward: RewardSection = field(default_factory=RewardSection)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    rollout: RolloutConfig = field(default_factory=RolloutConfig)
    value: ValueHeadConfig = field(default_factory=ValueHeadConfig)
    engine: EngineConfig = field(default_factory=EngineConfig)
    """Where env workers (and policy inference) run: local subprocesses or Ray actors (docs/scale_out.md)."""
    demo_loss: DemoLossConfig = field(default_factory=DemoLossConfig)
    """A behaviour-cloning term on demo files beside PPO (off by default; :mod:`savla.rl.demo_loss`)."""

    def __post_init__(self) -> None:
        if self.iterations < 1:
            raise ValueError("iterations must be >= 1")
        check_device(self.device)
        if self.torch_threads < 0:
            raise ValueError("torch_threads must be >= 0 (0 = torch default)")
        if self.checkpoint_every < 1 or self.keep_checkpoints < 1:
            raise ValueError("checkpoint_every and keep_checkpoints must be >= 1")
        if self.max_nonfinite_iterations < 1:
            raise ValueError("max_nonfinite_iterations must be >= 1")
        cur = self.rollout.curriculum
        if cur.mode != "linear" and cur.enabled and self.engine.placement == "env_worker" and self.engine.kind == "ray":
            raise ValueError(f"rollout.curriculum.mode={cur.mode} steps on the plays the collector sees; engine.placement=env_worker "
                             "splits them over workers (use colocated or disaggregated, or mode=linear)")
        if self.ppo.ref_kl_coef > 0 and self.engine.num_learners:
            raise ValueError("ppo.ref_kl_coef runs in the trainer's own update; set engine.num_learners=0 (or ppo.ref_kl_coef=0)")
        if self.demo_loss.enabled and self.engine.num_learners:
            raise ValueError("demo_loss runs in the trainer's own update; set engine.num_learners=0 (or demo_loss.coef=0)")
        if self.ppo.advantage == "group" and not self.rollout.grouped_starts:
            raise ValueError("ppo.advantage=group needs rollout.grouped_starts=true (the plays of one start form its group)")
        if self.noise.mode == "ode":
            raise ValueError("noise.mode ode explores nothing and has no log-prob; use sde, flow_noise or scan")
