"""The policy kind: checkpoints record it, loading picks the class from it strictly, and the
commands say how to install pi0.5 where lerobot is missing (this venv)."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from savla.config import resolve, to_dict
from savla.data.episode import Episode
from savla.data.hdf5 import write_demos
from savla.errors import SavlaError
from savla.models.checkpoint import PI05_FORMAT, build_policy, load_policy, read_env_config, save_policy
from savla.models.normalize import identity_stats
from savla.models.pi05.config import Pi05Config
from savla.models.policy import FlowMatchingPolicy, PolicyConfig
from savla.train.sft import SFTConfig

ROOT = Path(__file__).resolve().parents[2]
NO_LEROBOT = pytest.mark.skipif(importlib.util.find_spec("lerobot") is not None, reason="lerobot is installed in this venv")
TINY = PolicyConfig(vision="vit", vit_width=32, vit_depth=1, width=32, heads=2, prefix_depth=1, expert_depth=1,
                    max_lang_tokens=8, fusion_heads=2)


def _savla(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.run([sys.executable, "-m", "savla.cli.main", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=180)


def _one_line_error(r: subprocess.CompletedProcess) -> str:
    assert r.returncode == 2, r.stderr[-2000:]
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("savla: error:"), r.stderr[-2000:]
    return lines[0]


@pytest.fixture
def pi05_folder(tmp_path: Path) -> Path:
    """A pi0.5 checkpoint folder as `savla train sft policy_kind=pi05` writes it (its config and stats)."""
    folder = tmp_path / "pi05"
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({"format": PI05_FORMAT, "pi05": to_dict(Pi05Config())}))
    identity_stats(7, 7).save(folder / "norm_stats.json")
    return folder


def test_small_policy_widths_are_its_width() -> None:
    policy = build_policy(TINY)
    assert type(policy) is FlowMatchingPolicy and policy.kind == "small"
    assert policy.pooled_width == policy.feature_width == 32
    assert policy.encode_prefix(policy.preprocess(_obs())).pooled.shape == (1, policy.pooled_width)


def test_checkpoint_records_the_kind_and_loads_it_back(tmp_path: Path) -> None:
    save_policy(build_policy(TINY), tmp_path / "small")
    assert json.loads((tmp_path / "small" / "config.json").read_text())["format"] == "savla-policy-v1"
    assert type(load_policy(tmp_path / "small")) is FlowMatchingPolicy


def test_unknown_format_is_a_one_line_error_naming_the_known_ones(tmp_path: Path) -> None:
    save_policy(build_policy(TINY), tmp_path / "ckpt")
    meta = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    meta["format"] = "savla-pi07-v1"
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps(meta))
    for read in (load_policy, read_env_config):
        with pytest.raises(SavlaError, match="savla-pi07-v1") as err:
            read(tmp_path / "ckpt")
        assert "savla-policy-v1 (small)" in str(err.value) and f"{PI05_FORMAT} (pi05)" in str(err.value)
        assert "\n" not in str(err.value)


def test_env_of_a_pi05_checkpoint_is_read_without_lerobot(pi05_folder: Path) -> None:
    assert read_env_config(pi05_folder).image_size == Pi05Config().image_size


def test_sft_config_switches_the_policy_kind() -> None:
    cfg = resolve(SFTConfig, None, ["policy_kind=pi05", "pi05.image_size=48", "pi05.horizon=6", "pi05.n_exec=3"])
    assert isinstance(cfg.model(), Pi05Config) and cfg.model().image_size == 48
    small = resolve(SFTConfig)
    assert small.model() is small.policy
    with pytest.raises(SavlaError, match="policy_kind"):
        resolve(SFTConfig, None, ["policy_kind=pi07"])
    with pytest.raises(SavlaError, match="pi05.weights"):
        resolve(SFTConfig, None, ["policy_kind=pi05", "init_checkpoint=runs/sft/x"])


@NO_LEROBOT
def test_loading_a_pi05_checkpoint_without_lerobot_says_how_to_install(pi05_folder: Path) -> None:
    with pytest.raises(SavlaError, match="make pi05") as err:
        load_policy(pi05_folder)
    assert "install_pi05.sh" in str(err.value) and "\n" not in str(err.value)


@NO_LEROBOT
def test_commands_on_pi05_without_lerobot_fail_in_one_line(pi05_folder: Path, tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    demos = write_demos(tmp_path / "demos.hdf5", [Episode(
        agentview=rng.integers(0, 256, (6, 32, 32, 3), dtype=np.uint8), wrist=rng.integers(0, 256, (6, 32, 32, 3), dtype=np.uint8),
        proprio=rng.standard_normal((6, 7)).astype(np.float32), actions=np.zeros((6, 7), np.float32),
        rewards=np.zeros(6, np.float32), dones=np.arange(6) == 5, task="left-cube-plate", instruction="pick up the left red cube")])
    runs = {
        "sft": ("train", "sft", "--config", "configs/sft/quick.yaml", "--data", str(demos), "--out", str(tmp_path / "sft"),
                "policy_kind=pi05", "pi05.image_size=32", "steps=2", "feature_cache_dir=null"),
        "rl": ("train", "rl", "--config", "configs/rl/smoke.yaml", "--init", str(pi05_folder), "--out", str(tmp_path / "rl")),
        "eval": ("eval", "--checkpoint", str(pi05_folder), "--perturb", "none", "--out", str(tmp_path / "eval")),
    }
    for name, args in runs.items():
        line = _one_line_error(_savla(*args))
        assert "make pi05" in line and "install_pi05.sh" in line, (name, line)
        assert not (tmp_path / name).exists(), name  # nothing written before the error


def _obs() -> dict:
    rng = np.random.default_rng(0)
    obs = {v: rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for v in ("agentview", "wrist")}
    return {**obs, "proprio": np.zeros(7, np.float32), "instruction": "pick up the left red cube"}
