"""RolloutTallies: the logged rollout metrics from hand-made tallies, and merging shards."""

from __future__ import annotations

import math

import numpy as np
import torch

from savla.models.noise import ExplorationNoise, NoiseConfig
from savla.rewards import PHASE_NAMES
from savla.rl.rollout import FinishedEpisode, FirstEpisode, RolloutTallies


def _noise() -> ExplorationNoise:
    return ExplorationNoise(NoiseConfig(), 8, 2)


def _shard(success: bool, ret: float, length: int, cell: str) -> RolloutTallies:
    t = RolloutTallies(success_reward=1.0 if success else 0.0, dropped=1, t_wait=2.0 if success else 3.0, running_steps=5)
    t.finished.append(FinishedEpisode(ret, length, success))
    t.first_finished.append(FirstEpisode(cell, success))
    t.phase["reach"] = 0.25
    t.stds.append(torch.tensor([0.1, 0.3]))
    t.running_success = np.array([False])
    return t


def test_metrics_of_merged_shards() -> None:
    merged = RolloutTallies.merge([_shard(True, 2.0, 10, "a/none"), _shard(False, 0.0, 30, "b/none")])
    m = merged.metrics(_noise(), num_steps=4, iteration=0, wall=10.0)
    assert m["rollout/episodes"] == 2.0 and m["rollout/dropped_episodes"] == 2.0
    assert m["rollout/success_rate"] == 0.5 and m["rollout/return_mean"] == 1.0 and m["rollout/length_mean"] == 20.0
    assert m["rollout/success_any"] == 0.25  # one success among two finished and two running episodes
    assert m["rollout/start_success/a/none"] == 1.0 and m["rollout/start_success/b/none"] == 0.0
    assert m["reward/phase_reach_total"] == 0.5 and {f"reward/phase_{p}_total" for p in PHASE_NAMES} <= m.keys()
    assert m["rollout/env_steps"] == 50.0 and m["time/env_steps_per_s"] == 5.0
    assert m["time/env_wait_s"] == 3.0  # shards run side by side: the slowest one's wait
    assert math.isclose(m["noise/std_mean"], 0.2, rel_tol=1e-6) and m["noise/std_max"] == torch.tensor(0.3).item()


def test_empty_rollout_reports_nan_not_zero() -> None:
    m = RolloutTallies().metrics(_noise(), num_steps=4, iteration=0, wall=1.0)
    assert m["rollout/episodes"] == 0.0 and math.isnan(m["rollout/success_rate"]) and m["rollout/success_any"] == 0.0
    assert "noise/std_mean" not in m


def test_start_success_is_weighted_back_to_uniform_start_sampling() -> None:
    """With start_sampling=failures each first episode carries uniform / drawn probability: a solved start
    drawn once at weight 3 and a failing one drawn three times at weight 1/3 read as 0.75, not 0.25."""
    t = RolloutTallies()
    t.first_finished += [FirstEpisode("a/none", True, 3.0)] + [FirstEpisode("a/none", False, 1 / 3)] * 3
    t.first_finished.append(FirstEpisode("b/none", True))  # weight 1: uniform sampling
    m = t.metrics(_noise(), num_steps=4, iteration=0, wall=1.0)
    assert math.isclose(m["rollout/start_success/a/none"], 0.75, rel_tol=1e-9)  # 3 / (3 + 1)
    assert math.isclose(m["rollout/start_success_rate"], 4 / 5, rel_tol=1e-9)  # (3 + 1) / (3 + 1 + 1)
    assert m["rollout/start_success_drawn"] == 2 / 5  # the plays as drawn
    assert "rollout/start_success_drawn" not in _shard(True, 1.0, 5, "a/none").metrics(_noise(), num_steps=4, iteration=0, wall=1.0)
