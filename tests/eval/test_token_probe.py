"""`savla probe`: ridge read-outs of camera pose and object positions from a policy's tokens."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from savla.errors import SavlaError
from savla.eval.token_probe import TARGETS, probe_r2, stage_tokens
from savla.models.checkpoint import save_policy
from tests.models.policy_helpers import fake_obs, tiny_fused_policy, tiny_policy

ROOT = Path(__file__).resolve().parents[2]


def test_probe_reads_a_linear_target_and_not_noise() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 50))
    linear = x @ rng.normal(size=50) + 0.05 * rng.normal(size=200)
    noise = rng.normal(size=200)  # independent of x
    const = np.full(200, 3.0)
    r2 = probe_r2(x, np.stack([linear, noise, const], axis=1))
    assert r2[0] > 0.95
    assert r2[1] < 0.1
    assert math.isnan(r2[2])  # a target that does not vary has no R^2
    with pytest.raises(SavlaError, match="at least 10 episodes"):
        probe_r2(x[:6], linear[:6, None])


def test_stages_of_a_fused_and_a_plain_policy(tmp_path: Path) -> None:
    policy = tiny_fused_policy(tmp_path, 0.0)
    batch = policy.preprocess(fake_obs(3))
    closed = stage_tokens(policy, batch)
    assert set(closed) == {"visual", "fused", "spatial", "prefix"}
    assert all(t.shape[0] == 3 and t.ndim == 2 for t in closed.values())
    grid, glob = policy.spatial_tokens(batch["images"])
    assert closed["spatial"].shape[1] == grid[0].numel() + glob[0].numel()
    with torch.no_grad():
        policy.fusion.gate.fill_(0.5)
    opened = stage_tokens(policy, batch)
    torch.testing.assert_close(opened["visual"], closed["visual"])  # the input to fusion does not move
    assert not torch.allclose(opened["fused"], closed["fused"])  # an open gate lets the spatial tokens in
    plain = stage_tokens(tiny_policy(), batch)
    assert set(plain) == {"visual", "prefix"}


def test_cli_prints_r2_per_stage_and_target(tmp_path: Path) -> None:
    save_policy(tiny_fused_policy(tmp_path, 0.3), tmp_path / "ckpt")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
           "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")])}
    out = tmp_path / "probe.json"
    proc = subprocess.run([sys.executable, "-m", "savla.cli.main", "probe", "--checkpoint", str(tmp_path / "ckpt"),
                           "--tasks", "left-cube-plate", "--perturb", "camera:1-5", "--samples", "3", "--folds", "3",
                           "--out", str(out)], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result == json.loads(out.read_text())
    assert result["episodes"] == 15 and result["fusion"] is True
    assert set(result["r2"]) == {"visual", "fused", "spatial", "prefix"}
    for row in result["r2"].values():
        assert set(row) == set(TARGETS)
        assert all(v is None or v <= 1.0 for v in row.values())
    assert result["target_std"]["camera_azimuth_deg"] > 1.0  # camera:1-5 moves the camera
    assert "stage" in proc.stderr  # the table
