"""`savla plot fusion`: the attention and gate of a fused policy on one observation, drawn and summarised."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from savla.errors import SavlaError
from savla.eval.fusion_view import explain_fusion
from savla.models.checkpoint import save_policy
from tests.models.policy_helpers import fake_obs, tiny_fused_policy, tiny_policy

ROOT = Path(__file__).resolve().parents[2]


def test_a_closed_gate_contributes_nothing_and_an_open_one_does(tmp_path: Path) -> None:
    policy = tiny_fused_policy(tmp_path, 0.0)
    closed = explain_fusion(policy, fake_obs(1))
    v = len(policy.cfg.views)
    assert closed.attention.shape[0] == closed.attention.shape[2] == v
    np.testing.assert_allclose(closed.attention.sum(axis=(2, 3)), 1.0, atol=1e-5)  # each query's weights sum to 1
    assert np.all(closed.contribution == 0.0) and closed.summary()["gate_abs_max"] == 0.0
    with torch.no_grad():
        policy.fusion.gate.fill_(0.5)
    opened = explain_fusion(policy, fake_obs(1))
    assert np.all(opened.contribution > 0.0)
    assert opened.summary()["gate_abs_mean"] == pytest.approx(np.tanh(0.5), rel=1e-6)


def test_a_plain_policy_is_a_one_line_error() -> None:
    with pytest.raises(SavlaError, match="fusion off"):
        explain_fusion(tiny_policy(), fake_obs(1))


def test_cli_draws_the_figure_and_prints_the_summary(tmp_path: Path) -> None:
    save_policy(tiny_fused_policy(tmp_path, 0.3), tmp_path / "ckpt")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
           "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")])}
    out = tmp_path / "fusion.png"
    proc = subprocess.run([sys.executable, "-m", "savla.cli.main", "plot", "fusion", "--checkpoint", str(tmp_path / "ckpt"),
                           "--task", "left-cube-plate", "--perturb", "camera:4", "--out", str(out)],
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out.stat().st_size > 10_000 and summary["perturb"] == "camera:4"
    assert summary["gate_abs_mean"] == pytest.approx(np.tanh(0.3), rel=1e-5)
    assert 0.0 < summary["attention_entropy"] <= 1.0
