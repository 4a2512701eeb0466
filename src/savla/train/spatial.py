"""Pretrain the spatial encoder from simulator ground truth (``savla train spatial``).

VGGT learns 3D from the diversity of the world; we get that diversity by rendering tabletop scenes
of every task from many random agentview poses (over the whole camera-perturbation range and
beyond) after a few random robot actions (so the wrist view moves too), and supervise depth, a
point map in the first view's frame and the relative camera pose with the simulator's exact
geometry. The test split uses other scenes (seeds, layout samples) *and* camera azimuths in bands
the training set never sees, so the final depth AbsRel measures generalisation to new views; the
val split uses other scenes with training-band poses, to tell scene from viewpoint generalisation.

Sections: config -> data (render once, cache) -> targets -> evaluation -> train loop.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from savla.config import check_choice, check_choices, to_dict
from savla.envs import SUITES, list_tasks, make_env
from savla.errors import SavlaError
from savla.models.spatial import (
    SpatialEncoderConfig,
    SpatialHeadsConfig,
    SpatialPretrainModel,
    SpatialTargets,
    load_spatial_pretrain_model,
    spatial_losses,
    write_spatial,
)
from savla.models.spatial.geometry import (
    pointmap_in_first_view,
    relative_pose,
    rotation_angle,
    transform_points,
    unproject,
)
from savla.models.spatial.losses import loss_norm
from savla.train.schedule import lr_at
from savla.train.sharded import ShardPool, row_shards
from savla.utils.atomic import atomic_dir, atomic_write_bytes, atomic_write_text
from savla.utils.cache_dir import cache_location
from savla.utils.code_version import code_version
from savla.utils.device import check_device, precision_autocast, resolve_device, resolve_precision, to_device
from savla.utils.run_dir import MetricsLogger, prepare_run_dir
from savla.utils.threads import torch_threads

log = logging.getLogger(__name__)

VIEW_KEYS = ("agentview", "wrist")
# val: new scenes, seen poses; test: new scenes, held-out poses. The position of a split names its
# scene seeds and random stream, so new splits go at the end.
SPLITS = ("train", "test", "val")
CAMERA_FIELDS = ("azimuth", "elevation", "distance_scale", "roll", "pitch", "yaw")  # env reset option keys


# ==================================================================================== config


@dataclass
class SpatialDataConfig:
    """How the pretraining renders are drawn."""

    tasks: list[str] = field(default_factory=list)
    """Tasks to render; empty = every task of ``suite``."""
    suite: str = "tabletop"
    """Env suite passed to ``savla.envs.make_env``."""
    image_size: int = 64
    """Rendered image side (must equal ``encoder.image_size``)."""
    train_samples: int = 2000
    """Number of training renders (each a fresh scene and camera pose)."""
    test_samples: int = 200
    """Number of test renders (other scenes, held-out azimuth bands)."""
    val_samples: int = 200
    """Number of val renders (other scenes, azimuths from the training bands)."""
    azimuth_deg: float = 90.0
    """Azimuth offsets are drawn in [-azimuth_deg, azimuth_deg] (perturbation level 5 reaches 75)."""
    elevation_deg: float = 25.0
    """Elevation offsets are drawn in [-elevation_deg, elevation_deg] (level 5 reaches 20)."""
    distance_scale: tuple[float, float] = (0.8, 2.2)
    """Range of the camera distance multiplier (levels reach 1.0-2.0)."""
    roll_deg: float = 10.0
    """Roll about the optical axis is drawn in [-roll_deg, roll_deg] (levels reach 5)."""
    heldout_band_deg: float = 15.0
    """Azimuth is cut into bands of this width; every ``heldout_every``-th band is test-only."""
    heldout_every: int = 4
    """Period of the held-out azimuth bands (4 -> a quarter of all azimuths are never trained on)."""
    look_jitter_deg: float = 6.0
    """Pitch and yaw jitter of the look direction in [-look_jitter_deg, look_jitter_deg] (levels reach 5)."""
    layout_prob: float = 0.4
    """Probability that a scene uses a random ``layout:L`` perturbation (L uniform in 1..5)."""
    robot_init_prob: float = 0.3
    """Probability of a random ``robot_init:L`` start instead (moves the wrist view further)."""
    max_random_steps: int = 12
    """Random robot actions (uniform in [-1, 1]) before the snapshot: 0..this many."""
    random_rot_scale: float = 0.25
    """Scale of the rotation part of the random actions: full-scale random rotations soon point
    the wrist camera at the sky, a view the policy never has."""
    max_depth: float = 10.0
    """Depth beyond this (metres) is treated as invalid (far plane / empty background)."""
    seed: int = 0
    """Seed of the data draw; train and test use disjoint seed ranges."""
    cache_dir: str = field(default_factory=lambda: cache_location("spatial", "runs/spatial/cache"))
    """Folder of the generated-data cache (one .npz per data config; ``$SAVLA_CACHE_DIR/spatial`` when set)."""

    def __post_init__(self) -> None:
        if self.image_size <= 0:
            raise ValueError("data.image_size must be > 0")
        if min(self.train_samples, self.test_samples, self.val_samples) < 1:
            raise ValueError("data.train_samples, data.val_samples and data.test_samples must be >= 1")
        if not 0 < self.azimuth_deg <= 180 or not 0 <= self.elevation_deg < 80 or not 0 <= self.roll_deg <= 180:
            raise ValueError("data.azimuth_deg must be in (0, 180], elevation_deg in [0, 80), roll_deg in [0, 180]")
        lo, hi = self.distance_scale
        if not 0 < lo <= hi:
            raise ValueError("data.distance_scale must be [lo, hi] with 0 < lo <= hi")
        if self.heldout_band_deg <= 0 or self.heldout_every < 2:
            raise ValueError("data.heldout_band_deg must be > 0 and data.heldout_every >= 2")
        if 2 * self.azimuth_deg < self.heldout_every * self.heldout_band_deg:
            raise ValueError("data.azimuth_deg range is too narrow to hold out any azimuth band")
        if not 0 <= self.look_jitter_deg <= 45:
            raise ValueError("data.look_jitter_deg must be in [0, 45]")
        if not (0 <= self.layout_prob and 0 <= self.robot_init_prob and self.layout_prob + self.robot_init_prob <= 1):
            raise ValueError("data.layout_prob and data.robot_init_prob must be >= 0 with a sum <= 1")
        if not 0 <= self.random_rot_scale <= 1:
            raise ValueError("data.random_rot_scale must be in [0, 1]")
        if self.max_random_steps < 0 or self.max_depth <= 0:
            raise ValueError("data.max_random_steps must be >= 0 and data.max_depth > 0")
        check_choice("data.suite", self.suite, SUITES)


@dataclass
class SpatialPretrainConfig:
    """Everything ``savla train spatial`` needs; saved as ``config.yaml`` in the run folder."""

    encoder: SpatialEncoderConfig = field(default_factory=SpatialEncoderConfig)
    """Architecture of the encoder (what the policy loads)."""
    heads: SpatialHeadsConfig = field(default_factory=SpatialHeadsConfig)
    """Pretraining heads (depth, point map, pose)."""
    data: SpatialDataConfig = field(default_factory=SpatialDataConfig)
    """Rendered pretraining data."""
    steps: int = 600
    """Optimiser steps."""
    batch_size: int = 16
    """Samples (each V=2 views) per step."""
    lr: float = 1e-3
    """Peak AdamW learning rate."""
    weight_decay: float = 0.05
    """AdamW weight decay (not applied to norms, biases, embeddings and special tokens)."""
    warmup_steps: int = 30
    """Linear warm-up before the cosine decay."""
    min_lr_ratio: float = 0.05
    """The cosine schedule ends at ``lr * min_lr_ratio``."""
    grad_clip: float = 1.0
    """Global gradient-norm clip."""
    w_points: float = 1.0
    """Weight of the point-map L1 (metres) in the loss."""
    w_pose: float = 1.0
    """Weight of the relative-pose loss."""
    w_world: float = 1.0
    """Weight of the world-pose loss of each camera (``heads.pose_head: world`` only)."""
    log_every: int = 10
    """Steps between metric lines."""
    eval_every: int = 200
    """Steps between held-out evaluations (0 = only at the end)."""
    ckpt_every: int = 100
    """Steps between resumable checkpoints."""
    eval_batch_size: int = 32
    """Batch size of evaluation."""
    num_threads: int = 1
    """torch CPU threads (0 = leave torch's default)."""
    step_threads: int = 1
    """CPU only: split each step's batch by rows over this many threads, each with a whole forward
    and backward at one intra-op thread (:mod:`savla.train.sharded`; the summed gradient is the
    whole batch's up to float rounding); 1 = the plain step at ``num_threads``."""
    device: str = "auto"
    """Where the model trains and is evaluated: auto (CUDA when available), cpu, cuda or cuda:N.
    Targets are computed on the CPU (float64 geometry) and copied over through pinned memory."""
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    """Arithmetic of the training forward pass: bf16 autocasts its matmuls (weights, gradients and
    optimiser stay float32); auto = bf16 on CPUs with bfloat16 units (AMX, AVX512-BF16) and on bf16
    GPUs, else fp32 (:func:`savla.utils.device.resolve_precision`). Evaluation runs in float32."""
    seed: int = 0
    """Seed of initialisation and batch sampling."""
    tensorboard: bool = True
    """Also write TensorBoard events."""

    def __post_init__(self) -> None:
        if self.encoder.image_size != self.data.image_size:
            raise ValueError(f"encoder.image_size ({self.encoder.image_size}) must equal data.image_size ({self.data.image_size})")
        if self.steps < 1 or self.batch_size < 1 or self.eval_batch_size < 1:
            raise ValueError("steps, batch_size and eval_batch_size must be >= 1")
        if self.lr <= 0 or self.weight_decay < 0 or not 0 <= self.min_lr_ratio <= 1:
            raise ValueError("lr must be > 0, weight_decay >= 0, min_lr_ratio in [0, 1]")
        if self.warmup_steps < 0 or self.grad_clip <= 0:
            raise ValueError("warmup_steps must be >= 0 and grad_clip > 0")
        if self.w_points < 0 or self.w_pose < 0 or self.w_world < 0:
            raise ValueError("w_points, w_pose and w_world must be >= 0")
        if self.log_every < 1 or self.eval_every < 0 or self.ckpt_every < 1:
            raise ValueError("log_every and ckpt_every must be >= 1, eval_every >= 0")
        if self.num_threads < 0:
            raise ValueError("num_threads must be >= 0")
        if self.step_threads < 1:
            raise ValueError("step_threads must be >= 1")
        check_choices(self)  # precision
        check_device(self.device)
        if self.encoder.max_views < len(VIEW_KEYS):
            raise ValueError(f"encoder.max_views must be >= {len(VIEW_KEYS)} (agentview + wrist)")


# ==================================================================================== data


@dataclass
class SpatialDataset:
    """Renders with their ground truth; V = 2 views in the order of ``VIEW_KEYS``."""

    images: np.ndarray  # (S, V, H, W, 3) uint8
    depth: np.ndarray  # (S, V, H, W) float32 metres
    K: np.ndarray  # (S, V, 3, 3) float32
    T: np.ndarray  # (S, V, 4, 4) float32 camera-to-world, OpenCV
    camera: np.ndarray  # (S, 6) float32 agentview offset, fields as in CAMERA_FIELDS
    task: np.ndarray  # (S,) int16 index into ``tasks``
    tasks: list[str]

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        arrays = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "tasks"}
        np.savez(buf, **arrays, tasks=np.array(self.tasks))
        return buf.getvalue()

    @classmethod
    def from_file(cls, path: Path) -> SpatialDataset:
        try:
            with np.load(path) as z:
                fields = {f.name: z[f.name] for f in dataclasses.fields(cls) if f.name != "tasks"}
                tasks = [str(t) for t in z["tasks"]]
        except (OSError, ValueError, KeyError) as exc:
            raise SavlaError(f"spatial data cache '{path}' is unreadable ({exc}); delete it to regenerate") from None
        return cls(**fields, tasks=tasks)


def _azimuth_band(azimuth: float, cfg: SpatialDataConfig) -> int:
    return math.floor((azimuth + cfg.azimuth_deg) / cfg.heldout_band_deg)


def is_heldout_azimuth(azimuth: float, cfg: SpatialDataConfig) -> bool:
    """Whether an azimuth offset lies in a test-only band."""
    return _azimuth_band(azimuth, cfg) % cfg.heldout_every == cfg.heldout_every - 1


def draw_camera(rng: np.random.Generator, cfg: SpatialDataConfig, heldout: bool) -> dict[str, float]:
    """A random agentview pose (the env's ``options["camera"]``), in or outside the held-out bands."""
    while True:
        azimuth = float(rng.uniform(-cfg.azimuth_deg, cfg.azimuth_deg))
        if is_heldout_azimuth(azimuth, cfg) == heldout:
            break
    return {
        "azimuth": azimuth,
        "elevation": float(rng.uniform(-cfg.elevation_deg, cfg.elevation_deg)),
        "distance_scale": float(rng.uniform(*cfg.distance_scale)),
        "roll": float(rng.uniform(-cfg.roll_deg, cfg.roll_deg)),
        "pitch": float(rng.uniform(-cfg.look_jitter_deg, cfg.look_jitter_deg)),
        "yaw": float(rng.uniform(-cfg.look_jitter_deg, cfg.look_jitter_deg)),
    }


class _EnvPool:
    """One env per task, built on first use (building an env is the slow part); the perturbation
    of each episode is chosen at reset."""

    def __init__(self, cfg: SpatialDataConfig) -> None:
        self.cfg = cfg
        self._envs: dict[str, Any] = {}

    def get(self, task: str) -> Any:
        if task not in self._envs:
            self._envs[task] = make_env(
                task, suite=self.cfg.suite, image_size=self.cfg.image_size, depth=True, camera_params=True
            )
        return self._envs[task]

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()


def draw_perturb(rng: np.random.Generator, cfg: SpatialDataConfig) -> str | None:
    """``layout:L``, ``robot_init:L`` or None for one scene."""
    u = rng.random()
    level = int(rng.integers(1, 6))
    if u < cfg.layout_prob:
        return f"layout:{level}"
    if u < cfg.layout_prob + cfg.robot_init_prob:
        return f"robot_init:{level}"
    return None


def resolve_tasks(cfg: SpatialDataConfig) -> list[str]:
    available = list_tasks(cfg.suite)
    tasks = list(cfg.tasks) or list(available)
    unknown = [t for t in tasks if t not in available]
    if unknown:
        raise SavlaError(f"unknown task '{unknown[0]}' in data.tasks; choose from {', '.join(available)}")
    return tasks


_RESET_TRIES = 4  # resets tried per sample when the env cannot place a perturbed layout


def _reset(env: Any, seed: int, options: dict[str, Any]) -> tuple[dict[str, Any], bool]:
    """Reset with scene seed (and perturbation sample) ``seed``; if the env finds no valid layout
    (it raises RuntimeError for some strong layout perturbations of crowded tasks), try the next
    seeds, then the unperturbed scene, so one hard combination cannot stop the data generation.
    Returns the observation and whether it fell back to the unperturbed scene."""
    for k in range(_RESET_TRIES):
        try:
            obs, _ = env.reset(seed=seed + k, options={**options, "sample": seed + k})
            return obs, False
        except RuntimeError as exc:
            log.debug("reset seed %d failed (%s); trying the next seed", seed + k, exc)
    obs, _ = env.reset(seed=seed, options={**options, "perturb": None, "sample": seed})
    return obs, True


def generate_dataset(cfg: SpatialDataConfig, split: str, n: int, progress: bool = True) -> SpatialDataset:
    """Render ``n`` samples of ``split`` (one of ``SPLITS``); deterministic in (cfg, split)."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split}")
    tasks = resolve_tasks(cfg)
    heldout = split == "test"
    index = SPLITS.index(split)
    rng = np.random.default_rng([cfg.seed, index])
    # disjoint scene seeds (and perturbation samples) per split, so val and test scenes are new
    seed_base = (len(SPLITS) * cfg.seed + index) * 100_000_007
    s, v = cfg.image_size, len(VIEW_KEYS)
    out = SpatialDataset(
        images=np.zeros((n, v, s, s, 3), np.uint8),
        depth=np.zeros((n, v, s, s), np.float32),
        K=np.zeros((n, v, 3, 3), np.float32),
        T=np.zeros((n, v, 4, 4), np.float32),
        camera=np.zeros((n, len(CAMERA_FIELDS)), np.float32),
        task=np.zeros((n,), np.int16),
        tasks=tasks,
    )
    pool = _EnvPool(cfg)
    fallbacks = 0
    try:
        for i in tqdm(range(n), desc=f"render {split}", disable=not progress, leave=False):
            ti = int(rng.integers(len(tasks)))
            perturb = draw_perturb(rng, cfg)
            camera = draw_camera(rng, cfg, heldout)
            env = pool.get(tasks[ti])
            obs, fell_back = _reset(env, seed_base + i * _RESET_TRIES, {"camera": camera, "perturb": perturb})
            fallbacks += fell_back
            for _ in range(int(rng.integers(0, cfg.max_random_steps + 1))):
                action = rng.uniform(-1.0, 1.0, size=7).astype(np.float32)  # (7,) delta pos, delta rot, gripper
                action[3:6] *= cfg.random_rot_scale
                obs, _, terminated, truncated, _ = env.step(action)
                if terminated or truncated:
                    break
            for j, key in enumerate(VIEW_KEYS):
                out.images[i, j] = obs[key]
                out.depth[i, j] = obs[f"{key}_depth"]
                out.K[i, j] = obs[f"{key}_K"]
                out.T[i, j] = obs[f"{key}_T"]
            out.camera[i] = [camera[k] for k in CAMERA_FIELDS]
            out.task[i] = ti
    finally:
        pool.close()
    if fallbacks:
        log.warning("%d of %d %s scenes had no valid perturbed layout and use the unperturbed one", fallbacks, n, split)
    return out


RENDER_CODE = ("envs", "train/spatial.py")
"""The code that renders the pretraining data (the env suites and this module's sampling): its fingerprint
keys the data cache, so an edit there renders again instead of training on the old renders."""


def cache_path(cfg: SpatialDataConfig, split: str) -> Path:
    """Cache file of one split; its name hashes every field that changes the renders, and the code that
    renders them (:data:`RENDER_CODE`)."""
    key = {k: v for k, v in to_dict(cfg).items() if k != "cache_dir" and not k.endswith("_samples")}
    key["samples"] = _split_size(cfg, split)  # the sizes of the other splits do not change this one
    key["code"] = code_version(*RENDER_CODE)  # renders of an edited env are other renders
    digest = hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:12]
    return Path(cfg.cache_dir) / f"spatial_{split}_{digest}.npz"


def _split_size(cfg: SpatialDataConfig, split: str) -> int:
    return int(getattr(cfg, f"{split}_samples"))


def load_or_generate(cfg: SpatialDataConfig, progress: bool = True) -> dict[str, SpatialDataset]:
    """The train, val and test sets, rendered once and cached as .npz (written atomically)."""
    out: dict[str, SpatialDataset] = {}
    for split in SPLITS:
        n = _split_size(cfg, split)
        path = cache_path(cfg, split)
        if path.is_file():
            log.info("using cached %s data %s", split, path)
            data = SpatialDataset.from_file(path)
        else:
            t0 = time.time()
            data = generate_dataset(cfg, split, n, progress=progress)
            atomic_write_bytes(path, data.to_bytes())
            log.info("rendered %d %s samples in %.1fs -> %s", n, split, time.time() - t0, path)
        out[split] = data
    return out


# ==================================================================================== targets


def make_batch(
    data: SpatialDataset, idx: np.ndarray, max_depth: float, device: torch.device | None = None
) -> tuple[torch.Tensor, SpatialTargets]:
    """Images in [0, 1] and the geometric targets of the samples ``idx`` (built on the CPU, then on ``device``)."""
    images = torch.from_numpy(data.images[idx]).permute(0, 1, 4, 2, 3).float() / 255.0  # (B, V, 3, H, W)
    depth = torch.from_numpy(data.depth[idx])  # (B, V, H, W)
    k = torch.from_numpy(data.K[idx]).double()  # (B, V, 3, 3)
    t = torch.from_numpy(data.T[idx]).double()  # (B, V, 4, 4)
    valid = torch.isfinite(depth) & (depth > 0) & (depth < max_depth)
    depth = torch.where(valid, depth, torch.ones_like(depth))
    points = pointmap_in_first_view(depth.double(), k, t).float()  # (B, V, H, W, 3)
    rel = relative_pose(t[:, :1], t).float()  # (B, V, 4, 4)
    tgt = SpatialTargets(
        depth=depth, valid=valid, points=points, rel_rot=rel[..., :3, :3], rel_trans=rel[..., :3, 3],
        cam_rot=t[..., :3, :3].float(), cam_trans=t[..., :3, 3].float(),
    )
    if device is None or device.type == "cpu":
        return images, tgt
    moved = to_device({"images": images, **{f.name: getattr(tgt, f.name) for f in dataclasses.fields(tgt)}}, device)
    return moved.pop("images"), SpatialTargets(**moved)


def step_gradients(model: nn.Module, images: torch.Tensor, tgt: SpatialTargets, cfg: SpatialPretrainConfig,
                   precision: str, shards: ShardPool | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """One training step's loss and logged parts, its gradient left in ``.grad``: the plain step, or
    split over ``shards``' threads (``step_threads``)."""
    if shards is not None:
        return sharded_gradients(shards, model, images, tgt, cfg, precision)
    with precision_autocast(precision, images.device):
        loss, parts = spatial_losses(model(images), tgt, w_points=cfg.w_points, w_pose=cfg.w_pose, w_world=cfg.w_world)
    loss.backward()  # outside autocast
    return loss, parts


def sharded_gradients(shards: ShardPool, model: nn.Module, images: torch.Tensor, tgt: SpatialTargets,
                      cfg: SpatialPretrainConfig, precision: str) -> tuple[torch.Tensor, dict[str, float]]:
    """One step's loss gradient, row shard by row shard in ``shards``' threads, left in ``.grad``.

    Each shard's losses divide by the whole batch's valid pixels and scenes (``loss_norm``), so the
    shards' losses and logged parts add up to the whole batch's; returns both (the parts summed)."""
    norm = loss_norm(tgt)
    params = shards.params

    def job(rows: slice) -> tuple[torch.Tensor, tuple[torch.Tensor | None, ...], dict[str, float]]:
        with torch.enable_grad():
            with precision_autocast(precision, images.device):
                loss, parts = spatial_losses(model(images[rows]), tgt.rows(rows), w_points=cfg.w_points, w_pose=cfg.w_pose,
                                             w_world=cfg.w_world, norm=norm)
            grads = torch.autograd.grad(loss, params, allow_unused=True)  # backward outside autocast, as the plain step's
        return loss.detach(), grads, parts

    loss, parts = shards.gradients([lambda r=rows: job(r) for rows in row_shards(len(images), shards.threads)])
    return loss, {k: sum(p[k] for p in parts) for k in parts[0]}


def mean_depth_map(data: SpatialDataset, max_depth: float) -> np.ndarray:
    """Per-view, per-pixel mean of valid training depth (the trivial baseline). (V, H, W)."""
    d = data.depth.astype(np.float64)
    valid = np.isfinite(d) & (d > 0) & (d < max_depth)
    total = np.where(valid, d, 0.0).sum(0)
    count = valid.sum(0)
    fallback = float(np.where(valid, d, 0.0).sum() / max(valid.sum(), 1))
    return np.where(count > 0, total / np.maximum(count, 1), fallback).astype(np.float32)


# ==================================================================================== evaluation


@dataclass
class Baselines:
    """Trivial predictors fitted on the training set, so that every error has a yardstick."""

    depth: np.ndarray  # (V, H, W) per-view, per-pixel mean depth
    rel_rot: torch.Tensor  # (3, 3) chordal mean of view 2's rotation in view 1's frame
    rel_trans: torch.Tensor  # (3,) mean position of view 2's camera in view 1's frame


def fit_baselines(train: SpatialDataset, max_depth: float) -> Baselines:
    t = torch.from_numpy(train.T).double()  # (S, V, 4, 4)
    rel = relative_pose(t[:, :1], t)[:, 1]  # (S, 4, 4) view 2 in view 1's frame
    u, _, vt = torch.linalg.svd(rel[:, :3, :3].mean(0))  # project the mean matrix onto SO(3)
    d = torch.diag(torch.tensor([1.0, 1.0, float(torch.det(u @ vt).sign())], dtype=torch.float64))
    return Baselines(
        depth=mean_depth_map(train, max_depth),
        rel_rot=(u @ d @ vt).float(),
        rel_trans=rel[:, :3, 3].mean(0).float(),
    )


def _pose_summary(prefix: str, rot_deg: np.ndarray, trans_m: np.ndarray) -> dict[str, float]:
    """Mean, median and 95th percentile of per-pair rotation errors and the mean translation error."""
    return {
        f"rot_err_deg{prefix}": float(rot_deg.mean()),
        f"rot_err_median_deg{prefix}": float(np.median(rot_deg)),
        f"rot_err_p95_deg{prefix}": float(np.percentile(rot_deg, 95)),
        f"trans_err_m{prefix}": float(trans_m.mean()),
        f"trans_err_median_m{prefix}": float(np.median(trans_m)),
    }


@torch.no_grad()
def evaluate(model: SpatialPretrainModel, data: SpatialDataset, base: Baselines, cfg: SpatialPretrainConfig) -> dict[str, float]:
    """Depth AbsRel of the model and of the mean-depth baseline, per view and overall (averaged over
    all valid pixels); the relative pose of views 2.. in view 1's frame (rotation: mean, median and
    95th percentile over pairs; translation) beside the mean-pose baseline; and the point-map error
    in view 1's frame (mean over samples of the mean point distance) of the point head, of the
    model's depth placed with its own relative pose (``pointmap_depth_pose_err_m``, with the
    cameras' intrinsics) and of the baseline (mean depth placed with the mean pose)."""
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    v = len(VIEW_KEYS)
    err, err_base, count = np.zeros(v), np.zeros(v), np.zeros(v)
    per_pair: dict[str, list[np.ndarray]] = {k: [] for k in ("rot", "trans", "rot_base", "trans_base")}
    per_sample: dict[str, list[np.ndarray]] = {k: [] for k in ("points", "points_depth_pose", "points_base")}
    depth_base = torch.from_numpy(base.depth).to(device)  # (V, H, W)
    rot_base, trans_base = base.rel_rot.to(device), base.rel_trans.to(device)
    for start in range(0, len(data), cfg.eval_batch_size):
        idx = np.arange(start, min(start + cfg.eval_batch_size, len(data)))
        images, tgt = make_batch(data, idx, cfg.data.max_depth, device)
        k = torch.from_numpy(data.K[idx]).to(device)  # (B, V, 3, 3)
        pred = model(images)
        depth_pred = torch.exp(pred.log_depth)  # (B, V, H, W)
        m = tgt.valid.double()  # (B, V, H, W)
        rel = (depth_pred - tgt.depth).abs() / tgt.depth  # (B, V, H, W)
        rel_base = (depth_base - tgt.depth).abs() / tgt.depth
        err += (rel * m).sum((0, 2, 3)).cpu().numpy()
        err_base += (rel_base * m).sum((0, 2, 3)).cpu().numpy()
        count += m.sum((0, 2, 3)).cpu().numpy()

        def point_err(points: torch.Tensor) -> np.ndarray:
            dist = (points - tgt.points).norm(dim=-1)  # (B, V, H, W)
            return ((dist * m).sum((1, 2, 3)) / m.sum((1, 2, 3)).clamp_min(1.0)).cpu().numpy()  # (B,)

        b = len(idx)
        eye = torch.eye(4, device=device).expand(b, v, 4, 4).clone()
        pose_pred, pose_base = eye.clone(), eye.clone()  # (B, V, 4, 4) view v -> view 1
        pose_pred[..., :3, :3], pose_pred[..., :3, 3] = pred.rel_rot, pred.rel_trans
        pose_base[:, 1:, :3, :3], pose_base[:, 1:, :3, 3] = rot_base, trans_base
        per_sample["points"].append(point_err(pred.points))
        per_sample["points_depth_pose"].append(point_err(transform_points(pose_pred, unproject(depth_pred, k))))
        per_sample["points_base"].append(point_err(transform_points(pose_base, unproject(depth_base.expand_as(depth_pred), k))))
        rot_true, trans_true = tgt.rel_rot[:, 1:], tgt.rel_trans[:, 1:]  # views 2.. in view 1's frame
        per_pair["rot"].append(torch.rad2deg(rotation_angle(pred.rel_rot[:, 1:], rot_true)).flatten().cpu().numpy())
        per_pair["trans"].append((pred.rel_trans[:, 1:] - trans_true).norm(dim=-1).flatten().cpu().numpy())
        per_pair["rot_base"].append(torch.rad2deg(rotation_angle(rot_base.expand_as(rot_true), rot_true)).flatten().cpu().numpy())
        per_pair["trans_base"].append((trans_base - trans_true).norm(dim=-1).flatten().cpu().numpy())
    model.train(was_training)
    out = {"abs_rel": float(err.sum() / count.sum()), "abs_rel_baseline": float(err_base.sum() / count.sum())}
    out["ratio"] = out["abs_rel"] / max(out["abs_rel_baseline"], 1e-12)
    for j, key in enumerate(VIEW_KEYS):
        out[f"abs_rel_{key}"] = float(err[j] / max(count[j], 1))
        out[f"abs_rel_baseline_{key}"] = float(err_base[j] / max(count[j], 1))
    pairs = {k: np.concatenate(x) for k, x in per_pair.items()}
    out.update(_pose_summary("", pairs["rot"], pairs["trans"]))
    out.update(_pose_summary("_baseline", pairs["rot_base"], pairs["trans_base"]))
    out["pointmap_err_m"] = float(np.concatenate(per_sample["points"]).mean())
    out["pointmap_depth_pose_err_m"] = float(np.concatenate(per_sample["points_depth_pose"]).mean())
    out["pointmap_err_m_baseline"] = float(np.concatenate(per_sample["points_base"]).mean())
    return out


def evaluate_splits(model: SpatialPretrainModel, data: dict[str, SpatialDataset], base: Baselines, cfg: SpatialPretrainConfig) -> dict[str, Any]:
    """Test metrics (new scenes, held-out poses) at top level, val metrics (new scenes, seen poses) as ``val_*``."""
    result: dict[str, Any] = evaluate(model, data["test"], base, cfg)
    result.update({f"val_{k}": v for k, v in evaluate(model, data["val"], base, cfg).items()})
    return result


def evaluate_run(cfg: SpatialPretrainConfig, out: str | Path, progress: bool = True) -> dict[str, Any]:
    """Re-evaluate the final checkpoint of a finished run (``--eval-only``); rewrites ``eval.json``."""
    ckpt = Path(out) / "checkpoint"
    with torch_threads(cfg.num_threads):  # restored afterwards: later stages in this process keep their count
        model = load_spatial_pretrain_model(ckpt).to(resolve_device(cfg.device))
        data = load_or_generate(cfg.data, progress=progress)
        result = evaluate_splits(model, data, fit_baselines(data["train"], cfg.data.max_depth), cfg)
    result["checkpoint"] = str(ckpt)
    atomic_write_text(Path(out) / "eval.json", json.dumps(result, indent=2) + "\n")
    return result


# ==================================================================================== train loop


def _param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """Decay only matrices and conv kernels: norms, biases and embeddings stay un-decayed."""
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if p.ndim >= 2 and "pos_embed" not in name and "special_tokens" not in name:
            decay.append(p)
        else:
            no_decay.append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def _batch_indices(cfg: SpatialPretrainConfig, step: int, n: int) -> np.ndarray:
    """Batch of ``step``: a function of (seed, step) only, so a resumed run sees the same batches."""
    return np.random.default_rng([cfg.seed, step]).integers(0, n, size=cfg.batch_size)


def _save_resume(folder: Path, model: SpatialPretrainModel, opt: torch.optim.Optimizer, step: int) -> None:
    with atomic_dir(folder) as tmp:
        write_spatial(model, tmp, extra={"step": step})
        torch.save({"step": step, "optimizer": opt.state_dict(), "torch_rng": torch.get_rng_state()}, tmp / "train_state.pt")


def _load_resume(folder: Path, cfg: SpatialPretrainConfig) -> tuple[SpatialPretrainModel, dict[str, Any]]:
    model = load_spatial_pretrain_model(folder)
    if model.encoder.cfg != cfg.encoder or model.head_cfg != cfg.heads:
        raise SavlaError(f"resume checkpoint '{folder}' has another architecture than the config; use a new --out")
    state_path = folder / "train_state.pt"
    if not state_path.is_file():
        raise SavlaError(f"resume checkpoint '{folder}' lacks train_state.pt; start without --resume")
    return model, torch.load(state_path, map_location="cpu", weights_only=True)


def pretrain(
    cfg: SpatialPretrainConfig,
    out: str | Path,
    *,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
) -> dict[str, Any]:
    """Generate/load data, train encoder + heads, evaluate on held-out scenes and views.

    Writes ``OUT/checkpoint`` (final model; ``load_spatial_encoder`` reads it), ``OUT/resume``
    (latest resumable state), ``OUT/eval.json`` and the run files; returns the final evaluation
    with the checkpoint path. ``stop_after=k`` stops after step k with a resumable
    checkpoint and no final evaluation (an interruption on purpose; returns ``{"step": k}``).
    ``cfg.num_threads`` holds for the call only; the process's thread count is restored afterwards
    (the quickstart's later stages run in the same process).
    """
    with torch_threads(cfg.num_threads):
        return _pretrain(cfg, Path(out), resume, progress, stop_after)


def _pretrain(cfg: SpatialPretrainConfig, out: Path, resume: bool, progress: bool, stop_after: int | None) -> dict[str, Any]:
    device = resolve_device(cfg.device)  # before hours of rendering
    resume_dir = out / "resume"
    if resume and not resume_dir.is_dir():
        raise SavlaError(f"--resume given but '{resume_dir}' does not exist; start without --resume")
    if not resume and resume_dir.exists():
        raise SavlaError(f"run folder '{out}' already holds a run; pass --resume to continue it or pick another --out")
    prepare_run_dir(out, cfg)
    data = load_or_generate(cfg.data, progress=progress)
    train, test = data["train"], data["test"]
    baselines = fit_baselines(train, cfg.data.max_depth)

    torch.manual_seed(cfg.seed)
    start = 0
    if resume:
        model, state = _load_resume(resume_dir, cfg)
        start = int(state["step"])
    else:
        model = SpatialPretrainModel(cfg.encoder, cfg.heads)
    model.to(device).train()
    opt = torch.optim.AdamW(_param_groups(model, cfg.weight_decay), lr=cfg.lr, betas=(0.9, 0.95))
    if resume:
        opt.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["torch_rng"])
    logger = MetricsLogger(out, tensorboard=cfg.tensorboard)
    if resume:
        logger.truncate_after(start)
    n_params = sum(p.numel() for p in model.encoder.parameters())
    log.info("encoder %.2fM params, %d train / %d val / %d test samples, steps %d..%d", n_params / 1e6, len(train), len(data["val"]), len(test), start, cfg.steps)

    precision = resolve_precision(cfg.precision, device)
    log.info("training step precision: %s", precision)
    shards = None
    if cfg.step_threads > 1:
        if device.type == "cpu":
            log.info("training step split over %d threads", cfg.step_threads)
            shards = ShardPool(list(model.parameters()), cfg.step_threads, name="spatial-shard")
        else:
            log.info("step_threads=%d applies to CPU training; the step on %s runs in one thread", cfg.step_threads, device)
    bar = tqdm(range(start, cfg.steps), desc="spatial", disable=not progress, initial=start, total=cfg.steps)
    t0 = time.time()
    try:
        for step in bar:
            lr = lr_at(step, cfg)
            for group in opt.param_groups:
                group["lr"] = lr
            images, tgt = make_batch(train, _batch_indices(cfg, step, len(train)), cfg.data.max_depth, device)
            opt.zero_grad(set_to_none=True)
            loss, parts = step_gradients(model, images, tgt, cfg, precision, shards)
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            done = step + 1
            if done % cfg.log_every == 0 or done == cfg.steps:
                logger.log(done, {**parts, "lr": lr, "grad_norm": float(grad_norm), "sec_per_step": (time.time() - t0) / (done - start)})
                bar.set_postfix(loss=f"{parts['loss']:.3f}", abs_rel=f"{parts['abs_rel']:.3f}")
            if cfg.eval_every and done % cfg.eval_every == 0 and done < cfg.steps:
                logger.log(done, {f"eval/{k}": v for k, v in evaluate(model, test, baselines, cfg).items()})
            if done % cfg.ckpt_every == 0 or done == cfg.steps or done == stop_after:
                _save_resume(resume_dir, model, opt, done)
            if done == stop_after and done < cfg.steps:
                return {"step": done}
        result = evaluate_splits(model, data, baselines, cfg)
        logger.log(cfg.steps, {f"eval/{k}": v for k, v in result.items()})
    finally:
        bar.close()
        logger.close()
        if shards is not None:
            shards.close()
    ckpt = out / "checkpoint"
    with atomic_dir(ckpt) as tmp:
        write_spatial(model, tmp, extra={"step": cfg.steps, "eval": result})
    result["checkpoint"] = str(ckpt)
    result["train_seconds"] = time.time() - t0
    atomic_write_text(out / "eval.json", json.dumps(result, indent=2) + "\n")
    return result
