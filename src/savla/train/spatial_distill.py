"""Distil a fused policy's frozen spatial encoder into a shallower one (``savla train spatial-distill``).

Why: on a CPU the spatial encoder is most of an RL decision (about two thirds of it for the
quickstart's policy: docs/results/performance.md), and RL is bound by decisions. A student with
the teacher's patch embedding, special tokens, final norm and first ``depth`` (frame, global)
block pairs, trained to reproduce the teacher's output tokens on the frames the policy sees (its
demo episodes, both views), can replace the teacher inside the policy: the fusion layers keep
reading tokens close to the ones they were trained on, and no SFT is repeated.

The run writes ``OUT/checkpoint`` (the student, a spatial-encoder folder like ``savla train
spatial`` writes), ``OUT/policy`` (the policy with the student in the teacher's place), the
held-out agreement (``OUT/eval.json``: token error, and how far the policy's ODE actions move on
the same flow noise) and the usual run files; ``OUT/resume`` lets a stopped run continue.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from savla.config import to_dict
from savla.data.hdf5 import read_demos
from savla.errors import SavlaError
from savla.models.checkpoint import load_policy, save_policy
from savla.models.policy import FlowPolicyBase
from savla.models.spatial import SpatialEncoder, load_spatial_encoder, write_spatial
from savla.models.spatial.checkpoint import read_extra
from savla.models.spatial.source import describe
from savla.train.schedule import lr_at
from savla.utils.atomic import atomic_dir, atomic_write_text
from savla.utils.run_dir import MetricsLogger, prepare_run_dir
from savla.utils.threads import torch_threads

log = logging.getLogger(__name__)


@dataclass
class SpatialDistillConfig:
    """What to distil, into what, on which frames, for how long."""

    checkpoint: str = ""
    """Fused policy checkpoint folder: its spatial encoder is the teacher, and ``OUT/policy`` is
    this policy with the student in its place."""
    demos: str = ""
    """Demo file (HDF5) whose frames, both views, are matched (the policy's own SFT demos)."""
    depth: int = 2
    """Student depth: the teacher's first ``depth`` (frame, global) block pairs, then trained."""
    steps: int = 400
    batch_size: int = 32  # frames (each both views) per step
    lr: float = 3.0e-4
    warmup_steps: int = 20
    min_lr_ratio: float = 0.0  # cosine decay to lr * this
    weight_decay: float = 0.0  # the student starts from the teacher's weights: nothing to regularise towards zero
    val_frames: int = 512  # held-out frames (drawn with ``seed``) for the agreement in eval.json
    seed: int = 0
    num_threads: int = 2  # torch intra-op threads for the call (restored afterwards)
    log_every: int = 20
    ckpt_every: int = 100
    tensorboard: bool = False

    def __post_init__(self) -> None:
        if self.depth < 1:
            raise ValueError("depth must be >= 1")
        for name in ("steps", "batch_size", "val_frames", "num_threads", "log_every", "ckpt_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0 or not 0.0 <= self.min_lr_ratio <= 1.0 or self.warmup_steps < 0:
            raise ValueError("lr must be > 0, min_lr_ratio in [0, 1], warmup_steps >= 0")


# ----------------------------------------------------------------------------- the student
def student_of(teacher: SpatialEncoder, depth: int) -> SpatialEncoder:
    """A ``depth``-pair encoder holding the teacher's embeddings, norm and first ``depth`` block pairs."""
    if not isinstance(teacher, SpatialEncoder):
        raise SavlaError(f"only savla's own spatial encoder can be distilled, this policy has a {type(teacher).__name__}")
    if depth >= teacher.cfg.depth:
        raise SavlaError(f"depth={depth} is not shallower than the teacher's {teacher.cfg.depth}; pick depth < {teacher.cfg.depth}")
    cfg = copy.deepcopy(teacher.cfg)
    cfg.depth = depth
    student = SpatialEncoder(cfg)
    theirs = teacher.state_dict()
    student.load_state_dict({k: theirs[k] for k in student.state_dict()}, strict=True)
    return student


def output_tokens(encoder: torch.nn.Module, frames: torch.Tensor) -> torch.Tensor:
    """Global then grid tokens (B, V, G + N, D) of uint8 frames (B, V, 3, H, W): what fusion reads."""
    tok = encoder(frames.float() / 255.0)
    return torch.cat([tok.glob, tok.grid], dim=2)


# ----------------------------------------------------------------------------- data
@dataclass
class DistillFrames:
    """Every demo step as one sample: both views (uint8) and what the policy needs to act there."""

    images: torch.Tensor  # (N, V, 3, H, W) uint8
    proprio: np.ndarray  # (N, P) float32
    instructions: list[str]


def load_frames(path: str | Path, image_size: int) -> DistillFrames:
    """The frames of a demo file; one-line errors for a missing file or other camera sizes."""
    path = Path(path)
    if not path.is_file():
        raise SavlaError(f"demo file '{path}' does not exist; collect demos with `savla demos collect` (the policy's own SFT demos)")
    episodes = read_demos(path)
    if not episodes:
        raise SavlaError(f"demo file '{path}' holds no episodes")
    size = episodes[0].image_size
    if size != (image_size, image_size):
        raise SavlaError(f"demo file '{path}' has {size[0]}x{size[1]} images but the policy takes {image_size}x{image_size}")
    views = [np.stack([ep.agentview, ep.wrist], axis=1) for ep in episodes]  # (T, V, H, W, 3)
    images = torch.from_numpy(np.concatenate(views)).permute(0, 1, 4, 2, 3).contiguous()
    proprio = np.concatenate([ep.proprio for ep in episodes]).astype(np.float32)
    instructions = [ep.instruction for ep in episodes for _ in range(len(ep))]
    return DistillFrames(images, proprio, instructions)


def split_frames(n: int, val: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, val) frame indices; val is ``min(val, n // 4)`` frames drawn with ``seed``."""
    perm = np.random.default_rng(seed).permutation(n)
    k = min(val, n // 4)
    if k < 1 or n - k < 1:
        raise SavlaError(f"the demo file has {n} frames; distillation needs at least 4")
    return np.sort(perm[k:]), np.sort(perm[:k])


@torch.no_grad()
def teacher_targets(teacher: torch.nn.Module, images: torch.Tensor, progress: bool, chunk: int = 64) -> torch.Tensor:
    """The teacher's output tokens of every frame, computed once (the teacher is frozen)."""
    out = [output_tokens(teacher, images[i:i + chunk]) for i in tqdm(range(0, len(images), chunk), desc="teacher tokens", disable=not progress)]
    return torch.cat(out)


# ----------------------------------------------------------------------------- evaluation
@torch.no_grad()
def token_agreement(student: torch.nn.Module, images: torch.Tensor, targets: torch.Tensor, chunk: int = 64) -> dict[str, float]:
    """Relative squared error and mean cosine of the student's tokens against the teacher's."""
    pred = torch.cat([output_tokens(student, images[i:i + chunk]) for i in range(0, len(images), chunk)])
    rel = float(((pred - targets) ** 2).sum() / (targets ** 2).sum())
    cos = float(torch.nn.functional.cosine_similarity(pred, targets, dim=-1).mean())
    return {"token_rel_mse": rel, "token_cosine": cos}


@torch.no_grad()
def action_agreement(teacher_policy: FlowPolicyBase, student_policy: FlowPolicyBase, frames: DistillFrames, idx: np.ndarray,
                     seed: int, chunk: int = 64) -> dict[str, float]:
    """How far the policy's deterministic (ODE) action chunks move when the student replaces the
    teacher: RMS difference in normalised action units, and against the chunks' own RMS."""
    gen = torch.Generator().manual_seed(seed)
    diff2 = ref2 = 0.0
    for i in range(0, len(idx), chunk):
        rows = idx[i:i + chunk]
        imgs = frames.images[torch.as_tensor(rows)].permute(0, 1, 3, 4, 2).numpy()  # (B, V, H, W, 3)
        obs = {view: imgs[:, v] for v, view in enumerate(teacher_policy.cfg.views)}
        obs.update(proprio=frames.proprio[rows], instruction=[frames.instructions[j] for j in rows])
        noise = torch.randn(len(rows), teacher_policy.cfg.horizon, teacher_policy.cfg.action_dim, generator=gen)
        a = teacher_policy.sample(teacher_policy.encode_prefix(teacher_policy.preprocess(obs)), noise=noise)
        b = student_policy.sample(student_policy.encode_prefix(student_policy.preprocess(obs)), noise=noise)
        diff2 += float(((a - b) ** 2).sum())
        ref2 += float((a ** 2).sum())
    n = len(idx) * teacher_policy.cfg.horizon * teacher_policy.cfg.action_dim
    return {"action_rmse": math.sqrt(diff2 / n), "action_rel_rmse": math.sqrt(diff2 / max(ref2, 1e-12))}


# ----------------------------------------------------------------------------- train loop
def _batch(cfg: SpatialDistillConfig, step: int, train: np.ndarray) -> np.ndarray:
    """Batch of ``step``: a function of (seed, step) only, so a resumed run sees the same batches."""
    return train[np.random.default_rng([cfg.seed, step]).integers(0, len(train), size=cfg.batch_size)]


def _save_resume(folder: Path, student: SpatialEncoder, opt: torch.optim.Optimizer, step: int) -> None:
    with atomic_dir(folder) as tmp:
        write_spatial(student, tmp, extra={"step": step})
        torch.save({"step": step, "optimizer": opt.state_dict()}, tmp / "train_state.pt")


def _load_resume(folder: Path, student: SpatialEncoder, opt: torch.optim.Optimizer) -> int:
    state_path = folder / "train_state.pt"
    if not state_path.is_file():
        raise SavlaError(f"resume checkpoint '{folder}' lacks train_state.pt; start without --resume")
    saved = load_spatial_encoder(folder)
    if saved.cfg != student.cfg:
        raise SavlaError(f"resume checkpoint '{folder}' has another architecture than the config; use a new --out")
    student.load_state_dict(saved.state_dict())
    state = torch.load(state_path, map_location="cpu", weights_only=True)
    opt.load_state_dict(state["optimizer"])
    return int(state["step"])


def distill(cfg: SpatialDistillConfig, out: str | Path, *, resume: bool = False, progress: bool = True,
            stop_after: int | None = None) -> dict[str, Any]:
    """Train the student, swap it into the policy, measure both agreements; returns eval.json's
    content with ``checkpoint`` and ``policy`` paths. ``stop_after=k`` stops after step k with a
    resumable checkpoint (returns ``{"step": k}``)."""
    with torch_threads(cfg.num_threads):
        return _distill(cfg, Path(out), resume, progress, stop_after)


def _distill(cfg: SpatialDistillConfig, out: Path, resume: bool, progress: bool, stop_after: int | None) -> dict[str, Any]:
    if not cfg.checkpoint:
        raise SavlaError("checkpoint= names no policy; pass the fused policy checkpoint whose spatial encoder to distil")
    resume_dir = out / "resume"
    if resume and not resume_dir.is_dir():
        raise SavlaError(f"--resume given but '{resume_dir}' does not exist; start without --resume")
    if not resume and resume_dir.exists():
        raise SavlaError(f"run folder '{out}' already holds a run; pass --resume to continue it or pick another --out")
    teacher_policy = load_policy(cfg.checkpoint).eval()
    if teacher_policy.kind != "small" or teacher_policy.spatial is None:
        raise SavlaError(f"policy '{cfg.checkpoint}' has no spatial encoder of its own (fusion off or another policy kind); nothing to distil")
    teacher = teacher_policy.spatial
    student = student_of(teacher, cfg.depth)
    frames = load_frames(cfg.demos, teacher_policy.cfg.image_size)
    train, val = split_frames(len(frames.images), cfg.val_frames, cfg.seed)
    prepare_run_dir(out, cfg)
    log.info("distilling a depth-%d spatial encoder into depth %d on %d frames (%d held out) of %s",
             teacher.cfg.depth, cfg.depth, len(train), len(val), cfg.demos)
    targets = teacher_targets(teacher, frames.images, progress)

    opt = torch.optim.AdamW(student.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start = _load_resume(resume_dir, student, opt) if resume else 0
    logger = MetricsLogger(out, tensorboard=cfg.tensorboard)
    if resume:
        logger.truncate_after(start)
    else:
        logger.log(0, {f"val/{k}": v for k, v in token_agreement(student, frames.images[val], targets[val]).items()})
    student.train()
    bar = tqdm(range(start, cfg.steps), desc="distill", disable=not progress, initial=start, total=cfg.steps)
    t0 = time.time()
    try:
        for step in bar:
            lr = lr_at(step, cfg)
            for group in opt.param_groups:
                group["lr"] = lr
            rows = torch.as_tensor(_batch(cfg, step, train))
            loss = ((output_tokens(student, frames.images[rows]) - targets[rows]) ** 2).mean()
            if not torch.isfinite(loss):
                raise SavlaError(f"distillation loss is not finite at step {step + 1}; lower lr (now {cfg.lr:g}) and start again")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            done, value = step + 1, float(loss.detach())
            if done % cfg.log_every == 0 or done == cfg.steps:
                logger.log(done, {"loss": value, "lr": lr, "sec_per_step": (time.time() - t0) / (done - start)})
                bar.set_postfix(loss=f"{value:.5f}")
            if done % cfg.ckpt_every == 0 or done == cfg.steps or done == stop_after:
                _save_resume(resume_dir, student, opt, done)
            if done == stop_after and done < cfg.steps:
                logger.close()
                return {"step": done}
    except BaseException:
        logger.close()
        raise
    finally:
        bar.close()
    student.eval().requires_grad_(False)
    result: dict[str, Any] = token_agreement(student, frames.images[val], targets[val])
    result["token_rel_mse_init"] = token_agreement(student_of(teacher, cfg.depth).eval(), frames.images[val], targets[val])["token_rel_mse"]

    ckpt = out / "checkpoint"
    teacher_source = teacher_policy.spatial_source
    with atomic_dir(ckpt) as tmp:
        write_spatial(student, tmp, extra={"step": cfg.steps, "distilled_from": {
            "checkpoint": cfg.checkpoint, "teacher_depth": teacher.cfg.depth,
            "teacher_sha256": dict(teacher_source.sha256) if teacher_source else {}, "teacher_extra": _teacher_extra(teacher_source)},
            "eval": dict(result)})
    student_policy = load_policy(cfg.checkpoint).eval()
    student_policy.spatial = load_spatial_encoder(ckpt).eval().requires_grad_(False)
    student_policy.spatial_source = describe(ckpt)
    student_policy.cfg.spatial_checkpoint = str(ckpt)  # the record names the encoder the policy now runs on
    result.update(action_agreement(teacher_policy, student_policy, frames, val, cfg.seed))
    save_policy(student_policy, out / "policy")
    logger.log(cfg.steps, {f"val/{k}": v for k, v in result.items()})
    logger.close()
    result.update(checkpoint=str(ckpt), policy=str(out / "policy"), train_seconds=round(time.time() - t0, 1),
                  frames={"train": int(len(train)), "val": int(len(val))}, config=to_dict(cfg))
    atomic_write_text(out / "eval.json", json.dumps(result, indent=2) + "\n")
    return result


def _teacher_extra(source: Any) -> dict[str, Any]:
    """The teacher's own training record (its ``extra``: step, evaluation), where it has one."""
    if source is None:
        return {}
    try:
        extra = read_extra(source.path)
    except SavlaError:
        return {}
    return {k: extra[k] for k in ("step", "eval") if k in extra}
