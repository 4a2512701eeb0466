"""`savla bench rl`: real training iterations on a tiny setting; the breakdown adds up (no timed asserts)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from savla.utils.run_dir import read_metrics

ROOT = Path(__file__).resolve().parents[2]
SMOKE = ROOT / "configs" / "rl" / "smoke.yaml"


def _bench(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.run([sys.executable, "-m", "savla.cli.main", "bench", "rl", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)


def test_bench_rl_breakdown_adds_up(tiny_policy: Path, tmp_path: Path) -> None:
    out = tmp_path / "runs"
    r = _bench("--config", str(SMOKE), "--num-envs", "1", "2", "--iterations", "2", "--bare-steps", "3",
               "--init", str(tiny_policy), "--out", str(out), "rollout.asynchronous=false")
    assert r.returncode == 0, r.stderr[-3000:]
    lines = r.stdout.strip().splitlines()
    row = json.loads(lines[-1])
    assert "update %" in lines[0] and len(lines) == 2 + 2  # header, one table row per setting, the JSON
    for key in ("env_steps_per_s", "bare_env_steps_per_s", "update_fraction", "startup_s"):
        assert key in row
    assert [s["num_envs"] for s in row["settings"]] == [1, 2]
    assert row["num_envs"] in (1, 2) and row["env_steps_per_s"] == max(s["env_steps_per_s"] for s in row["settings"])
    for s in row["settings"]:
        n = int(s["num_envs"])
        assert s["rollout_s"] + s["update_s"] + s["other_s"] == pytest.approx(s["iteration_s"], abs=1e-3)
        assert s["env_wait_s"] + s["policy_s"] <= s["rollout_s"] + 1e-3  # serial rollout: its parts, not overlapped
        assert min(s["update_s"], s["other_s"], s["startup_s"], s["bare_env_steps_per_s"]) > 0
        assert 0 < s["update_fraction"] < 1
        assert s["iterations_measured"] == 1  # of 2: the first is the warm-up
        assert 0 < s["env_steps"] <= n * 2 * 5  # smoke: 2 chunks of n_exec=5 steps per env
        assert s["env_steps_per_s"] == pytest.approx(s["env_steps"] / s["iteration_s"], rel=1e-3)
        logged = read_metrics(out / f"envs_{n}")  # the run's own log: what `savla train rl` writes
        assert [m["step"] for m in logged] == [0, 1]
        assert s["update_s"] == pytest.approx(logged[1]["time/update_s"], abs=1e-3)
        assert (out / f"envs_{n}" / "checkpoints" / "iter_000002").is_dir()  # a checkpoint every iteration


def test_fresh_policies_load_through_the_checkpoint_code(tmp_path: Path) -> None:
    from savla.models.checkpoint import load_policy
    from savla.models.spatial import load_spatial_encoder
    from savla.rl.bench_train import fresh_policy

    plain = load_policy(fresh_policy("plain", tmp_path / "plain"))
    fused = load_policy(fresh_policy("fused", tmp_path / "fused"))
    assert plain.fusion is None and plain.cfg.vision == "efficientnet"
    assert fused.fusion is not None and Path(fused.cfg.spatial_checkpoint) == tmp_path / "fused" / "spatial"
    assert load_spatial_encoder(fused.cfg.spatial_checkpoint).cfg.dim == 128


def test_bench_rl_bad_input_is_one_line(tmp_path: Path) -> None:
    r = _bench("--config", str(SMOKE), "--num-envs", "0")
    assert r.returncode == 2 and r.stderr.strip().startswith("savla: error:") and len(r.stderr.strip().splitlines()) == 1
    r = _bench("--config", str(SMOKE), "--init", str(tmp_path / "missing"))
    assert r.returncode == 2 and "--init" in r.stderr


def _iteration(steps: float, wall: float, ahead: float = 0.0, update: float = 1.0, overlap: float = 0.0) -> dict:
    return {"rollout/env_steps": steps, "time/iteration_s": wall, "time/rollout_ahead": ahead, "time/update_s": update,
            "time/update_overlap_s": overlap, "time/startup_s": 1.0}


def test_summary_counts_each_rollout_in_the_iteration_that_played_it() -> None:
    from savla.rl.bench_train import played_env_steps, summarize

    sequential = [_iteration(100, 10), _iteration(100, 10), _iteration(100, 10)]
    assert played_env_steps(sequential) == [100, 100, 100]
    assert summarize(sequential)["env_steps_per_s"] == pytest.approx(10.0)
    assert summarize(sequential)["update_fraction"] == pytest.approx(0.1)
    # overlapped: rollouts 1 and 2 played beside updates 0 and 1; the last iteration drains (update only)
    overlapped = [_iteration(100, 12, 0, overlap=1), _iteration(100, 6, 1, overlap=1), _iteration(100, 1, 1)]
    assert played_env_steps(overlapped) == [200, 100, 0]
    row = summarize(overlapped)  # iterations 1-2: one rollout's steps in 7 s, not two
    assert row["env_steps_per_s"] == pytest.approx(100 / 7)
    assert row["update_fraction"] == pytest.approx((2 - 1) / 7)  # only the update time no rollout ran beside
    assert row["env_steps_per_s_all"] == pytest.approx(300 / 19)
