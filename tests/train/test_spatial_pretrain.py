"""Spatial pretraining: held-out split, baseline, resume, a tiny real run that lowers the loss, CLI."""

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

from savla import config as config_lib
from savla.cli.train_spatial_cmd import SUMMARY_KEYS
from savla.errors import SavlaError
from savla.models.spatial import SpatialPredictions
from savla.models.spatial import load_spatial_encoder
from savla.train.spatial import (
    SpatialDataConfig,
    SpatialDataset,
    SpatialPretrainConfig,
    cache_path,
    draw_camera,
    evaluate,
    evaluate_run,
    fit_baselines,
    is_heldout_azimuth,
    load_or_generate,
    make_batch,
    mean_depth_map,
    pretrain,
)
from savla.utils.atomic import atomic_write_bytes
from savla.utils.run_dir import read_metrics

ROOT = Path(__file__).resolve().parents[2]
TINY = [
    "encoder.dim=32",
    "encoder.depth=2",
    "encoder.heads=2",
    "encoder.num_registers=2",
    "heads.head_dim=16",
    "heads.hook_blocks=2",
    "batch_size=4",
    "eval_batch_size=8",
    "warmup_steps=3",
    "log_every=2",
    "eval_every=0",
    "ckpt_every=5",
    "tensorboard=false",
]


def _cfg(tmp_path: Path, *extra: str) -> SpatialPretrainConfig:
    return config_lib.resolve(SpatialPretrainConfig, None, [*TINY, f"data.cache_dir={tmp_path / 'cache'}", *extra])


def _synthetic(n: int, seed: int) -> SpatialDataset:
    """Geometrically consistent renders of fronto-parallel planes (depth shows in the image)."""
    rng = np.random.default_rng(seed)
    k = np.array([[60.0, 0, 32], [0, 60.0, 32], [0, 0, 1]], np.float32)
    t = np.tile(np.eye(4, dtype=np.float32), (n, 2, 1, 1))
    t[:, 1, :3, 3] = rng.normal(size=(n, 3)) * 0.1
    depth = np.broadcast_to(rng.uniform(0.5, 2.0, size=(n, 2, 1, 1)), (n, 2, 64, 64)).astype(np.float32)
    images = (np.repeat(depth[..., None] / 2.0, 3, axis=-1) * 255).astype(np.uint8)
    return SpatialDataset(
        images=images, depth=depth, K=np.tile(k, (n, 2, 1, 1)), T=t,
        camera=np.zeros((n, 6), np.float32), task=np.zeros(n, np.int16), tasks=["synthetic"],
    )


def _write_cache(cfg: SpatialPretrainConfig) -> None:
    for i, split in enumerate(("train", "val", "test")):
        n = getattr(cfg.data, f"{split}_samples")
        atomic_write_bytes(cache_path(cfg.data, split), _synthetic(n, i).to_bytes())


def test_heldout_azimuth_bands_are_disjoint():
    cfg = SpatialDataConfig()
    rng = np.random.default_rng(0)
    train = [draw_camera(rng, cfg, heldout=False)["azimuth"] for _ in range(300)]
    test = [draw_camera(rng, cfg, heldout=True)["azimuth"] for _ in range(300)]
    assert not any(is_heldout_azimuth(a, cfg) for a in train)
    assert all(is_heldout_azimuth(a, cfg) for a in test)
    assert max(abs(a) for a in train) > 75.0  # beyond the strongest camera perturbation
    # every held-out band is a whole band: no training azimuth inside any test band
    bands = {int((a + cfg.azimuth_deg) // cfg.heldout_band_deg) for a in test}
    assert bands and all(int((a + cfg.azimuth_deg) // cfg.heldout_band_deg) not in bands for a in train)


def test_cache_path_depends_on_split_and_renders_only():
    a, b = SpatialDataConfig(), SpatialDataConfig(cache_dir="elsewhere", test_samples=7)
    assert cache_path(a, "train").name == cache_path(b, "train").name
    assert cache_path(a, "val").name == cache_path(b, "val").name
    assert cache_path(a, "test").name != cache_path(b, "test").name
    assert len({cache_path(a, s) for s in ("train", "val", "test")}) == 3
    assert cache_path(a, "train").name != cache_path(SpatialDataConfig(azimuth_deg=60), "train").name


def test_mean_depth_baseline_ignores_invalid_pixels():
    data = _synthetic(3, 0)
    data.depth[0, 0, 0, 0] = np.inf
    data.depth[1, 0, 0, 0] = 50.0  # beyond max_depth
    base = mean_depth_map(data, max_depth=10.0)
    assert base.shape == (2, 64, 64)
    assert np.isclose(base[0, 0, 0], data.depth[2, 0, 0, 0])
    assert np.isclose(base[1, 5, 5], data.depth[:, 1, 5, 5].mean())


def test_pose_baseline_is_the_mean_pose():
    data = _synthetic(6, 0)  # view 2 = view 1 shifted, same orientation
    base = fit_baselines(data, max_depth=10.0)
    assert torch.allclose(base.rel_rot, torch.eye(3), atol=1e-6)
    assert torch.allclose(base.rel_trans, torch.from_numpy(data.T[:, 1, :3, 3].mean(0)), atol=1e-6)


class _Oracle(torch.nn.Module):
    """Predicts the truth (or the mean-pose baseline's pose) of whichever sample of ``data`` it is shown."""

    def __init__(self, data: SpatialDataset, rel_rot: torch.Tensor | None = None) -> None:
        super().__init__()
        self.data, self.rel_rot = data, rel_rot
        self.anchor = torch.nn.Parameter(torch.zeros(1))  # evaluate() reads the device from a parameter

    def forward(self, images: torch.Tensor) -> SpatialPredictions:
        shown = (images * 255).round().to(torch.uint8).permute(0, 1, 3, 4, 2).numpy()  # (B, V, H, W, 3)
        idx = np.array([int(np.flatnonzero((self.data.images == im).all(axis=(1, 2, 3, 4)))[0]) for im in shown])
        _, tgt = make_batch(self.data, idx, max_depth=10.0)
        rel_rot = tgt.rel_rot.clone()
        if self.rel_rot is not None:
            rel_rot[:, 1:] = self.rel_rot
        return SpatialPredictions(torch.log(tgt.depth), tgt.points, rel_rot, tgt.rel_trans)


def _distinct_synthetic(n: int, seed: int) -> SpatialDataset:
    """:func:`_synthetic` with view 2 also turned about a random axis and every image unique."""
    data = _synthetic(n, seed)
    rng = np.random.default_rng(seed + 100)
    for i in range(n):
        axis = rng.normal(size=3)
        r = torch.linalg.matrix_exp(torch.tensor(np.cross(np.eye(3), axis / np.linalg.norm(axis) * rng.uniform(0.2, 1.5))))
        data.T[i, 1, :3, :3] = r.numpy()
        data.images[i, :, 0, 0, 0] = i  # tells the samples apart
    return data


def test_evaluation_of_a_perfect_model_is_zero_and_of_the_baseline_pose_is_the_baseline():
    train, test = _distinct_synthetic(12, 0), _distinct_synthetic(10, 1)
    cfg = config_lib.resolve(SpatialPretrainConfig, None, [*TINY, "eval_batch_size=4"])
    base = fit_baselines(train, max_depth=10.0)
    out = evaluate(_Oracle(test), test, base, cfg)
    assert out["abs_rel"] < 1e-6 and out["trans_err_m"] < 1e-5
    assert out["rot_err_median_deg"] < 0.2 and out["rot_err_p95_deg"] < 0.2  # acos is clamped just below 1
    assert out["pointmap_err_m"] < 1e-6 and out["pointmap_depth_pose_err_m"] < 1e-4
    assert out["rot_err_median_deg_baseline"] > 10 and out["pointmap_err_m_baseline"] > 0.01
    assert out["rot_err_p95_deg_baseline"] >= out["rot_err_median_deg_baseline"]
    as_base = evaluate(_Oracle(test, rel_rot=base.rel_rot), test, base, cfg)
    for key in ("rot_err_deg", "rot_err_median_deg", "rot_err_p95_deg"):
        assert as_base[key] == pytest.approx(as_base[f"{key}_baseline"], abs=1e-3)
    assert as_base["pointmap_depth_pose_err_m"] > 0.01  # a wrong pose misplaces view 2's points


def test_config_validation():
    with pytest.raises(SavlaError, match="image_size"):
        config_lib.resolve(SpatialPretrainConfig, None, ["data.image_size=32"])
    with pytest.raises(SavlaError, match="unknown config key"):
        config_lib.resolve(SpatialPretrainConfig, None, ["stepz=3"])
    for preset in ("quick", "default"):
        config_lib.resolve(SpatialPretrainConfig, ROOT / "configs" / "spatial" / f"{preset}.yaml")


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_resume_is_exact(tmp_path, precision):
    cfg = _cfg(tmp_path, "steps=8", "data.train_samples=8", "data.val_samples=4", "data.test_samples=4", f"precision={precision}")
    _write_cache(cfg)
    torch.manual_seed(123)
    full = pretrain(cfg, tmp_path / "full", progress=False)
    assert pretrain(cfg, tmp_path / "cut", progress=False, stop_after=3) == {"step": 3}
    with pytest.raises(SavlaError, match="--resume"):
        pretrain(cfg, tmp_path / "cut", progress=False)
    resumed = pretrain(cfg, tmp_path / "cut", progress=False, resume=True)
    assert resumed["abs_rel"] == full["abs_rel"]
    a, b = load_spatial_encoder(full["checkpoint"]), load_spatial_encoder(resumed["checkpoint"])
    for (k, p), (_, q) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(p, q), k
    strip = lambda rows: [{k: v for k, v in r.items() if k != "sec_per_step"} for r in rows]  # noqa: E731
    assert strip(read_metrics(tmp_path / "full")) == strip(read_metrics(tmp_path / "cut"))


def test_bf16_steps_train_float32_weights_close_to_fp32(tmp_path):
    """bf16 autocasts the step's matmuls (another loss curve) and keeps the weights float32."""
    runs = {}
    for precision in ("fp32", "bf16"):
        cfg = _cfg(tmp_path, "steps=4", "data.train_samples=8", "data.val_samples=4", "data.test_samples=4", f"precision={precision}")
        _write_cache(cfg)
        torch.manual_seed(0)
        pretrain(cfg, tmp_path / precision, progress=False)
        runs[precision] = [r["loss"] for r in read_metrics(tmp_path / precision) if "loss" in r]
        weights = load_spatial_encoder(tmp_path / precision / "checkpoint").state_dict().values()
        assert all(w.dtype == torch.float32 for w in weights if w.is_floating_point())
    assert runs["fp32"] != runs["bf16"] and all(np.isfinite(runs["bf16"]))
    assert runs["bf16"][-1] == pytest.approx(runs["fp32"][-1], rel=0.1)
    with pytest.raises(SavlaError, match="precision"):
        config_lib.resolve(SpatialPretrainConfig, None, ["precision=fp16"])


def test_thread_count_holds_for_the_run_only(tmp_path):
    """A later stage of the same process (the quickstart's SFT) keeps its own thread count."""
    cfg = _cfg(tmp_path, "steps=2", "num_threads=1", "data.train_samples=8", "data.val_samples=4", "data.test_samples=4")
    _write_cache(cfg)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        pretrain(cfg, tmp_path / "run", progress=False)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_tiny_real_run_lowers_loss(tmp_path):
    """Render a handful of real scenes, train a tiny model on them: the loss must go down."""
    cfg = _cfg(tmp_path, "steps=40", "lr=0.003", "data.train_samples=8", "data.val_samples=4", "data.test_samples=4",
               "data.max_random_steps=3",
               "data.tasks=[left-cube-plate, tray-cube-plate]")
    data = load_or_generate(cfg.data, progress=False)
    train = data["train"]
    assert train.images.shape == (8, 2, 64, 64, 3) and train.images.dtype == np.uint8
    assert np.isfinite(train.depth).all() and (train.depth > 0).all()
    assert len(set(np.round(train.camera[:, 0], 3))) == 8  # a new camera pose per sample
    # agentview poses differ across samples, the wrist camera is not the agentview camera
    assert not np.allclose(train.T[0, 0], train.T[1, 0])
    assert not np.allclose(train.T[:, 0], train.T[:, 1])
    assert not any(is_heldout_azimuth(a, cfg.data) for a in data["val"].camera[:, 0])
    assert all(is_heldout_azimuth(a, cfg.data) for a in data["test"].camera[:, 0])
    assert not np.array_equal(data["val"].images, train.images[:4])  # new scenes, not a copy of train
    result = pretrain(cfg, tmp_path / "run", progress=False)
    rows = [r for r in read_metrics(tmp_path / "run") if "loss" in r]
    first = np.mean([r["loss"] for r in rows[:3]])
    last = np.mean([r["loss"] for r in rows[-3:]])
    assert last < 0.8 * first, (first, last)
    assert set(result) >= {"abs_rel", "abs_rel_baseline", "ratio", "checkpoint"}
    enc = load_spatial_encoder(result["checkpoint"])
    assert enc.out_dim == 32 and not any(p.requires_grad for p in enc.parameters())


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "savla.cli.main", "train", "spatial", *args],
                          cwd=cwd, env=env, capture_output=True, text=True, timeout=120)


def test_cli_prints_result_json_last(tmp_path):
    cfg = _cfg(tmp_path, "steps=4", "data.train_samples=8", "data.val_samples=4", "data.test_samples=4")
    _write_cache(cfg)
    overrides = [*TINY, f"data.cache_dir={tmp_path / 'cache'}", "steps=4", "data.train_samples=8", "data.val_samples=4", "data.test_samples=4"]
    proc = _cli("--config", str(ROOT / "configs/spatial/quick.yaml"), "--out", str(tmp_path / "run"), "--no-progress", *overrides, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    last = json.loads(proc.stdout.strip().splitlines()[-1])
    assert set(last) == set(SUMMARY_KEYS)
    assert {"rot_err_median_deg", "rot_err_p95_deg", "trans_err_m", "pointmap_err_m"} <= set(last)
    for key in ("abs_rel", "rot_err_median_deg", "rot_err_p95_deg", "trans_err_m", "pointmap_err_m"):
        assert f"{key}_baseline" in last and math.isfinite(last[key]) and last[f"{key}_baseline"] > 0
    assert Path(last["checkpoint"], "model.safetensors").is_file()
    quick = config_lib.resolve(SpatialPretrainConfig, ROOT / "configs/spatial/quick.yaml", overrides)
    again = evaluate_run(quick, tmp_path / "run", progress=False)  # what --eval-only runs
    assert {k: again[k] for k in last} == last  # deterministic re-evaluation
    bad = _cli("--config", str(tmp_path / "nope.yaml"), cwd=tmp_path)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1


def _invalid_here_and_there(data: SpatialDataset) -> SpatialDataset:
    """Some pixels without depth, unevenly over the samples, so the shards' valid counts differ."""
    data.depth[0, 0, :20] = np.inf
    data.depth[3, 1, 10:40, 5:] = 0.0
    return data


@pytest.mark.parametrize("precision", ["fp64", "bf16"])
def test_sharded_step_gives_the_whole_batchs_loss_parts_and_gradient(precision):
    """In float64 the split step is the whole batch's to 1e-9 (so any fp32 difference is rounding);
    under bf16 autocast each shard rounds its own matmuls."""
    import dataclasses

    from savla.models.spatial import SpatialPretrainModel, spatial_losses
    from savla.train.sharded import ShardPool
    from savla.train.spatial import sharded_gradients
    from savla.utils.device import precision_autocast

    cfg = config_lib.resolve(SpatialPretrainConfig, None, [*TINY, "batch_size=6"])
    data = _invalid_here_and_there(_distinct_synthetic(6, 0))
    images, tgt = make_batch(data, np.arange(6), cfg.data.max_depth)
    torch.manual_seed(0)
    model = SpatialPretrainModel(cfg.encoder, cfg.heads).train()
    if precision == "fp64":
        model, images = model.double(), images.double()
        tgt = dataclasses.replace(tgt, **{f.name: getattr(tgt, f.name).double() for f in dataclasses.fields(tgt)
                                          if getattr(tgt, f.name).is_floating_point()})
        precision = "fp32"  # no autocast
        tol, atol = 1e-9, 1e-12
    else:
        tol, atol = 2e-2, 1e-3
    params = list(model.parameters())
    with precision_autocast(precision, torch.device("cpu")):
        whole, whole_parts = spatial_losses(model(images), tgt, w_points=cfg.w_points, w_pose=cfg.w_pose, w_world=cfg.w_world)
    expected = torch.autograd.grad(whole, params, allow_unused=True)
    for threads in (2, 4):
        pool = ShardPool(params, threads)
        try:
            loss, parts = sharded_gradients(pool, model, images, tgt, cfg, precision)
        finally:
            pool.close()
        assert float(loss) == pytest.approx(float(whole.detach()), rel=tol)
        assert parts.keys() == whole_parts.keys()
        for k in parts:
            assert parts[k] == pytest.approx(whole_parts[k], rel=tol, abs=atol), k
        assert all((p.grad is None) == (e is None) for p, e in zip(params, expected))
        got = torch.cat([p.grad.flatten() for p in params if p.grad is not None])
        want = torch.cat([e.flatten() for e in expected if e is not None])
        if precision == "fp32":  # float64 here: element by element
            torch.testing.assert_close(got, want, rtol=tol, atol=atol)
        else:  # bf16: a few elements differ by a rounding step, the gradient as a whole does not
            assert float((got - want).norm() / want.norm()) < 1e-2


def test_a_run_with_a_split_step_trains_like_the_plain_step(tmp_path):
    runs = {}
    for threads in (1, 2):
        cfg = _cfg(tmp_path, "steps=4", f"step_threads={threads}", "data.train_samples=8", "data.val_samples=4",
                   "data.test_samples=4", "precision=fp32")
        _write_cache(cfg)
        torch.manual_seed(0)
        pretrain(cfg, tmp_path / f"t{threads}", progress=False)
        runs[threads] = [r["loss"] for r in read_metrics(tmp_path / f"t{threads}") if "loss" in r]
    assert len(runs[1]) == len(runs[2]) >= 2
    np.testing.assert_allclose(runs[2], runs[1], rtol=1e-4)
    with pytest.raises(SavlaError, match="step_threads"):
        config_lib.resolve(SpatialPretrainConfig, None, ["step_threads=0"])
