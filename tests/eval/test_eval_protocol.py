"""The evaluation protocol: non-repeating sampling epochs, seeds, train/eval separation, outputs."""

import json
from types import SimpleNamespace

import numpy as np
import pytest

from savla.eval.runner import (
    EvalConfig,
    build_eval_epochs,
    build_eval_specs,
    run_evaluation,
    video_episodes,
)

TASKS = ["left-cube-plate", "right-cube-tray"]


def _key(s):
    return (s.task, s.family, s.level, s.sample)


def test_epochs_draw_fresh_samples_of_every_cell():
    cfg = EvalConfig(tasks=TASKS, perturb="camera:1-2,robot_init:4", samples_per_cell=2, epochs=3)
    epochs = build_eval_epochs(cfg, seed=0)
    assert [len(e) for e in epochs] == [2 * 3 * 2] * 3
    cells = [sorted({(s.task, s.family, s.level) for s in e}) for e in epochs]
    assert cells[0] == cells[1] == cells[2] and len(cells[0]) == 6  # every cell in every epoch
    keys = [_key(s) for e in epochs for s in e]
    assert len(set(keys)) == len(keys)  # no episode repeats across epochs
    assert build_eval_specs(cfg, 0) == [s for e in epochs for s in e]
    one = EvalConfig(tasks=TASKS, perturb="camera:1-2,robot_init:4", samples_per_cell=2)
    assert build_eval_specs(one, 0) != build_eval_specs(one, 1)  # seeds draw different samples


@pytest.mark.parametrize("epochs", [1, 5])
def test_eval_never_uses_the_few_shot_training_subset(epochs):
    """3 samples per (task, family) cell train; evaluation at any seed/epoch count is disjoint from them."""
    from savla.envs import list_tasks
    from savla.rl.rollout import RolloutConfig
    from savla.rl.trainer import training_specs

    tasks = list_tasks()
    train = training_specs(RolloutConfig(tasks=tasks, train_subset=3))  # none, camera:3, robot_init:3, layout:3
    assert len(train) == len(tasks) * 4 * 3
    counts = {}
    for s in train:
        counts[(s.task, s.family)] = counts.get((s.task, s.family), 0) + 1
    assert set(counts.values()) == {3}
    cfg = EvalConfig(tasks=tasks, perturb="none,camera:1-5,robot_init:1-5,layout:3", samples_per_cell=1, epochs=epochs)
    for seed in (0, 1):
        assert not {_key(s) for s in build_eval_specs(cfg, seed, exclude=train)} & {_key(s) for s in train}


def test_experiment_evaluations_exclude_every_arms_training_subset():
    from savla.experiments.config import load_experiment
    from savla.experiments.pipeline import _eval_cfg, excluded_specs, rl_config
    from savla.rl.trainer import training_specs

    cfg = load_experiment("configs/experiments/rq2_reward_density.yaml", "quick")
    exclude = excluded_specs(cfg)
    train = {_key(s) for arm in cfg.arms for s in training_specs(rl_config(cfg, arm, 0).rollout)}
    assert train and {_key(s) for s in exclude} == train
    for seed in cfg.run.seeds:
        for perturb in (cfg.run.eval.perturb, cfg.run.eval.curve_perturb):
            ev = build_eval_specs(_eval_cfg(cfg, "ckpt", seed, perturb, 0), seed, exclude)
            assert ev and not {_key(s) for s in ev} & train


def test_videos_are_spread_over_the_set():
    assert video_episodes(10, 3) == [0, 4, 9] and video_episodes(9, 3) == [0, 4, 8]
    assert video_episodes(2, 5) == [0, 1] and video_episodes(0, 2) == [] and video_episodes(7, 0) == []


class _StillPolicy:
    """Holds still: every episode runs to its step limit and fails."""

    cfg = SimpleNamespace(n_exec=2, horizon=4, action_dim=7, image_size=16)
    device = "cpu"

    def act(self, obs, noise=None):
        assert noise is not None and noise.shape == (len(obs["instruction"]), 4, 7)  # x_1 from the episodes' generators
        return np.zeros((len(obs["instruction"]), 4, 7), dtype=np.float32)


def test_run_evaluation_writes_json_markdown_videos_and_strips(tmp_path):
    cfg = EvalConfig(tasks=["left-cube-plate"], perturb="camera:1,robot_init:2", samples_per_cell=1, epochs=2,
                     seeds=[0, 1], num_envs=1, max_steps=4, videos=2, out_dir=str(tmp_path))
    summary = run_evaluation(cfg, policy=_StillPolicy())
    assert summary["episodes"] == 8 and summary["seeds"] == 2 and summary["success_rate"] == 0.0
    assert set(summary["families"]) == {"camera", "robot_init"} and summary["tasks"]["left-cube-plate"]["episodes"] == 8
    lo, hi = summary["ci95"]
    assert lo == 0.0 and 0.3 < hi < 0.4  # Wilson upper bound for 0/8 is 0.324
    data = json.loads((tmp_path / "eval.json").read_text())
    recs = data["episodes"]["0"]
    assert [r["epoch"] for r in recs] == [0, 0, 1, 1] and all(r["steps"] == 4 for r in recs)
    md = (tmp_path / "eval.md").read_text()
    assert "95% CI" in md and "## By task" in md and "| camera:1 |" in md
    videos = sorted((tmp_path / "videos").glob("*.mp4"))
    strips = sorted((tmp_path / "videos").glob("*.png"))
    assert len(videos) == len(strips) == 4  # 2 per seed, one keyframe strip each
    import imageio.v2 as imageio

    strip = imageio.imread(strips[0])
    assert strip.shape == (16, 4 * 16 + 3 * 2, 3)  # an episode of 4 frames: 4 frames, 3 gaps of 2 px


def test_run_evaluation_renders_videos_at_video_size(tmp_path):
    from savla.eval.media import read_video

    cfg = EvalConfig(tasks=["left-cube-plate"], perturb="camera:1", samples_per_cell=2, num_envs=2,
                     max_steps=4, videos=1, video_size=48, out_dir=str(tmp_path))
    run_evaluation(cfg, policy=_StillPolicy())
    (video,) = (tmp_path / "videos").glob("*.mp4")
    assert {f.shape for f in read_video(video)} == {(48, 48, 3)}
    with pytest.raises(ValueError, match="video_size"):
        EvalConfig(video_size=0)


def test_keyframe_strip_has_eight_frames(tmp_path):
    import imageio.v2 as imageio

    from savla.eval.media import keyframe_strip, write_video

    frames = [np.full((8, 8, 3), i, dtype=np.uint8) for i in range(30)]
    strip = imageio.imread(keyframe_strip(frames, tmp_path / "s.png"))
    assert strip.shape == (8, 8 * 8 + 7 * 2, 3)
    assert strip[0, 0, 0] == 0 and strip[0, -1, 0] == 29  # first and last frame
    assert write_video(frames, tmp_path / "v.gif").stat().st_size > 0


@pytest.mark.parametrize("threads", [1, 0])
def test_run_evaluation_pins_the_policy_thread_count(tmp_path, threads):
    """Closed-loop outcomes follow float summation order, so the count is fixed, not inherited."""
    import torch

    seen = []

    class Counting(_StillPolicy):
        def act(self, obs, noise=None):
            seen.append(torch.get_num_threads())
            return super().act(obs, noise)

    cfg = EvalConfig(tasks=["left-cube-plate"], perturb="camera:1", samples_per_cell=1, num_envs=1,
                     max_steps=2, videos=0, out_dir=str(tmp_path), torch_threads=threads)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        run_evaluation(cfg, policy=Counting())
        assert seen and set(seen) == {1 if threads else 2}
        assert torch.get_num_threads() == 2  # restored afterwards
    finally:
        torch.set_num_threads(before)


def test_eval_n_exec_plays_as_a_checkpoint_saved_with_it(tmp_path):
    """``n_exec`` overrides the checkpoint's at evaluation: the same episode records as the same
    weights saved with that ``n_exec``, and fewer decisions per episode than the checkpoint's own."""
    import dataclasses

    import torch

    from savla.errors import SavlaError
    from savla.models.checkpoint import load_policy, save_policy
    from savla.models.policy import FlowMatchingPolicy, PolicyConfig

    torch.manual_seed(0)
    cfg = PolicyConfig(vision="vit", vit_width=32, vit_depth=1, vit_patch=16, width=32, heads=2, prefix_depth=1,
                       expert_depth=1, max_lang_tokens=8, fusion_heads=2, image_size=32)
    policy = FlowMatchingPolicy(cfg)
    five = save_policy(policy, tmp_path / "n5")
    policy.cfg = dataclasses.replace(cfg, n_exec=8)
    eight = save_policy(policy, tmp_path / "n8")
    decisions = []

    def counted(path, n_exec=0):
        loaded = load_policy(path)
        act = loaded.act
        loaded.act = lambda obs, noise=None: decisions.append(1) or act(obs, noise)
        ev = EvalConfig(tasks=["left-cube-plate"], perturb="none", samples_per_cell=2, num_envs=2, max_steps=16,
                        videos=0, n_exec=n_exec, out_dir=str(tmp_path / f"ev_{path.name}_{n_exec}"))
        run_evaluation(ev, policy=loaded)
        decisions_made = len(decisions)
        decisions.clear()
        return json.loads((tmp_path / f"ev_{path.name}_{n_exec}" / "eval.json").read_text())["episodes"], decisions_made

    saved, saved_calls = counted(eight)
    overridden, overridden_calls = counted(five, n_exec=8)
    own, own_calls = counted(five)
    assert overridden == saved and overridden_calls == saved_calls == 2  # 2 decisions of 8 steps, 2 envs batched
    assert own_calls == 4  # ceil(16 / 5)
    with pytest.raises(SavlaError, match="exceeds the policy's horizon"):
        run_evaluation(EvalConfig(tasks=["left-cube-plate"], perturb="none", samples_per_cell=1, n_exec=9,
                                  out_dir=str(tmp_path / "bad")), policy=load_policy(five))
    with pytest.raises(ValueError, match="n_exec must be >= 0"):
        EvalConfig(n_exec=-1)
