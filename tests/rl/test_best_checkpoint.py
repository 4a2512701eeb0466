"""The best RL checkpoint: chosen by the training plays of its window of iterations, kept on disk
while it is the best, restored on resume, and what ``rl_checkpoint=best`` hands to the evaluation."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from savla.errors import SavlaError
from savla.models.noise import ExplorationNoise, NoiseConfig
from savla.models.policy import FlowMatchingPolicy
from savla.models.value import ValueHead, ValueHeadConfig
from savla.rl.checkpoint import BEST, best_checkpoint, resumed_best, save_rl_checkpoint, update_best, window_score
from tests.models.policy_helpers import tiny_config


def test_window_score_is_the_mean_of_iterations_that_ended_an_episode() -> None:
    assert window_score([0.2, math.nan, 0.4]) == pytest.approx(0.3)
    assert math.isnan(window_score([math.nan])) and math.isnan(window_score([]))


def test_the_best_checkpoint_survives_pruning_until_a_better_one_comes(tmp_path: Path) -> None:
    policy = FlowMatchingPolicy(tiny_config()).eval()
    heads = {"noise": ExplorationNoise(NoiseConfig(mode="scan"), 32, 7), "value": ValueHead(32, ValueHeadConfig())}
    root = tmp_path / "checkpoints"
    best = None
    for it, score in zip((1, 2, 3, 4, 5), (math.nan, 0.5, 0.2, 0.5, 0.9)):
        path = save_rl_checkpoint(root, it, policy, heads, {"step": it}, {}, keep=1, protect=best["name"] if best else None)
        best = update_best(root, path, it, score)
        kept = sorted(p.name for p in root.glob("iter_*"))
        if it == 1:  # no play ended yet: the first checkpoint stands in, unscored
            assert best == {"name": "iter_000001", "iteration": 1, "score": None}
        if it == 3:  # 0.2 does not beat 0.5: iteration 2 is kept beside the newest
            assert best["name"] == "iter_000002" and kept == ["iter_000002", "iter_000003"]
        if it == 4:  # a tie keeps the earlier one
            assert best["name"] == "iter_000002" and kept == ["iter_000002", "iter_000004"]
    assert best == {"name": "iter_000005", "iteration": 5, "score": 0.9}
    assert json.loads((root / BEST).read_text()) == best
    save_rl_checkpoint(root, 6, policy, heads, {"step": 6}, {}, keep=1, protect=best["name"])
    assert sorted(p.name for p in root.glob("iter_*")) == ["iter_000005", "iter_000006"]  # the beaten best goes at the next save
    for it in (7, 8):  # a best among the newest counts as one of them: keep=2 holds two, not three
        save_rl_checkpoint(root, it, policy, heads, {"step": it}, {}, keep=2, protect="iter_000007" if it == 8 else best["name"])
    assert sorted(p.name for p in root.glob("iter_*")) == ["iter_000007", "iter_000008"]


def test_a_best_record_naming_a_missing_checkpoint_is_a_one_line_error(tmp_path: Path) -> None:
    (tmp_path / BEST).write_text(json.dumps({"name": "iter_000007", "iteration": 7, "score": 0.5}))
    with pytest.raises(SavlaError, match="names a missing checkpoint"):
        best_checkpoint(tmp_path)


def test_quickstart_evaluates_the_checkpoint_rl_checkpoint_names() -> None:
    from savla.experiments.quickstart import QuickstartConfig, chosen_rl_checkpoint

    rl = {"checkpoint": "run/checkpoints/iter_000035", "best_checkpoint": "run/checkpoints/iter_000030", "best_iteration": 30}
    assert chosen_rl_checkpoint(rl, "last") == "run/checkpoints/iter_000035"
    assert chosen_rl_checkpoint(rl, "best") == "run/checkpoints/iter_000030"
    with pytest.raises(SavlaError, match="no best checkpoint"):
        chosen_rl_checkpoint({"checkpoint": "x"}, "best")
    with pytest.raises(ValueError, match="rl_checkpoint"):
        QuickstartConfig(rl_checkpoint="first")  # type: ignore[arg-type]


def test_a_checkpoint_written_just_before_a_kill_is_weighed_on_resume(tmp_path: Path) -> None:
    policy = FlowMatchingPolicy(tiny_config()).eval()
    heads = {"noise": ExplorationNoise(NoiseConfig(mode="scan"), 32, 7), "value": ValueHead(32, ValueHeadConfig())}
    root = tmp_path / "checkpoints"
    first = save_rl_checkpoint(root, 5, policy, heads, {"step": 5}, {}, keep=3, window=0.4)
    update_best(root, first, 5, 0.4)
    assert resumed_best(root, first) == {"name": "iter_000005", "iteration": 5, "score": 0.4}  # nothing lost: no-op
    # killed after writing iteration 10 (window 0.7) and before best.json named it
    second = save_rl_checkpoint(root, 10, policy, heads, {"step": 10}, {}, keep=3, protect="iter_000005", window=0.7)
    assert best_checkpoint(root)["name"] == "iter_000005"
    assert resumed_best(root, second) == {"name": "iter_000010", "iteration": 10, "score": 0.7}
    assert json.loads((root / BEST).read_text())["name"] == "iter_000010"
    # a worse checkpoint written before a kill leaves the record alone
    third = save_rl_checkpoint(root, 15, policy, heads, {"step": 15}, {}, keep=3, protect="iter_000010", window=0.2)
    assert resumed_best(root, third)["name"] == "iter_000010"
    assert resumed_best(root, None)["name"] == "iter_000010"
