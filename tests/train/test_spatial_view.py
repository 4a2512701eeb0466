"""`savla plot spatial`: a pretraining checkpoint's depth, point map and camera poses on one observation."""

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

from savla.train.spatial_view import SpatialView, plot_spatial_view, predict_view
from savla.models.spatial import SpatialEncoderConfig, SpatialHeadsConfig, SpatialPretrainModel, save_spatial
from savla.train.spatial import SpatialDataset

ROOT = Path(__file__).resolve().parents[2]


def _model() -> SpatialPretrainModel:
    torch.manual_seed(0)
    enc = SpatialEncoderConfig(dim=32, depth=2, heads=2, num_registers=2)
    return SpatialPretrainModel(enc, SpatialHeadsConfig(head_dim=16, hook_blocks=2, pose_head="world")).eval()


def _one_sample() -> SpatialDataset:
    rng = np.random.default_rng(0)
    t = np.tile(np.eye(4, dtype=np.float32), (1, 2, 1, 1))
    t[0, 1, :3, 3] = [0.1, -0.2, 0.3]
    k = np.array([[60.0, 0, 32], [0, 60.0, 32], [0, 0, 1]], np.float32)
    return SpatialDataset(
        images=rng.integers(0, 255, size=(1, 2, 64, 64, 3), dtype=np.uint8),
        depth=rng.uniform(0.3, 2.0, size=(1, 2, 64, 64)).astype(np.float32), K=np.tile(k, (1, 2, 1, 1)), T=t,
        camera=np.zeros((1, 6), np.float32), task=np.zeros(1, np.int16), tasks=["synthetic"],
    )


def _truth_as_prediction(view: SpatialView) -> SpatialView:
    return SpatialView(view.images, view.depth, view.depth.copy(), view.valid, view.points, view.points.copy(), view.pose, view.pose.copy())


def test_summary_reads_zero_on_the_truth_and_the_angle_of_a_turned_camera(tmp_path):
    view = predict_view(_model(), _one_sample())
    assert view.depth_pred.shape == view.depth.shape == (2, 64, 64) and view.points_pred.shape == (2, 64, 64, 3)
    assert np.allclose(view.pose[1, :3, 3], [0.1, -0.2, 0.3], atol=1e-6)
    perfect = _truth_as_prediction(view)
    s = perfect.summary()
    assert s["abs_rel"] == 0.0 and s["pointmap_err_m"] == 0.0 and s["trans_err_m"] == 0.0 and s["rot_err_deg"] < 0.2
    c, si = math.cos(math.radians(30)), math.sin(math.radians(30))
    perfect.pose_pred[1, :3, :3] = perfect.pose[1, :3, :3] @ np.array([[c, 0, si], [0, 1, 0], [-si, 0, c]])
    assert perfect.summary()["rot_err_deg"] == pytest.approx(30.0, abs=0.01)
    out = plot_spatial_view(view, tmp_path / "fig" / "spatial.png", "synthetic")
    assert out.is_file() and out.stat().st_size > 10_000


def _cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
           "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "savla.cli.main", "plot", "spatial", *args],
                          env=env, capture_output=True, text=True, timeout=300)


def test_cli_draws_a_real_observation_and_prints_its_errors(tmp_path):
    save_spatial(_model(), tmp_path / "ckpt")
    out = tmp_path / "spatial.png"
    proc = _cli("--checkpoint", str(tmp_path / "ckpt"), "--task", "left-cube-plate", "--azimuth", "45", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["task"] == "left-cube-plate" and result["azimuth"] == 45.0 and out.is_file()
    assert all(math.isfinite(result[k]) and result[k] >= 0 for k in ("abs_rel", "pointmap_err_m", "rot_err_deg", "trans_err_m"))
    save_spatial(_model().encoder, tmp_path / "encoder_only")  # a policy's encoder folder has no heads to plot
    bad = _cli("--checkpoint", str(tmp_path / "encoder_only"), "--out", str(tmp_path / "x.png"))
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "heads" in bad.stderr
