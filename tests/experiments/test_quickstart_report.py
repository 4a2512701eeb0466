"""The quickstart report, built from hand-made evaluation folders and an RL metrics log in the
formats run_evaluation and train_rl write."""

import json
import re

import imageio.v2 as imageio
import numpy as np
import pytest
from scipy.stats import binomtest

from savla.errors import SavlaError
from savla.eval.media import write_video
from savla.experiments.cache import Stages
from savla.experiments.quickstart import QuickstartConfig, write_report

A, B = "left-cube-plate", "right-cube-tray"
RED, BLUE = (255, 0, 0), (0, 0, 255)


def _rec(task, family, level, sample, success):
    return {"task": task, "family": family, "level": level, "sample": sample, "success": success, "steps": 40 if success else 120, "epoch": 0}


def _episodes(outcomes):
    """Four cells of the set, in evaluation order: (task, family, level, sample) per episode."""
    specs = [(A, "camera", lvl, lvl) for lvl in (1, 2, 3, 4)] + [(B, "camera", lvl, 10 + lvl) for lvl in (1, 2, 3)] \
        + [(A, "robot_init", lvl, 20 + lvl) for lvl in (1, 2, 3)] + [(B, "robot_init", 1, 31), (B, "robot_init", 2, 32)]
    return [_rec(*spec, ok) for spec, ok in zip(specs, outcomes, strict=True)]


# seed 0: A/camera 1 of 4 -> 3 of 4 (2 better), B/camera 0/3 -> 2/3, A/robot_init 2/3 -> 1/3, B/robot_init 0/2 -> 1/2
BEFORE_0 = [1, 0, 0, 0, 0, 0, 0, 1, 1, 0, 0, 0]
AFTER_0 = [1, 1, 1, 0, 1, 1, 0, 1, 0, 0, 1, 0]
BEFORE_1 = [0, 0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0]
AFTER_1 = [0, 0, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0]


def _eval_dir(path, seeds, colour, videos=(0, 11), size=64):
    """eval.json with records per seed and, for the given episode indices of seed 0, an mp4 of ``size`` px."""
    episodes = {str(s): _episodes([bool(x) for x in out]) for s, out in seeds.items()}
    path.mkdir(parents=True)
    (path / "eval.json").write_text(json.dumps({"summary": {}, "episodes": episodes}))
    for i in videos:
        rec = episodes["0"][i]
        frames = [np.full((size, size, 3), colour, dtype=np.uint8) for _ in range(rec["steps"] // 4)]
        frames[0][:8] = 255  # not one flat colour throughout
        name = f"seed0_{i:02d}_{rec['task']}_{rec['family']}{rec['level']}_{'ok' if rec['success'] else 'fail'}.mp4"
        write_video(frames, path / "videos" / name)
    return {"success_rate": float("nan"), "out_dir": str(path)}


def _rl_run(path, iterations=3):
    path.mkdir(parents=True)
    rows = [{"step": i, "rollout/start_success_rate": 0.25 * i, "rollout/success_rate": 0.2 * i, "rollout/return_mean": 0.5 + i,
             f"rollout/start_success/{A}/camera": 0.5} for i in range(iterations)]
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (path / "config.yaml").write_text("reward:\n  kind: dense\n  dense:\n    lambda_: 0.5\nnoise:\n  mode: scan\n")
    (path / "checkpoints" / f"iter_{iterations}").mkdir(parents=True)
    return path


def _report(tmp_path, evals):
    stages = Stages(tmp_path / "stages")
    stages.computed.update(demos=12.5, rl=40.0)
    stages.timings.update(demos=0.1, rl=40.0)
    stages.ran.add("rl")
    root = tmp_path / "qs"
    root.mkdir()
    cfg = QuickstartConfig(tasks=[A, B], demo_episodes=2)
    path = write_report(root, cfg, evals, _rl_run(tmp_path / "rl"), stages, {"SFT checkpoint": "runs/sft/final", "demos": "2 episodes"})
    return root, path.read_text()


def _ci(k, n):
    ci = binomtest(k, n).proportion_ci(method="wilson")
    return f"[{100 * ci.low:.1f}, {100 * ci.high:.1f}]"


def test_report_pairs_cells_curve_phases_and_same_start_media(tmp_path):
    evals = {"held-out starts": {
        "before": _eval_dir(tmp_path / "before", {0: BEFORE_0, 1: BEFORE_1}, RED),
        "after": _eval_dir(tmp_path / "after", {0: AFTER_0, 1: AFTER_1}, BLUE),
    }}
    root, text = _report(tmp_path, evals)

    # A / camera pooled over both seeds: before 2 of 8, after 5 of 8; better 3 (seed 0: levels 2, 3; seed 1: level 4), worse 0
    row = f"| {A} / camera | 8 | 25.0 | {_ci(2, 8)} | 62.5 | {_ci(5, 8)} | 3 | 0 | {binomtest(3, 3).pvalue:.3g} |"
    assert row in text
    assert f"| {A} / robot_init | 6 | 33.3 | {_ci(2, 6)} | 16.7 | {_ci(1, 6)} | 0 | 1 | 1 |" in text
    # overall: before 4 of 24, after 9 of 24; better 6, worse 1 -> exact two-sided p = 2 * 8 / 128
    overall = f"| all | 24 | 16.7 | {_ci(4, 24)} | 37.5 | {_ci(9, 24)} | 6 | 1 | 0.125 |"
    assert overall in text
    result = text.split("## Result")[1].split("## Policy")[0]
    assert "16.7%" in result and "37.5%" in result and "6 episodes solved only after RL, 1 only before" in result
    assert "p = 0.125" in result and "not a significant change" in result
    assert "- SFT checkpoint: runs/sft/final" in text
    assert "| demos | 12.5 (reused) |" in text and "| rl | 40.0 |" in text
    assert "| View |" in text and "| Init State |" in text

    for png in ("rl_curve.png", "phases.png"):
        assert f"]({png})" in text and imageio.imread(root / png).shape[0] > 200
    strips = sorted((root / "media").glob("*.png"))
    assert len(strips) == 2  # the two recorded starts, before and after each in one strip
    strip = imageio.imread(strips[0])[..., :3].astype(int)
    for colour in (RED, BLUE):  # the before row shows the before video's frames, the after row the after video's
        hit = np.all(np.abs(strip - colour) < 60, axis=-1)  # (H, W)
        assert hit.sum(axis=0).max() >= 128 - 8  # a frame column at least 128 px high (minus the white top rows)
        assert hit.sum(axis=1).max() >= 6 * 128  # six keyframes in a row
    assert f"{A}  |  perturbation camera:1  |  sample 1  |  before ✓  after ✓" in text
    assert f"{B}  |  perturbation robot_init:2  |  sample 32  |  before ✗  after ✗" in text
    side = imageio.mimread(root / "media" / "held-out-starts_seed0_11.mp4")
    assert side[0].shape[0] >= 128 and side[0].shape[1] >= 2 * 128
    assert "the recorded 64 px agentview images, enlarged x2 by nearest neighbour" in text
    assert all((root / m).is_file() for m in re.findall(r"\]\((media/[^)]+)\)", text))
    summary = json.loads((root / "summary.json").read_text())
    assert summary["evals"]["held-out starts"]["paired"]["overall"]["better"] == 6


def test_frames_rendered_large_enough_are_shown_as_recorded(tmp_path):
    evals = {"training starts": {"before": _eval_dir(tmp_path / "before", {0: BEFORE_0}, RED, videos=(3,), size=144),
                                 "after": _eval_dir(tmp_path / "after", {0: AFTER_0}, BLUE, videos=(3,), size=144)}}
    root, text = _report(tmp_path, evals)
    assert "Frames: the recorded 144 px agentview images; 6 frames" in text and "enlarged" not in text
    strip = imageio.imread(root / "media" / "training-starts_seed0_03.png")[..., :3].astype(int)
    assert np.all(np.abs(strip - RED) < 60, axis=-1).sum(axis=0).max() >= 144 - 8


def test_report_refuses_unpaired_evaluations(tmp_path):
    shuffled = AFTER_0[1:] + AFTER_0[:1]
    evals = {"held-out starts": {"before": _eval_dir(tmp_path / "before", {0: BEFORE_0}, RED),
                                 "after": _eval_dir(tmp_path / "after", {0: shuffled}, BLUE)}}
    data = json.loads((tmp_path / "after" / "eval.json").read_text())
    data["episodes"]["0"] = data["episodes"]["0"][1:] + data["episodes"]["0"][:1]  # same episodes, another order
    (tmp_path / "after" / "eval.json").write_text(json.dumps(data))
    with pytest.raises(SavlaError, match="held-out starts: episode 0 differs"):
        _report(tmp_path, evals)
