"""Evaluation arithmetic against hand-computed values."""

import math

import pytest

from savla.eval.stats import Rate, group_rates, mean_std, over_seeds, wilson_interval


def test_mean_std_sample_std():
    m, s = mean_std([0.5, 0.7, 0.9])
    assert m == pytest.approx(0.7)
    assert s == pytest.approx(0.2)  # sqrt(((0.2)^2 + 0 + 0.2^2) / 2)
    assert mean_std([0.3]) == (0.3, 0.0)


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(8, 10)
    # Wilson 95% for 8/10 is (0.4902, 0.9433)
    assert lo == pytest.approx(0.4902, abs=1e-3)
    assert hi == pytest.approx(0.9433, abs=1e-3)
    lo0, hi0 = wilson_interval(0, 20)
    assert lo0 == 0.0 and 0.1 < hi0 < 0.2
    assert all(math.isnan(v) for v in wilson_interval(0, 0))


def test_group_rates_by_family_and_level():
    recs = [
        {"family": "camera", "level": 1, "success": True},
        {"family": "camera", "level": 1, "success": False},
        {"family": "camera", "level": 2, "success": True},
        {"family": "robot_init", "level": 1, "success": False},
    ]
    fam = group_rates(recs, "family")
    assert fam["camera"] == Rate(2, 3)
    assert fam["robot_init"] == Rate(0, 1)
    cell = group_rates(recs, ("family", "level"))
    assert cell[("camera", 1)].mean == 0.5


def test_over_seeds_mean_std_and_pooled_count():
    per_seed = {0: {"camera": Rate(6, 10)}, 1: {"camera": Rate(8, 10)}}
    out = over_seeds(per_seed)["camera"]
    assert out["mean"] == pytest.approx(0.7)
    assert out["std"] == pytest.approx(math.sqrt(0.02))
    assert out["episodes"] == 20 and out["seeds"] == 2


def test_summarize_two_seeds_and_tables():
    from savla.eval.summary import family_table, summarize

    recs = {
        0: [{"task": "a", "family": "camera", "level": 1, "success": True},
            {"task": "a", "family": "robot_init", "level": 2, "success": False}],
        1: [{"task": "a", "family": "camera", "level": 1, "success": False},
            {"task": "a", "family": "robot_init", "level": 2, "success": False}],
    }
    s = summarize(recs)
    assert s["success_rate"] == pytest.approx(0.25)
    assert s["episodes"] == 4 and s["seeds"] == 2
    assert s["by_family"] == {"camera": 0.5, "robot_init": 0.0}
    assert s["levels"]["camera:1"]["std"] == pytest.approx(math.sqrt(0.5))
    table = family_table({"SFT": s}, ["camera", "robot_init"])
    assert "| SFT | 50.0 ± 70.7 (n=2) | 0.0 ± 0.0 (n=2) | 25.0 ± 35.4 (n=4) |" in table


def test_evaluation_episodes_never_include_the_rl_training_subset():
    from savla.envs.eval_sets import EpisodeSpec
    from savla.eval.runner import EvalConfig, build_eval_specs
    from savla.rl.rollout import RolloutConfig
    from savla.rl.trainer import training_specs

    rollout = RolloutConfig(tasks=["left-cube-plate", "right-cube-tray"], perturb=["none", "camera:3", "robot_init:3"], train_subset=3)
    train = training_specs(rollout)
    assert len(train) == 2 * 3 * 3
    cfg = EvalConfig(tasks=["left-cube-plate", "right-cube-tray"], perturb="none,camera:1-5,robot_init:1-5", samples_per_cell=3)
    for seed in (0, 1):
        ev = build_eval_specs(cfg, seed)
        assert not {(s.task, s.family, s.level, s.sample) for s in ev} & {(s.task, s.family, s.level, s.sample) for s in train}
        assert len(ev) == 2 * 11 * 3
    # an episode present in both is dropped from evaluation, never evaluated
    clash = build_eval_specs(cfg, 0)[:2]
    kept = build_eval_specs(cfg, 0, exclude=clash + [EpisodeSpec("left-cube-plate", "camera", 9, 1)])
    assert len(kept) == 2 * 11 * 3 - 2 and not set(clash) & set(kept)



def test_paired_comparison_counts_discordant_pairs_and_tests_them() -> None:
    from savla.eval.stats import paired_comparison

    def rec(i: int, ok: bool) -> dict:
        return {"task": "t", "family": "none", "level": 0, "sample": i, "success": ok}

    before = [rec(i, i < 2) for i in range(12)]  # 2 of 12
    after = [rec(i, i != 0) for i in range(12)]  # 11 of 12: 10 better, 1 worse
    cmp = paired_comparison(before, after)
    assert (cmp.before.successes, cmp.after.successes, cmp.better, cmp.worse) == (2, 11, 10, 1)
    assert abs(cmp.p_value - 2 * 12 / 2**11) < 1e-12  # two-sided exact: 2 * P(X <= 1 | n=11, 1/2)
    same = paired_comparison(before, before)
    assert same.p_value == 1.0 and same.better == same.worse == 0
    import pytest

    with pytest.raises(ValueError, match="differs"):
        paired_comparison(before, [rec(i + 1, True) for i in range(12)])


def test_paired_by_group_splits_the_pairs_per_cell_and_tabulates_them() -> None:
    from savla.eval.stats import paired_by_group
    from savla.eval.summary import paired_sentence, paired_table

    def rec(task: str, fam: str, i: int, ok: bool) -> dict:
        return {"task": task, "family": fam, "level": 1, "sample": i, "success": ok}

    before = [rec("a", "camera", 0, False), rec("b", "camera", 1, True), rec("a", "camera", 2, False), rec("a", "layout", 3, True)]
    after = [rec("a", "camera", 0, True), rec("b", "camera", 1, False), rec("a", "camera", 2, True), rec("a", "layout", 3, True)]
    cells = paired_by_group(before, after, ("task", "family"))
    assert list(cells) == [("a", "camera"), ("a", "layout"), ("b", "camera")]
    a_cam = cells[("a", "camera")]
    assert (a_cam.before.n, a_cam.before.successes, a_cam.after.successes, a_cam.better, a_cam.worse) == (2, 0, 2, 2, 0)
    assert a_cam.p_value == 0.5 and cells[("a", "layout")].p_value == 1.0  # 2 of 2 discordant pairs one way: 2 * 1/4
    table = paired_table({"a / camera": a_cam})
    assert "| a / camera | 2 | 0.0 | [0.0, 65.8] | 100.0 | [34.2, 100.0] | 2 | 0 | 0.5 |" in table
    assert "not a significant change" in paired_sentence("set", a_cam)
    assert "no episode changed outcome" in paired_sentence("set", cells[("a", "layout")])
    with pytest.raises(ValueError, match="differs"):
        paired_by_group(before, after[::-1], "task")
    from savla.eval.stats import PairedComparison

    worse = PairedComparison(Rate(10, 10), Rate(0, 10), better=0, worse=10, p_value=2 / 2**10)
    assert "RL made it worse (p = 0.00195 < 0.05)" in paired_sentence("set", worse)
