"""`savla train rl` end to end on the real env and policy; kill -9 then --resume replays exactly."""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from savla.utils.run_dir import read_metrics

ROOT = Path(__file__).resolve().parents[2]
SMOKE = ROOT / "configs" / "rl" / "smoke.yaml"


def _cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "savla.cli.main", "train", "rl", *args]


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


def _comparable(run: Path) -> list[dict]:
    """Metrics without wall-clock timings (those legitimately differ between runs); NaN -> None."""
    clean = lambda v: None if isinstance(v, float) and math.isnan(v) else v  # noqa: E731
    return [{k: clean(v) for k, v in m.items() if not k.startswith("time/")} for m in read_metrics(run)]


def kill_at_checkpoint(args: list[str], full: Path, killed: Path, checkpoint: str) -> tuple[str, str]:
    """Start the same run twice; kill -9 the one into ``killed`` once it has written ``checkpoint``
    and let the one into ``full`` finish. Returns the finished run's stdout and stderr."""
    # the interrupted run starts first; the uninterrupted one runs beside it
    victim = subprocess.Popen(_cmd(*args, "--out", str(killed)), cwd=ROOT, env=_env(),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ref = subprocess.Popen(_cmd(*args, "--out", str(full)), cwd=ROOT, env=_env(),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pointer = killed / "checkpoints" / "latest"
    deadline = time.time() + 120
    while time.time() < deadline and victim.poll() is None:
        if pointer.is_file() and pointer.read_text().strip() == checkpoint:
            break
        time.sleep(0.01)
    assert victim.poll() is None, f"run ended before it could be killed: {victim.communicate()[1][-2000:]}"
    os.kill(victim.pid, signal.SIGKILL)
    victim.wait()
    assert victim.returncode == -signal.SIGKILL
    out, err = ref.communicate(timeout=180)
    assert ref.returncode == 0, err[-3000:]
    return out, err


def test_train_rl_smoke_then_kill_and_resume_is_exact(tiny_policy: Path, tmp_path: Path) -> None:
    full, killed = tmp_path / "full", tmp_path / "killed"
    out, _ = kill_at_checkpoint(["--config", str(SMOKE), "--init", str(tiny_policy), "iterations=3", "rollout.asynchronous=false"],
                                full, killed, "iter_000001")
    result = json.loads(out.strip().splitlines()[-1])  # the smoke run: last line is the JSON summary
    assert result["iterations"] == 3 and Path(result["checkpoint"]).name == "iter_000003"
    from savla.models.checkpoint import load_policy

    assert load_policy(result["checkpoint"]).cfg.width == 32  # the RL checkpoint is a policy folder eval can read

    resumed = subprocess.run(_cmd("--out", str(killed), "--resume"), cwd=ROOT, env=_env(),
                             capture_output=True, text=True, timeout=180)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "resuming from" in resumed.stderr and "(iteration 3)" not in resumed.stderr
    a, b = _comparable(full), _comparable(killed)
    assert [m["step"] for m in b] == [0, 1, 2]
    assert a == b
    assert all("noise/scan_floor_mean" in m and "train/approx_kl" in m for m in a)
    timed = read_metrics(full)
    for m in timed:  # every iteration logs its time breakdown
        assert m["time/iteration_s"] >= m["time/rollout_s"] + m["time/update_s"] > 0
        assert m["time/env_steps_per_s_total"] == pytest.approx(m["rollout/env_steps"] / m["time/iteration_s"])
    assert "time/startup_s" in timed[0] and not any("time/startup_s" in m for m in timed[1:])
    # the best checkpoint by training plays: named in the result, recorded alike by the resumed run
    best = json.loads((full / "checkpoints" / "best.json").read_text())
    assert result["best_checkpoint"] == str(full / "checkpoints" / best["name"]) and result["best_iteration"] == best["iteration"]
    assert (killed / "checkpoints" / "best.json").read_text() == (full / "checkpoints" / "best.json").read_text()

    # a finished run extended on resume (iterations=3) trains as the run started with 3 iterations
    short = tmp_path / "short"
    first = subprocess.run(_cmd("--config", str(SMOKE), "--init", str(tiny_policy), "iterations=2", "rollout.asynchronous=false",
                                "--out", str(short)), cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=180)
    assert first.returncode == 0, first.stderr[-3000:]
    longer = subprocess.run(_cmd("--out", str(short), "--resume", "iterations=3"), cwd=ROOT, env=_env(),
                            capture_output=True, text=True, timeout=180)
    assert longer.returncode == 0, longer.stderr[-3000:]
    assert "(iteration 2)" in longer.stderr
    assert _comparable(short) == a
    assert "iterations: 3\n" in (short / "config.yaml").read_text()  # a later plain --resume keeps the new length
    shorter = subprocess.run(_cmd("--out", str(short), "--resume", "iterations=2"), cwd=ROOT, env=_env(),
                             capture_output=True, text=True, timeout=180)
    assert shorter.returncode == 2 and "has done 3 iterations" in shorter.stderr
    assert "iterations: 3\n" in (short / "config.yaml").read_text()  # nothing rewritten


def test_resume_overrides_only_what_leaves_the_run_unchanged(tmp_path: Path) -> None:
    from savla import config as config_lib
    from savla.errors import SavlaError
    from savla.rl.trainer import resolve_config

    config_lib.save(resolve_config(SMOKE, ["iterations=2"], tmp_path, resume=False), tmp_path / "config.yaml")
    cfg = resolve_config(None, ["iterations=5", "keep_checkpoints=9"], tmp_path, resume=True)
    assert (cfg.iterations, cfg.keep_checkpoints) == (5, 9)
    assert cfg.ppo == resolve_config(None, [], tmp_path, resume=True).ppo
    with pytest.raises(SavlaError, match="'ppo.lr_policy' cannot change on resume"):
        resolve_config(None, ["iterations=5", "ppo.lr_policy=1e-3"], tmp_path, resume=True)


def test_resume_without_checkpoint_is_a_one_line_error(tmp_path: Path) -> None:
    (tmp_path / "config.yaml").write_text("iterations: 1\n")
    r = subprocess.run(_cmd("--out", str(tmp_path), "--resume"), cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip().startswith("savla: error:") and len(r.stderr.strip().splitlines()) == 1


def test_bench_rollout_prints_rates(tiny_policy: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "savla.cli.main", "bench", "rollout", "--num-envs", "2", "--iterations", "1",
                        "--chunks", "2", "--sync", "--policy", str(tiny_policy)],
                       cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-3000:]
    row = json.loads(r.stdout.strip().splitlines()[-1])
    for key in ("bare_env_steps_per_s", "rollout_env_steps_per_s", "ratio"):
        assert row[key] > 0
    assert row["ratio"] == pytest.approx(row["rollout_env_steps_per_s"] / row["bare_env_steps_per_s"], rel=1e-2)


def test_group_advantage_with_a_rollout_shorter_than_an_episode_fails_before_writing(tiny_policy: Path, tmp_path: Path) -> None:
    from savla.errors import SavlaError
    from savla.rl.config import RLConfig
    from savla.rl.ppo import PPOConfig
    from savla.rl.rollout import RolloutConfig
    from savla.rl.trainer import train_rl

    cfg = RLConfig(ppo=PPOConfig(advantage="group"),
                   rollout=RolloutConfig(tasks=["left-cube-plate"], perturb=["none"], num_envs=6, grouped_starts=True,
                                         chunks_per_iter=2, max_steps=100))
    with pytest.raises(SavlaError, match="covers 10 of 100 steps"):
        train_rl(cfg, tiny_policy, tmp_path / "run")
    assert not (tmp_path / "run" / "config.yaml").exists()


def _smoke_cfg(tmp_path: Path, *overrides: str):  # noqa: ANN202
    from savla.rl.trainer import resolve_config

    return resolve_config(SMOKE, ["rollout.asynchronous=false", *overrides], tmp_path, resume=False)


def test_nonfinite_updates_are_skipped_then_stop_the_run_naming_the_last_good_checkpoint(
    tiny_policy: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    from savla.errors import SavlaError
    from savla.rl import ppo as ppo_mod
    from savla.rl.trainer import train_rl

    real = ppo_mod.PPOObjective.forward

    def nan_from_iteration_2(self, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
        loss, stats = real(self, *args, **kwargs)
        return (loss * float("nan") if args[-1] >= 2 else loss), stats  # args[-1]: train_step

    monkeypatch.setattr(ppo_mod.PPOObjective, "forward", nan_from_iteration_2)
    caplog.set_level(logging.INFO, logger="savla.rl.trainer")
    cfg = _smoke_cfg(tmp_path, "iterations=10", "max_nonfinite_iterations=2")
    out = tmp_path / "run"
    with pytest.raises(SavlaError) as err:
        train_rl(cfg, tiny_policy, out)
    msg = str(err.value)
    assert "\n" not in msg and "2 iterations in a row" in msg
    assert str(out / "checkpoints" / "iter_000002") in msg and f"savla train rl --out {out} --resume" in msg
    lines = read_metrics(out)
    assert [m["step"] for m in lines] == [0, 1, 2, 3]
    assert [m["train/nonfinite_skipped"] for m in lines] == [0, 0, 2, 2]  # smoke: 1 epoch x 2 minibatches
    assert (out / "checkpoints" / "latest").read_text().strip() == "iter_000002"  # skipped iterations wrote none
    # the smoke rollout (2 chunks) ends no episode: the log line says so rather than "nan"
    iter_lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("iter ")]
    assert len(iter_lines) == 4 and not any("nan" in ln for ln in iter_lines)
    assert "no episode ended" in iter_lines[0] and "skipped 2 non-finite updates" in iter_lines[3]


def test_iteration_line_with_and_without_ended_episodes() -> None:
    from savla.rl.trainer import iteration_line

    ended = iteration_line(4, {"rollout/episodes": 3.0, "rollout/success_rate": 1 / 3, "rollout/return_mean": 2.5,
                               "rollout/dropped_episodes": 1.0, "train/approx_kl": 0.01, "train/nonfinite_skipped": 0.0})
    assert ended == "iter 4 success 0.333 return 2.500 (3 episodes) dropped 1 kl 0.0100"
    with_starts = iteration_line(4, {"rollout/episodes": 3.0, "rollout/success_rate": 2 / 3, "rollout/start_success_rate": 0.5,
                                     "rollout/return_mean": 2.5})
    assert with_starts == "iter 4 start success 0.500, success 0.667 return 2.500 (3 episodes)"
    none = iteration_line(0, {"rollout/episodes": 0.0, "rollout/success_rate": math.nan, "rollout/return_mean": math.nan,
                              "rollout/success_any": 0.5})
    assert "nan" not in none and "no episode ended" in none and "success seen 0.500" in none


def test_rl_plays_the_policy_at_its_own_image_size_and_records_it(tmp_path: Path) -> None:
    """No rollout.image_size to keep in step with the policy: the env settings come from its checkpoint."""
    from savla.envs import EnvConfig
    from savla.models.checkpoint import read_env_config, save_policy
    from savla.models.policy import FlowMatchingPolicy, PolicyConfig
    from savla.rl.trainer import resolve_config, train_rl

    cfg = PolicyConfig(vision="vit", vit_width=32, vit_depth=1, vit_patch=16, width=32, heads=2, prefix_depth=1,
                       expert_depth=1, max_lang_tokens=8, fusion_heads=2, image_size=32)
    init = save_policy(FlowMatchingPolicy(cfg), tmp_path / "sft", env=EnvConfig(image_size=32))
    rl_cfg = resolve_config(SMOKE, ["iterations=1", "rollout.asynchronous=false", "rollout.max_steps=6",
                                    "rollout.chunks_per_iter=1", "rollout.num_envs=2", "device=cpu"], tmp_path / "run", resume=False)
    result = train_rl(rl_cfg, init, tmp_path / "run")
    assert read_env_config(result["checkpoint"]) == EnvConfig(image_size=32, max_steps=6)
    # a run folder saved while the rollout kept its own image size still resumes
    saved = tmp_path / "run" / "config.yaml"
    saved.write_text(saved.read_text().replace("rollout:\n", "rollout:\n  image_size: 32\n", 1))
    assert resolve_config(None, [], tmp_path / "run", resume=True).rollout.max_steps == 6


def test_a_curriculum_run_plays_growing_starts_and_picks_its_best_among_whole_ones(tiny_policy: Path, tmp_path: Path) -> None:
    """With ``rollout.curriculum`` the training plays of the ramp (easier starts) never make a checkpoint
    the best: best.json names one whose window played the cells' own starts."""
    from savla.rl.trainer import train_rl

    cfg = _smoke_cfg(tmp_path, "iterations=3", "rollout.perturb=[robot_init:3]", "rollout.max_steps=6",
                     "rollout.curriculum.families=[robot_init]", "rollout.curriculum.start=0.0", "rollout.curriculum.iterations=2",
                     "rollout.curriculum.step=0.5")
    result = train_rl(cfg, tiny_policy, tmp_path / "run")
    lines = read_metrics(tmp_path / "run")
    assert [m["rollout/curriculum_scale"] for m in lines] == [0.0, 0.5, 1.0]
    assert result["best_iteration"] == 3  # windows 1 and 2 played scaled starts only


def test_rollout_n_exec_executes_that_many_actions_per_decision_and_the_checkpoint_records_it(tiny_policy: Path, tmp_path: Path) -> None:
    """``rollout.n_exec`` overrides the checkpoint's (5 here): 2 chunks of 8 actions play 16 steps per worker
    and the RL checkpoint says 8; past the horizon is a one-line error before anything is written."""
    from savla.errors import SavlaError
    from savla.models.checkpoint import load_policy
    from savla.rl.trainer import train_rl

    assert load_policy(tiny_policy).cfg.n_exec == 5
    cfg = _smoke_cfg(tmp_path, "iterations=1", "rollout.num_envs=2", "rollout.chunks_per_iter=2", "rollout.max_steps=50",
                     "rollout.n_exec=8")
    result = train_rl(cfg, tiny_policy, tmp_path / "run")
    (metrics,) = read_metrics(tmp_path / "run")
    assert metrics["rollout/env_steps"] == 2 * 2 * 8  # no episode ends in 16 of 50 steps
    assert load_policy(result["checkpoint"]).cfg.n_exec == 8
    too_long = _smoke_cfg(tmp_path, "iterations=1", "rollout.n_exec=9")
    with pytest.raises(SavlaError, match="n_exec=9 exceeds the policy's horizon of 8") as err:
        train_rl(too_long, tiny_policy, tmp_path / "run9")
    assert "\n" not in str(err.value) and not (tmp_path / "run9").exists()  # nothing written
