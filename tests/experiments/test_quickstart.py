"""The main job end to end on a seconds-scale config; the second run reuses every stage."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from savla import config as config_lib
from savla.errors import SavlaError

ROOT = Path(__file__).resolve().parents[2]


def test_stage_diffs_are_typed_mappings():
    """``rl.iterations=25`` changes one value of the main job's RL diff and keeps the rest; a typo is one line."""
    from savla.experiments.quickstart import QuickstartConfig, rl_config, sft_config

    cfg = config_lib.resolve(QuickstartConfig, None, ["rl.iterations=25", "sft.stop_after=500"])
    rl = rl_config(cfg)
    assert (rl.iterations, rl.rollout.num_envs, rl.rollout.max_steps) == (25, 48, 100)
    assert rl.engine.overlap_update and rl.ppo.proximal == "auto"  # each update beside the next rollout, its lag re-scored
    assert (rl.ppo.lr_policy, rl.ppo.lr_schedule, rl.ppo.desired_kl) == (1e-5, "adaptive_kl", 0.5)  # the preset's
    assert (rl.rollout.train_subset, rl.rollout.perturb, rl.rollout.tasks) == (cfg.train_starts, ["none"], cfg.tasks)
    sft = sft_config(cfg, "enc/final")
    assert (sft.steps, sft.stop_after, sft.policy.fusion, sft.policy.image_size) == (3000, 500, "on", cfg.image_size)
    with pytest.raises(SavlaError, match="unknown config key 'rl.ppo.lr_polcy'"):
        config_lib.resolve(QuickstartConfig, None, ["rl.ppo.lr_polcy=1e-4"])


def test_n_exec_reaches_rl_and_every_evaluation_arm():
    """``n_exec`` plays RL and both arms of both sets alike (0, the default: each checkpoint's own)."""
    from savla.experiments.quickstart import QuickstartConfig, eval_config, rl_config

    default = config_lib.resolve(QuickstartConfig, None, [])
    assert rl_config(default).rollout.n_exec == 0 and eval_config(default, "ckpt", 12).n_exec == 0
    eight = config_lib.resolve(QuickstartConfig, None, ["n_exec=8"])
    assert rl_config(eight).rollout.n_exec == 8
    assert {eval_config(eight, ckpt, n).n_exec for ckpt in ("sft", "rl") for n in (eight.train_starts, eight.heldout_starts)} == {8}
    with pytest.raises(SavlaError, match="n_exec must be >= 0"):
        config_lib.resolve(QuickstartConfig, None, ["n_exec=-1"])


def _run(out, *extra):
    cmd = [sys.executable, "-m", "savla.cli.main", "quickstart", "--config", str(ROOT / "configs/quickstart/smoke.yaml"),
           f"out_dir={out}", f"spatial_preset={ROOT / 'configs/spatial/quick.yaml'}",
           f"sft_preset={ROOT / 'configs/sft/quick.yaml'}", f"rl_preset={ROOT / 'configs/rl/scan_dense.yaml'}",
           f"distill_preset={ROOT / 'configs/spatial_distill/default.yaml'}", *extra]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1]), proc.stderr


def test_quickstart_runs_every_stage_then_reuses_them(tmp_path):
    out = tmp_path / "qs"
    first, _ = _run(out)
    assert set(first) >= {"wall_s", "report", "success_before", "success_after", "episodes", "p_value", "ci95_before",
                          "ci95_after", "held_out"}
    assert first["episodes"] == 2 and first["held_out"]["episodes"] == 1  # 1 training start x 2 plays; 1 held-out start
    report = Path(first["report"]).read_text()
    assert "SA-VLA RL" in report and "training starts" in report and "held-out starts" in report
    assert (out / "rl_curve.png").is_file()
    assert list(out.glob("stages/eval_training_after/*/videos/*.mp4"))
    timings = json.loads((out / "summary.json").read_text())["timings"]
    evals = {f"eval_{s}_{a}" for s in ("training", "heldout") for a in ("before", "after")}
    assert set(timings) == {"demos", "spatial", "sft", "distill", "rl"} | evals and timings["sft"] > 0
    second, log = _run(out)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["timings"] == timings  # the wall times each stage was computed in, not its lookup
    assert sorted(summary["reused"]) == sorted(timings)
    # a kept checkpoint by name: the RL stage is reused and that checkpoint evaluated (here the last one, so
    # its evaluations are reused too); a name the stage does not keep is a one-line error
    named, log = _run(out, "rl_checkpoint=iter_000001")
    assert "evaluating the RL checkpoint iter_000001" in log and named["success_after"] == first["success_after"]
    cmd = [sys.executable, "-m", "savla.cli.main", "quickstart", "--config", str(ROOT / "configs/quickstart/smoke.yaml"),
           f"out_dir={out}", f"spatial_preset={ROOT / 'configs/spatial/quick.yaml'}", f"sft_preset={ROOT / 'configs/sft/quick.yaml'}",
           f"rl_preset={ROOT / 'configs/rl/scan_dense.yaml'}", "rl_checkpoint=iter_000009"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert proc.returncode == 2 and "keeps no checkpoint 'iter_000009' (kept: iter_000001)" in proc.stderr
    assert f"| sft | {timings['sft']} (reused) |" in Path(second["report"]).read_text()
    assert second["success_before"] == first["success_before"]
    assert second["success_after"] == first["success_after"]
    for stage in ("demos", "spatial", "sft", "distill", "rl", *evals):
        assert f"[{stage}] reused" in log
    # the run folder moved elsewhere: every stage is still its own, read where it now is
    moved = tmp_path / "moved" / "qs"
    shutil.move(str(out), str(moved))
    third, log = _run(moved)
    assert third["success_after"] == first["success_after"] and third["success_before"] == first["success_before"]
    for stage in ("demos", "spatial", "sft", "distill", "rl", *evals):
        assert f"[{stage}] reused" in log
    assert not [f for f in moved.rglob("stage.json") if str(out) in f.read_text()]


def test_exported_policy_is_used_hash_checked_and_tampering_is_refused(tmp_path):
    """--from-scratch --export-policy writes the SFT policy with its provenance; a later quickstart
    starts from it (no demo, encoder or SFT stage) after checking every file's hash."""
    ship = tmp_path / "ship"
    _, _ = _run(tmp_path / "a", "--from-scratch", "--export-policy", str(ship))
    prov = json.loads((ship / "PROVENANCE.json").read_text())
    assert prov["command"].startswith("savla quickstart") and "--export-policy" in prov["command"]
    assert {"sft", "spatial", "demos", "seed", "files", "code", "code_fingerprint"} <= set(prov) and len(prov["demos"]["sha256"]) == 64
    assert "model.safetensors" in prov["files"] and any(f.startswith("spatial/") for f in prov["files"])
    # RL starts from the SFT policy with its encoder distilled to depth 2, and that is what is exported
    assert prov["distill"]["depth"] == 2 and set(prov["distill_result"]) >= {"token_rel_mse", "action_rmse"}
    assert json.loads((ship / "spatial" / "config.json").read_text())["encoder"]["depth"] == 2
    summary, log = _run(tmp_path / "b", f"sft_policy={ship}", "rl_checkpoint=best")
    assert summary["policy"] == str(ship)
    assert "evaluating the best RL checkpoint: iteration 1" in log  # the smoke run's one iteration is its best
    assert "[sft]" not in log and "[demos]" not in log and "[rl] done" in log
    with open(ship / "norm_stats.json", "a") as f:
        f.write(" ")
    cmd = [sys.executable, "-m", "savla.cli.main", "quickstart", "--config", str(ROOT / "configs/quickstart/smoke.yaml"),
           f"out_dir={tmp_path / 'c'}", f"sft_policy={ship}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert proc.returncode == 2 and "do not match their hashes" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_the_default_rl_is_the_measured_recipe():
    """The default quickstart's RL: 30 overlapped iterations of 48 envs x 100 steps, 8 PPO epochs per update
    (docs/results/rl.md), SA-VLA's SCAN noise and dense reward; the long presets keep the 4 epochs they were measured with."""
    from savla.experiments.quickstart import QuickstartConfig, rl_config

    rl = rl_config(config_lib.resolve(QuickstartConfig, None, []))
    assert (rl.iterations, rl.rollout.num_envs, rl.rollout.max_steps, rl.ppo.update_epochs) == (30, 48, 100, 8)
    assert rl.engine.overlap_update and rl.noise.mode == "scan" and rl.reward.kind == "dense"
    for preset in ("long_rl", "rl_480"):
        assert rl_config(config_lib.resolve(QuickstartConfig, ROOT / f"configs/quickstart/{preset}.yaml", [])).ppo.update_epochs == 4


def test_the_long_rl_preset_is_the_measured_recipe():
    """configs/quickstart/long_rl.yaml resolves to the 120-iteration recipe of docs/results/rl.md."""
    from savla.experiments.quickstart import QuickstartConfig, rl_config
    from savla.rl.ppo import desired_kl_at

    cfg = config_lib.resolve(QuickstartConfig, ROOT / "configs/quickstart/long_rl.yaml", ["rl.seed=2"])
    rl = rl_config(cfg)
    assert (rl.iterations, rl.seed, rl.rollout.num_envs, rl.rollout.max_steps) == (120, 2, 48, 100)
    assert rl.engine.overlap_update and rl.ppo.proximal == "auto" and rl.noise.mode == "scan"
    assert [desired_kl_at(rl.ppo, it) for it in (0, 60, 120)] == pytest.approx([0.5, 0.325, 0.15])
    assert (cfg.rl_checkpoint, cfg.heldout_starts, cfg.train_starts, cfg.plays) == ("best", 24, 12, 3)


def test_the_480_iteration_preset_is_long_rl_run_longer():
    """configs/quickstart/rl_480.yaml is the long_rl recipe with 480 iterations (the runs of docs/results/rl.md)."""
    from savla.experiments.quickstart import QuickstartConfig, rl_config

    long, full = (config_lib.resolve(QuickstartConfig, ROOT / f"configs/quickstart/{name}.yaml") for name in ("long_rl", "rl_480"))
    a, b = rl_config(long), rl_config(full)
    assert (b.iterations, b.keep_checkpoints) == (480, 49)
    assert config_lib.to_dict(b) == {**config_lib.to_dict(a), "iterations": 480, "keep_checkpoints": 49}
    assert config_lib.to_dict(full) == {**config_lib.to_dict(long), "rl": config_lib.to_dict(full)["rl"]}


def test_an_interrupted_rl_stage_goes_on_from_its_newest_checkpoint(tmp_path):
    """A quickstart started again after its RL stage was killed resumes that run (same numbers as an
    uninterrupted one) instead of training from the SFT policy again."""
    from savla.experiments.quickstart import _train_or_resume
    from savla.models.checkpoint import save_policy
    from savla.models.policy import FlowMatchingPolicy, PolicyConfig
    from savla.rl.trainer import resolve_config
    from savla.utils.run_dir import read_metrics

    pcfg = PolicyConfig(vision="vit", vit_width=32, vit_depth=1, width=32, heads=2, prefix_depth=1, expert_depth=1,
                        max_lang_tokens=8, fusion_heads=2)
    init = str(save_policy(FlowMatchingPolicy(pcfg), tmp_path / "sft"))
    smoke = ROOT / "configs" / "rl" / "smoke.yaml"

    def cfg(out, iterations):
        return resolve_config(smoke, ["rollout.asynchronous=false", f"iterations={iterations}"], out, resume=False)

    full, part = tmp_path / "full", tmp_path / "part"
    _train_or_resume(cfg(full, 3), init, full)
    _train_or_resume(cfg(part, 2), init, part)  # the stage killed after its checkpoint at iteration 2
    result = _train_or_resume(cfg(part, 3), init, part)
    clean = lambda ms: [{k: v for k, v in m.items() if not k.startswith("time/")} for m in ms]  # noqa: E731
    assert clean(read_metrics(part)) == clean(read_metrics(full)) and len(read_metrics(part)) == 3
    assert result["checkpoint"].endswith("iter_000003")
