"""Collecting scripted-expert demos from the real tabletop env, via the library and the CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from savla.data import inspect_demos, read_demos
from savla.data.collect import collect_demos, collect_start_demos
from savla.data.dataset import ChunkDataset
from savla.errors import SavlaError


def test_collect_balances_tasks_and_loads(tmp_path):
    out = tmp_path / "demos.hdf5"
    tasks = ["left-cube-plate", "green-can-plate"]
    result = collect_demos(tasks, 3, out, perturb="robot_init:2", image_size=16, progress=False)
    assert result["episodes"] == 3 and result["successes"] == 3 and result["success_rate"] == 1.0
    assert result["saved"] == 3
    eps = read_demos(out)
    assert [ep.task for ep in eps] == ["left-cube-plate", "green-can-plate", "left-cube-plate"]
    for ep in eps:
        assert ep.perturb == "robot_init:2" and ep.image_size == (16, 16)
        assert ep.dones[-1] and not ep.dones[:-1].any() and ep.rewards[-1] == 1.0  # ends on success
        assert np.abs(ep.actions).max() <= 1.0 and ep.agentview.std() > 0  # real renders, bounded actions
        assert "plate" in ep.instruction
    assert sum(len(ep) for ep in eps) == result["steps"]
    info = inspect_demos(out)
    assert info.env_args["perturb"] == "robot_init:2" and info.env_args["tasks"] == tasks
    ds = ChunkDataset(out, horizon=4, image_size=16)
    assert len(ds) == result["steps"] and ds[0]["agentview"].shape == (3, 16, 16)
    with pytest.raises(SavlaError, match="16x16 images but 64x64"):
        ChunkDataset(out, image_size=64)


def test_collect_is_reproducible(tmp_path):
    a = collect_demos(["left-cube-plate"], 1, tmp_path / "a.hdf5", seed=3, image_size=8, progress=False)
    b = collect_demos(["left-cube-plate"], 1, tmp_path / "b.hdf5", seed=3, image_size=8, progress=False)
    assert a["steps"] == b["steps"]
    (ea,), (eb,) = read_demos(tmp_path / "a.hdf5"), read_demos(tmp_path / "b.hdf5")
    np.testing.assert_array_equal(ea.actions, eb.actions)
    np.testing.assert_array_equal(ea.agentview, eb.agentview)


def test_collect_errors(tmp_path):
    with pytest.raises(SavlaError, match="unknown tabletop task"):
        collect_demos(["nope"], 1, tmp_path / "x.hdf5", progress=False)
    with pytest.raises(SavlaError, match="episodes"):
        collect_demos(None, 0, tmp_path / "x.hdf5", progress=False)
    with pytest.raises(SavlaError):
        collect_demos(["left-cube-plate"], 1, tmp_path / "x.hdf5", perturb="camera:9", progress=False)
    assert not any(tmp_path.iterdir())  # nothing written on bad input


def test_start_demos_need_pinned_starts_and_play_each_once(tmp_path):
    from savla.envs.eval_sets import EpisodeSpec

    with pytest.raises(SavlaError, match="at least one start"):
        collect_start_demos([], tmp_path / "x.hdf5", progress=False)
    with pytest.raises(SavlaError, match="not pinned"):
        collect_start_demos([EpisodeSpec("left-cube-plate", "robot_init", 3, 7)], tmp_path / "x.hdf5", progress=False)
    assert not any(tmp_path.iterdir())
    start = EpisodeSpec("left-cube-plate", "robot_init", 3, 7).pinned()
    out = collect_start_demos([start, start], tmp_path / "s.hdf5", image_size=8, progress=False)
    assert out["episodes"] == 2 and out["saved"] == 2  # the expert solves this start
    a, b = read_demos(tmp_path / "s.hdf5")  # a pinned start and a deterministic expert: the same demo twice
    np.testing.assert_array_equal(a.actions, b.actions)
    assert a.perturb == "robot_init:3"


def _savla(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "savla.cli.main", *args], capture_output=True, text=True, timeout=120)


def test_cli_collect_and_info(tmp_path):
    out = tmp_path / "d.hdf5"
    proc = _savla("demos", "collect", "--suite", "tabletop", "--episodes", "2", "--tasks", "left-cube-plate",
                  "--out", str(out), "--image-size", "16", "--seed", "1")
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert (result["episodes"], result["successes"], result["success_rate"]) == (2, 2, 1.0)
    assert "collect" in proc.stderr  # the progress bar
    info = _savla("demos", "info", str(out), "--json")
    assert info.returncode == 0, info.stderr
    summary = json.loads(info.stdout)
    assert summary["demos"] == 2 and summary["image_size"] == [16, 16]
    assert summary["tasks"]["left-cube-plate"]["demos"] == 2
    table = _savla("demos", "info", str(out))
    assert "left-cube-plate" in table.stdout and "16x16" in table.stdout
    bad = _savla("demos", "info", str(tmp_path / "missing.hdf5"))
    assert bad.returncode == 2 and bad.stderr.strip().count("\n") == 0 and "does not exist" in bad.stderr
    noisy = _savla("demos", "collect", "--episodes", "1", "--tasks", "left-cube-plate", "--out", str(tmp_path / "n.hdf5"),
                   "--image-size", "8", "--no-progress", "--noise-std", "0.5", "--noise-hold", "3", "--noise-steps", "6")
    assert noisy.returncode == 0, noisy.stderr
    assert inspect_demos(tmp_path / "n.hdf5").env_args["action_noise"]["steps"] == 6
    shown = _savla("demos", "info", str(tmp_path / "n.hdf5"))
    assert "action noise (executed, not recorded): fraction 1.0, hold 3, std 0.5, steps 6" in shown.stdout
    assert "action noise" not in table.stdout  # clean demos say nothing of it
    dropped = _savla("demos", "collect", "--episodes", "1", "--tasks", "left-cube-plate", "--out", str(tmp_path / "p.hdf5"),
                     "--image-size", "8", "--no-progress", "--noise-std", "0.5", "--noise-hold", "3", "--noise-steps", "6",
                     "--noise-drop-pushed")
    assert dropped.returncode == 0, dropped.stderr
    assert inspect_demos(tmp_path / "p.hdf5").total == inspect_demos(tmp_path / "n.hdf5").total - 6
    wrong = _savla("demos", "collect", "--episodes", "1", "--out", str(tmp_path / "w.hdf5"), "--noise-hold", "0")
    assert wrong.returncode != 0 and "action noise needs" in wrong.stderr and wrong.stderr.strip().count("\n") == 0
    assert not (tmp_path / "w.hdf5").exists()


def test_collect_with_action_noise_records_it_and_keeps_clean_files_unchanged(tmp_path):
    from savla.envs.experts import ActionNoise

    clean = collect_demos(["left-cube-plate"], 2, tmp_path / "c.hdf5", seed=3, image_size=8, progress=False)
    off = collect_demos(["left-cube-plate"], 2, tmp_path / "o.hdf5", seed=3, image_size=8, progress=False,
                        noise=ActionNoise())
    assert "action_noise" not in inspect_demos(tmp_path / "c.hdf5").env_args
    assert inspect_demos(tmp_path / "o.hdf5").env_args == inspect_demos(tmp_path / "c.hdf5").env_args
    for a, b in zip(read_demos(tmp_path / "c.hdf5"), read_demos(tmp_path / "o.hdf5")):
        np.testing.assert_array_equal(a.actions, b.actions)
    assert off["steps"] == clean["steps"]
    noise = ActionNoise(std=0.5, hold=3, steps=6)
    noisy = collect_demos(["left-cube-plate"], 2, tmp_path / "n.hdf5", seed=3, image_size=8, progress=False, noise=noise)
    assert noisy["saved"] == 2
    assert inspect_demos(tmp_path / "n.hdf5").env_args["action_noise"] == {"std": 0.5, "hold": 3, "fraction": 1.0, "steps": 6}
    for a, b in zip(read_demos(tmp_path / "c.hdf5"), read_demos(tmp_path / "n.hdf5")):
        assert not np.array_equal(a.proprio[:6], b.proprio[:6])  # other states: the hand was pushed
        assert np.abs(b.actions).max() <= 1.0


def test_drop_pushed_demos_start_where_the_push_left_the_hand(tmp_path):
    from savla.envs.experts import ActionNoise

    kept = ActionNoise(std=0.5, hold=3, steps=6)
    dropped = ActionNoise(std=0.5, hold=3, steps=6, drop_pushed=True)
    collect_demos(["left-cube-plate"], 2, tmp_path / "k.hdf5", seed=3, image_size=8, progress=False, noise=kept)
    collect_demos(["left-cube-plate"], 2, tmp_path / "d.hdf5", seed=3, image_size=8, progress=False, noise=dropped)
    for a, b in zip(read_demos(tmp_path / "k.hdf5"), read_demos(tmp_path / "d.hdf5")):
        assert len(b) == len(a) - 6  # the same episode without its six pushed steps
        np.testing.assert_array_equal(b.actions, a.actions[6:])
        np.testing.assert_array_equal(b.proprio, a.proprio[6:])
        assert b.dones[-1] and b.rewards[-1] == 1.0
    with pytest.raises(SavlaError, match="drop_pushed needs steps > 0"):
        ActionNoise(std=0.5, drop_pushed=True)
