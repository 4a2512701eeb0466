"""`savla report` rebuilds tables and plots from tiny hand-made run folders."""

import json
import math

import pytest

from savla.errors import SavlaError
from savla.eval.report import band, build_report, classify


def _rec(task, family, level, sample, success):
    return {"task": task, "family": family, "level": level, "sample": sample, "success": success, "steps": 10, "epoch": 0}


def _eval_dir(path, seeds):
    path.mkdir(parents=True)
    (path / "eval.json").write_text(json.dumps({"summary": {}, "episodes": seeds}))
    return path


def _rl_dir(path, rates):
    path.mkdir(parents=True)
    lines = [json.dumps({"step": i, "rollout/success_rate": r, "rollout/return_mean": 2 * r}) for i, r in enumerate(rates)]
    (path / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    return path


def test_band_is_mean_and_sample_std_over_seeds_on_common_steps():
    steps, m, s = band([[(0, 0.0), (1, 0.5), (2, 1.0)], [(0, 0.2), (1, 0.5)]])
    assert steps == [0.0, 1.0]
    assert m == pytest.approx([0.1, 0.5])
    assert s == pytest.approx([math.sqrt(0.02), 0.0])


def test_report_from_eval_and_rl_folders(tmp_path):
    ev = _eval_dir(tmp_path / "eval_a", {
        "0": [_rec("a", "camera", 1, 1, True), _rec("a", "camera", 2, 2, False), _rec("b", "robot_init", 1, 3, False)],
        "1": [_rec("a", "camera", 1, 4, True), _rec("a", "camera", 2, 5, True), _rec("b", "robot_init", 1, 6, True)],
    })
    rl = _rl_dir(tmp_path / "rl_a", [0.0, 0.25, 0.5])
    rl2 = _rl_dir(tmp_path / "rl_b", [0.0, 0.0])
    assert [classify(d) for d in (ev, rl)] == ["eval", "rl"]
    path = build_report([ev, rl, rl2], tmp_path / "out")
    text = path.read_text()
    # camera: seed 0 1/2, seed 1 2/2 -> 75 ± 35.4 over seeds, n = 4; total: 1/3 and 3/3 -> 66.7 ± 47.1
    assert "| eval_a | 75.0 ± 35.4 (n=4) | 50.0 ± 70.7 (n=2) | 66.7 ± 47.1 (n=6) |" in text
    assert "| camera:1 | 100.0 ± 0.0 (n=2) |" in text and "| b | 50.0 ± 70.7 (n=2) |" in text
    assert "| rl_a | 3 | 50.0 | 1.000 |" in text
    assert (tmp_path / "out" / "rl-a_curve.png").is_file() and (tmp_path / "out" / "rl_curves.png").is_file()


def _results(tmp_path):
    zero = lambda s: [_rec("a", "camera", 1, 10 + s, s == 0), _rec("a", "robot_init", 1, 20 + s, False)]
    arm = lambda name, rates: {
        "name": name, "policy": "fused", "rl_preset": "x.yaml", "rl": {},
        "seeds": {str(s): {"zero_shot": zero(s), "few_shot": [_rec("a", "camera", 3, 1, True)],
                           "train_curve": [{"step": i, "rollout/success_rate": r + 0.1 * s} for i, r in enumerate(rates)],
                           "eval_curve": [{"step": 0, "zero_shot": {"success_rate": 0.0}, "zero_shot_noisy": {"success_rate": 0.25}},
                                          {"step": 2, "zero_shot": {"success_rate": 0.5 * s}, "zero_shot_noisy": {"success_rate": 0.75}}]}
                  for s in (0, 1)},
    }
    run = tmp_path / "exp"
    run.mkdir()
    (run / "results.json").write_text(json.dumps({
        "experiment": "toy", "title": "Toy", "scale": "quick", "families": ["camera", "robot_init"], "seeds": [0, 1],
        "eval": {"perturb": "camera:1,robot_init:1", "samples_per_cell": 1, "epochs": 1},
        "arms": [arm("SA-VLA", [0.0, 0.5]), arm("w/o SCAN", [0.0, 0.1])],
        "machine": {"start": {"cpus": 2}}, "timings": {"eval_final": 1.0}, "computed_s": {"eval_final": 9.0}, "wall_s": 3.0,
    }))
    return run


def test_experiment_report_tables_and_curves(tmp_path):
    run = _results(tmp_path)
    path = build_report([run])
    assert path == run / "report.md"
    text = path.read_text()
    # View: seed 0 1/1, seed 1 0/1 -> 50 ± 70.7; Init State 0 ± 0; Total: 1/2, 0/2 -> 25 ± 35.4
    assert "| Method | View | Init State | Total |" in text
    assert "| SA-VLA | 50.0 ± 70.7 (n=2) | 0.0 ± 0.0 (n=2) | 25.0 ± 35.4 (n=4) |" in text
    assert "| SA-VLA | 100.0 ± 0.0 | 2 | 25.0 ± 35.4 | 4 |" in text  # few-shot vs zero-shot
    assert "| eval_final | 9.0 | 1.0 |" in text
    summary = json.loads((run / "report.json").read_text())
    curves = summary["arms"][0]["curves"]
    assert curves["train"][1] == pytest.approx([0.05, 0.55])  # mean over seeds of r + 0.1 * seed
    assert curves["zero_shot"] == [[0.0, 2.0], [0.0, 0.25], pytest.approx([0.0, math.sqrt(0.125)])]
    assert curves["zero_shot_noisy"] == [[0.0, 2.0], [0.25, 0.75], [0.0, 0.0]]  # the sampled chain, its own curve
    assert "sampled with the run's own exploration noise" in text and "Chain: the deterministic ODE" in text
    assert (run / "curves.png").stat().st_size > 0
    combined = build_report([run, _rl_dir(tmp_path / "rl", [0.0, 1.0])], tmp_path / "both").read_text()
    assert "[toy (quick)]" in combined and "| rl | 2 | 100.0 |" in combined


def test_report_rejects_folders_it_cannot_read(tmp_path):
    with pytest.raises(SavlaError, match="holds no results.json"):
        build_report([tmp_path])
    with pytest.raises(SavlaError, match="does not exist"):
        build_report([tmp_path / "missing"])


def test_runs_with_the_same_folder_name_get_distinct_rows(tmp_path):
    a, b = _rl_dir(tmp_path / "x" / "run", [0.5]), _rl_dir(tmp_path / "y" / "run", [1.0])
    text = build_report([a, b], tmp_path / "out").read_text()
    assert "| x/run | 1 | 50.0 | 1.000 |" in text and "| y/run | 1 | 100.0 | 2.000 |" in text


def test_rollout_curve_prefers_the_per_start_success():
    from savla.eval.report import _train_points

    new = {"train_curve": [{"step": 0, "rollout/success_rate": 0.5, "rollout/start_success_rate": 0.25},
                           {"step": 1, "rollout/success_rate": 0.6, "rollout/start_success_rate": 0.5}]}
    old = {"train_curve": [{"step": 0, "rollout/success_rate": 0.5}, {"step": 1, "rollout/success_rate": 0.6}]}
    assert _train_points(new) == [(0, 0.25), (1, 0.5)]
    assert _train_points(old) == [(0, 0.5), (1, 0.6)]


def test_the_quickstart_report_shows_what_rl_changed_first_and_counts_every_recorded_start() -> None:
    from pathlib import Path

    from savla.eval.quickstart_report import recorded_text, shown_pairs

    def pair(i: int, before: bool, after: bool):
        return (Path(f"b{i}.mp4"), Path(f"a{i}.mp4"), {"success": before}, {"success": after})

    recorded = [pair(0, False, False), pair(1, True, True), pair(2, False, True), pair(3, True, False),
                pair(4, False, True), pair(5, False, True)]
    shown = shown_pairs(recorded, 3)
    assert [p[0].stem for p in shown] == ["b2", "b4", "b3"]  # two gains, then the loss: a loss is never hidden
    assert [p[0].stem for p in shown_pairs(recorded[:2], 3)] == ["b0", "b1"]  # nothing changed: as recorded
    assert [p[0].stem for p in shown_pairs([pair(0, True, True), pair(1, True, False)], 1)] == ["b1"]
    assert [p[0].stem for p in shown_pairs(recorded, 5)] == ["b2", "b4", "b5", "b3", "b0"]
    text = recorded_text(recorded, 3)
    assert text.startswith("6 starts recorded") and "3 solved only after RL, 1 only before, 2 unchanged" in text
