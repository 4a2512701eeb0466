"""RL settings that cannot work together fail at once, with the setting to change."""

from __future__ import annotations

import pytest

from savla.errors import SavlaError
from savla.rl.config import RLConfig
from savla.rl.ppo import PPOConfig
from savla.rl.rollout import RolloutConfig
from savla.rl.trainer import check_groups, training_specs


def test_group_advantage_needs_grouped_starts() -> None:
    with pytest.raises(ValueError, match="rollout.grouped_starts=true"):
        RLConfig(ppo=PPOConfig(advantage="group"))
    RLConfig(ppo=PPOConfig(advantage="group"), rollout=RolloutConfig(grouped_starts=True))
    with pytest.raises(ValueError, match="gae or group"):
        PPOConfig(advantage="rloo")


def test_check_groups_names_the_fix() -> None:
    cfg = RolloutConfig(tasks=["left-cube-plate", "right-cube-tray"], perturb=["none", "camera:3"], num_envs=4)
    specs = training_specs(cfg)  # 4 cells of 3 samples
    with pytest.raises(SavlaError, match="multiple of 4, at least 8"):
        check_groups(cfg, specs, episode_steps=100, n_exec=5)
    wide = RolloutConfig(tasks=cfg.tasks, perturb=cfg.perturb, num_envs=8)
    check_groups(wide, specs, episode_steps=100, n_exec=5)
    short = RolloutConfig(tasks=cfg.tasks, perturb=cfg.perturb, num_envs=8, chunks_per_iter=10)
    with pytest.raises(SavlaError, match="chunks_per_iter=10 covers 50 of 100"):
        check_groups(short, specs, episode_steps=100, n_exec=5)


def test_training_subset_is_pinned_by_default() -> None:
    cfg = RolloutConfig(tasks=["left-cube-plate"], perturb=["none", "layout:3"])
    specs = training_specs(cfg)
    assert len(specs) == 6 and all(s.env_seed == s.sample for s in specs)
    loose = training_specs(RolloutConfig(tasks=["left-cube-plate"], perturb=["none", "layout:3"], pin_starts=False))
    assert [s.env_seed for s in loose] == [None] * 6 and [s.sample for s in loose] == [s.sample for s in specs]
