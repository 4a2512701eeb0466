"""Supervised fine-tuning of a flow-matching policy on demonstrations (``savla train sft``).

``policy_kind`` picks the policy: the small one (``policy``, :class:`PolicyConfig`) or LeRobot's
pi0.5 (``pi05``, :class:`~savla.models.pi05.config.Pi05Config`; needs the pi0.5 install). Both
train through the same loop; the checkpoint records the kind, so RL and evaluation load it as is.

Read top to bottom: config -> data (+ cached frozen features) -> optimiser/schedule/EMA -> loop
(loss, clip, step, log, validate, evaluate, checkpoint) -> final checkpoint + evaluation.

Frozen encoders (EfficientNet-Lite0, the spatial encoder) see every demo frame once: their
outputs are computed before training and the loop only runs the trainable part. ``--resume``
restores model, optimiser, scheduler, EMA, every RNG and the step from ``RUN/checkpoints/last``.
"""

from __future__ import annotations

import contextlib
import io
import logging
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from safetensors.torch import load_file
from tqdm import tqdm

from savla.data.dataset import ChunkDataset
from savla.data.demo_batches import DemoBatches
from savla.data.hdf5 import inspect_demos
from savla.errors import SavlaError
from savla.data.stats import NormStats
from savla.envs import EnvConfig, make_env
from savla.models.checkpoint import (
    STATS_FILE,
    WEIGHTS_FILE,
    build_policy,
    check_same_spatial,
    load_policy,
    load_weights_strict,
    read_policy_config,
    require_pi05,
    save_policy,
)
from savla.models.pi05.config import Pi05Config
from savla.models.policy import FlowPolicyBase, PolicyConfig
from savla.train.schedule import lr_factor
from savla.train.sft_eval import evaluate_success
from savla.train.sft_parallel import ShardedStep
from savla.utils.device import check_device, precision_autocast, resolve_device, resolve_precision, to_device
from savla.utils.cache_dir import cache_location
from savla.utils.run_dir import MetricsLogger, prepare_run_dir
from savla.utils.threads import torch_threads

log = logging.getLogger(__name__)

TRAIN_STATE = "train_state.pt"


@dataclass
class SFTConfig:
    """Everything an SFT run needs besides the demo files; saved as RUN/config.yaml."""

    policy_kind: Literal["small", "pi05"] = "small"  # which policy trains: the small one (`policy`) or pi0.5 (`pi05`; `make pi05`)
    policy: PolicyConfig = field(default_factory=PolicyConfig)  # the small policy's architecture (policy_kind=small)
    # pi0.5's settings (policy_kind=pi05): pi05.variant=pi05 with pi05.weights / pi05.tokenizer (local folders),
    # or pi05.variant=tiny, the same layout at small random widths, for tests
    pi05: Pi05Config = field(default_factory=Pi05Config)
    steps: int = 20_000  # optimiser steps
    stop_after: int = 0  # end the run after this many steps with its final (EMA) policy, the LR schedule still set by
    # `steps`: a deliberately under-trained policy that a longer run passes through (0 = run all `steps`)
    batch_size: int = 64  # observations per step (each with policy.flow_samples flow times)
    lr: float = 3e-4  # peak AdamW learning rate
    weight_decay: float = 0.01
    warmup_steps: int = 500  # linear warm-up, then cosine decay to min_lr_ratio * lr
    min_lr_ratio: float = 0.05
    grad_clip: float = 1.0  # global grad-norm clip; 0 = off
    ema_decay: float = 0.999  # EMA of weights used for eval and the final checkpoint; 0 = off
    cache_features: bool = True  # precompute frozen backbone / spatial features of every demo frame
    # keep them on disk for later runs ($SAVLA_CACHE_DIR/sft_features when set); None = memory only
    feature_cache_dir: str | None = field(default_factory=lambda: cache_location("sft_features", "runs/cache/sft_features"))
    tasks: list[str] = field(default_factory=list)  # demo tasks to train on; empty = all in the file
    val_fraction: float = 0.05  # share of demos held out for the validation loss
    val_every: int = 1000  # steps between validation losses; 0 = never
    log_every: int = 50
    eval_every: int = 0  # steps between success-rate evaluations; 0 = only at the end
    eval_episodes: int = 5  # episodes per task in periodic evaluations
    final_eval_episodes: int = 10  # episodes per task at the end; 0 = skip
    eval_tasks: list[str] = field(default_factory=list)  # empty = the tasks of the demos
    eval_max_steps: int | None = None  # env step limit in evaluation; None = the env default
    ckpt_every: int = 2000  # steps between resumable checkpoints (RUN/checkpoints/last)
    init_checkpoint: str | None = None  # start from this policy's weights and norm stats (e.g. add fusion to a trained policy)
    seed: int = 0
    device: str = "auto"  # auto (CUDA when available) | cpu | cuda | cuda:N
    precision: Literal["auto", "fp32", "bf16"] = "auto"  # training step arithmetic; auto: bf16 on CPUs with bf16 units (AMX, AVX512-BF16) and on bf16 GPUs (see step_precision)
    # threads that share each step's forward and backward on a CPU, each on its own row shard of the batch at
    # one intra-op thread (savla.train.sft_parallel); 1 = the whole batch in one thread at torch's thread count
    step_threads: int = 1

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "log_every", "ckpt_every", "step_threads"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("warmup_steps", "stop_after", "val_every", "eval_every", "eval_episodes", "final_eval_episodes"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if self.lr <= 0 or not 0.0 <= self.min_lr_ratio <= 1.0:
            raise ValueError("lr must be > 0 and min_lr_ratio in [0, 1]")
        check_device(self.device)
        if self.precision not in ("auto", "fp32", "bf16"):
            raise ValueError(f"precision must be auto, fp32 or bf16, got {self.precision!r}")
        if self.policy_kind not in ("small", "pi05"):
            raise ValueError(f"policy_kind must be small or pi05, got {self.policy_kind!r}")
        if self.policy_kind == "pi05" and self.init_checkpoint:
            raise ValueError("init_checkpoint applies to policy_kind=small; pi0.5 starts from pi05.weights (a local folder)")

    def model(self) -> PolicyConfig | Pi05Config:
        """The configuration of the policy ``policy_kind`` names."""
        return self.pi05 if self.policy_kind == "pi05" else self.policy


# ----------------------------------------------------------------------------- data
def demo_env(paths: list[str], image_size: int) -> EnvConfig:
    """The env the demos were recorded in (suite, LIBERO's renderer) at the policy's image size (the
    dataset resizes the frames to it): what RL and evaluation of the trained policy play."""
    suites = {}
    for path in paths:
        args = inspect_demos(path).env_args
        suites[str(args.get("suite", "tabletop"))] = bool(args.get("fast_render", False))
    if len(suites) > 1:
        raise SavlaError(f"the demo files mix suites ({', '.join(sorted(suites))}); train one policy per suite")
    ((suite, fast_render),) = suites.items()
    return EnvConfig(suite=suite, image_size=image_size, fast_render=fast_render and suite != "tabletop")


def stale_demo_tasks(path: str | Path) -> list[str]:
    """Tasks whose demos in ``path`` were recorded with another version of their env.

    Demo files written by ``savla demos collect`` keep each task env's fingerprint (scene +
    controller); a changed env makes old demos a silent train/eval distribution shift.
    """
    env_args = inspect_demos(path).env_args
    if env_args.get("suite", "tabletop") != "tabletop":
        return []  # only the tabletop suite's envs carry fingerprints
    recorded = env_args.get("env_fingerprints") or {}
    stale = []
    for task, fingerprint in sorted(recorded.items()):
        env = make_env(task, suite="tabletop")
        try:
            if getattr(env.unwrapped, "fingerprint", fingerprint) != fingerprint:
                stale.append(task)
        finally:
            env.close()
    return stale


def warn_stale_demos(paths: list[str]) -> None:
    for path in paths:
        stale = stale_demo_tasks(path)
        if stale:
            log.warning("demos in %s were recorded with another version of the env for %d task(s) (%s); "
                        "re-collect them with `savla demos collect`", path, len(stale), ", ".join(stale[:3]))


def init_from_checkpoint(policy: FlowPolicyBase, path: str | Path) -> list[str]:
    """Copy every weight of the policy checkpoint ``path`` into ``policy``; returns the keys it lacked.

    The checkpoint may lack whole new modules (Spatial Token Fusion added to a trained policy: its
    attention gate starts at 0, so training starts near the checkpoint's behaviour; the fusion MLP
    and the appended global tokens are new), but every tensor it has must exist in ``policy`` with
    the same shape.
    """
    read_policy_config(path)  # a clear error when it is not a policy folder
    try:
        state = load_file(str(Path(path) / WEIGHTS_FILE))
    except (OSError, ValueError) as exc:
        raise SavlaError(f"init_checkpoint '{path}' has unreadable weights ({exc})") from None
    own = policy.saved_state_dict()
    extra = sorted(set(state) - set(own))
    wrong = [k for k in state if k in own and state[k].shape != own[k].shape]
    if extra or wrong:
        raise SavlaError(f"init_checkpoint '{path}' does not fit this policy (unknown {extra[:3]}, mis-shaped {wrong[:3]}); "
                         "only new modules may differ")
    policy.load_state_dict(state, strict=False)
    return sorted(set(own) - set(state))


# ----------------------------------------------------------------------------- optimisation
class EMA:
    """Exponential moving average of the trained parameters (evaluated and saved at the end)."""

    def __init__(self, params: dict[str, torch.nn.Parameter], decay: float) -> None:
        self.decay = decay
        self.shadow = {k: p.detach().clone() for k, p in params.items()}

    @torch.no_grad()
    def update(self, params: dict[str, torch.nn.Parameter]) -> None:
        keys = list(params)
        torch._foreach_lerp_([self.shadow[k] for k in keys], [params[k].detach() for k in keys], 1.0 - self.decay)

    @torch.no_grad()
    def swap(self, params: dict[str, torch.nn.Parameter]) -> None:
        """Exchange live and averaged weights (call twice to undo)."""
        for k, p in params.items():
            tmp = p.detach().clone()
            p.copy_(self.shadow[k])
            self.shadow[k] = tmp


def step_precision(cfg: SFTConfig, device: torch.device) -> str:
    """``cfg.precision`` with ``auto`` resolved for this machine and ``device``
    (:func:`savla.utils.device.resolve_precision`); validation and evaluation run in float32."""
    return resolve_precision(cfg.precision, device)


def step_shards(cfg: SFTConfig, policy: FlowPolicyBase, params: dict[str, torch.nn.Parameter], precision: str,
                device: torch.device) -> ShardedStep | None:
    """The data-parallel step of ``cfg.step_threads`` threads, or None for the one-thread step.

    Only on a CPU, where the threads are what add compute; a GPU runs the shards one after another
    anyway, so there the step stays whole (as it does for pi0.5, whose presets may share the setting).
    While the workers compute, this thread waits; its own part of the step (batch, gradient sum,
    clip, AdamW, EMA: ~10 ms of small ops) runs at one intra-op thread, so the step never has more
    runnable threads than ``step_threads`` whatever the OpenMP wait policy (spinning idle OpenMP threads of this thread's pool would take a core
    from a worker). Validation, evaluation and checkpoints keep the process's thread count.
    """
    if cfg.step_threads == 1:
        return None
    if cfg.policy_kind == "pi05":  # its expert call hooks a module all threads would share
        log.info("step_threads=%d applies to policy_kind=small; pi0.5's step runs in one thread", cfg.step_threads)
        return None
    if device.type != "cpu":
        log.info("step_threads=%d applies to CPU training; the step on %s runs in one thread", cfg.step_threads, device)
        return None
    log.info("training step split over %d threads", cfg.step_threads)
    return ShardedStep(policy, list(params.values()), cfg.step_threads, lambda: precision_autocast(precision, device))


def _rng_state(gen: torch.Generator) -> dict[str, Any]:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate(), "sampler": gen.get_state()}


def _set_rng_state(state: dict[str, Any], gen: torch.Generator) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    gen.set_state(state["sampler"])


# ----------------------------------------------------------------------------- the run
@torch.no_grad()
def validation_loss(policy: FlowPolicyBase, data: DemoBatches, batch_size: int, max_batches: int = 8) -> float | None:
    """Mean flow-matching loss on held-out demos with fixed noise (comparable across steps and runs)."""
    if len(data.val_idx) == 0:
        return None
    was = policy.training
    policy.eval()
    idx = data.val_idx[np.linspace(0, len(data.val_idx) - 1, min(len(data.val_idx), batch_size * max_batches)).astype(int)]
    losses = []
    with torch.random.fork_rng():
        torch.manual_seed(1234)
        for start in range(0, len(idx), batch_size):
            loss, _ = policy.loss(data.batch(idx[start : start + batch_size]))
            losses.append(float(loss))
    policy.train(was)
    return float(np.mean(losses))


def run_sft(
    cfg: SFTConfig, data_paths: list[str], out_dir: str | Path, resume: bool = False, stop_at: int | None = None
) -> dict[str, Any]:
    """Train, checkpoint and evaluate; returns the summary (final loss, success rate, checkpoint).

    ``stop_at``: leave after this step with a resumable checkpoint (a time-boxed slice of a run).
    """
    out = Path(out_dir)
    last = out / "checkpoints" / "last"
    if resume and not (last / TRAIN_STATE).is_file():
        raise SavlaError(f"cannot resume: '{last}' has no {TRAIN_STATE}; start without --resume")
    if not resume and (last / TRAIN_STATE).is_file():
        raise SavlaError(f"run folder '{out}' already holds a checkpoint; pass --resume or another --out")
    device = resolve_device(cfg.device)  # a bad device fails before the run folder is written
    if cfg.policy_kind == "pi05":
        require_pi05()  # no lerobot: say how to install it before the demos are read
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    random.seed(cfg.seed)

    warn_stale_demos(data_paths)
    arch = cfg.model()
    dataset = ChunkDataset(data_paths, horizon=arch.horizon, image_size=arch.image_size, tasks=cfg.tasks or None)
    stats = NormStats.load(Path(cfg.init_checkpoint) / STATS_FILE) if cfg.init_checkpoint else dataset.compute_stats()
    policy = build_policy(arch, stats).to(device)
    if cfg.init_checkpoint and not resume:
        new = init_from_checkpoint(policy, cfg.init_checkpoint)
        log.info("initialised from %s; %d new tensors keep their fresh init", cfg.init_checkpoint, len(new))
    data = DemoBatches(dataset, policy, data_paths, val_fraction=cfg.val_fraction, seed=cfg.seed, tasks=cfg.tasks,
                       cache_features=cfg.cache_features, feature_cache_dir=cfg.feature_cache_dir)
    env = demo_env(data_paths, arch.image_size)  # recorded in every checkpoint
    prepare_run_dir(out, cfg)  # only now: unreadable demos or checkpoints leave no run folder behind
    log.info("%d train / %d val steps from %d demos", len(data.train_idx), len(data.val_idx), dataset.num_episodes)
    trained = {id(p) for p in policy.sft_parameters()}  # the policy says what SFT trains; the names key the EMA
    params = {n: p for n, p in policy.named_parameters() if id(p) in trained}
    log.info("trainable parameters: %.2fM", sum(p.numel() for p in params.values()) / 1e6)
    decay = [p for n, p in params.items() if p.dim() >= 2]
    no_decay = [p for n, p in params.items() if p.dim() < 2]
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    opt = torch.optim.AdamW(groups, lr=cfg.lr, fused=True)  # one kernel per step, not ~10 ops per tensor
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_factor(cfg))
    ema = EMA(params, cfg.ema_decay) if cfg.ema_decay > 0 else None
    gen = torch.Generator().manual_seed(cfg.seed)
    with MetricsLogger(out) as metrics:  # closed on every way out, an exception included
        step = 0
        if not resume:
            metrics.truncate_after(-1)  # a fresh run in an old folder starts a fresh log
        if resume:
            step = _restore(last, policy, opt, sched, ema, gen)
            metrics.truncate_after(step)
            log.info("resumed from %s at step %d", last, step)
        eval_tasks = cfg.eval_tasks or sorted(set(dataset.tasks))
        precision = step_precision(cfg, device)
        log.info("training step precision: %s", precision)
        policy.cache_instructions(sorted(set(dataset.instructions)))  # filled in fp32, outside autocast
        shards = step_shards(cfg, policy, params, precision, device)

        policy.train()
        loss_avg = float("nan")
        val_logged: float | None = None  # the newest periodic validation loss
        window: list[float] = []
        window_start = time.perf_counter()  # wall clock of the current logging window (validation, checkpoints included)
        window_cpu = time.process_time()  # CPU seconds of this process (all threads), less sensitive to other jobs' load
        bar = tqdm(total=cfg.steps, initial=step, desc="sft", mininterval=30)
        try:
            end = min(cfg.steps, cfg.stop_after) if cfg.stop_after else cfg.steps
            while step < end:
                # ---- one optimiser step (split: this thread's own part at one intra-op thread, see step_shards)
                with contextlib.nullcontext() if shards is None else torch_threads(1):
                    batch = to_device(data.sample(cfg.batch_size, gen), device)
                    if shards is None:  # the whole batch in this thread
                        with precision_autocast(precision, device):
                            loss, _ = policy.loss(batch)
                        opt.zero_grad(set_to_none=True)
                        loss.backward()
                    else:  # row shards in the step's threads; the summed gradients land in .grad
                        loss = shards.gradients(batch)
                    gnorm = torch.nn.utils.clip_grad_norm_(params.values(), cfg.grad_clip if cfg.grad_clip > 0 else float("inf"),
                                                           foreach=True)
                    opt.step()
                    sched.step()
                    if ema is not None:
                        ema.update(params)
                step += 1
                bar.update(1)
                window.append(loss.item())
                # ---- logging, validation, evaluation, checkpoints
                if step % cfg.log_every == 0:
                    loss_avg = float(np.mean(window))
                    now, cpu = time.perf_counter(), time.process_time()
                    metrics.log(step, {"train/loss": loss_avg, "train/grad_norm": float(gnorm), "train/lr": sched.get_last_lr()[0],
                                       "time/steps_per_s": len(window) / (now - window_start),
                                       "time/cpu_s_per_step": (cpu - window_cpu) / len(window)})
                    window.clear()
                    window_start, window_cpu = now, cpu
                    bar.set_postfix(loss=f"{loss_avg:.4f}")
                if cfg.val_every and step % cfg.val_every == 0:
                    val_logged = _with_ema(ema, params, lambda: _log_val(policy, data, cfg, metrics, step))
                if cfg.eval_every and step % cfg.eval_every == 0 and step < cfg.steps:
                    res = _with_ema(ema, params, lambda: evaluate_success(policy, eval_tasks, cfg.eval_episodes, max_steps=cfg.eval_max_steps))
                    metrics.log(step, {"eval/success_rate": res.success_rate, "eval/episodes": res.episodes})
                if step % cfg.ckpt_every == 0 or step == end or step == stop_at:
                    _save_resumable(last, policy, opt, sched, ema, gen, step, env)
                if step == stop_at:
                    break
        finally:
            bar.close()
            if shards is not None:
                shards.close()
        if step < end:
            return {"final_loss": float(np.mean(window)) if window else loss_avg, "steps": step, "checkpoint": str(last)}

        # ---- final policy (EMA weights) and evaluation
        if window:
            loss_avg = float(np.mean(window))
        if ema is not None:
            ema.swap(params)
        final = save_policy(policy, out / "checkpoints" / "final", env=env)
        summary: dict[str, Any] = {"final_loss": loss_avg, "steps": step, "checkpoint": str(final)}
        # a validation of this very step (same EMA weights, same fixed noise) is logged once, not twice
        val = val_logged if cfg.val_every and step % cfg.val_every == 0 else None
        if val is None:
            val = validation_loss(policy, data, cfg.batch_size)
            if val is not None:
                metrics.log(step, {"val/loss": val})
        if val is not None:
            summary["val_loss"] = val
        if cfg.final_eval_episodes > 0:
            res = evaluate_success(load_policy(final, device), eval_tasks, cfg.final_eval_episodes, max_steps=cfg.eval_max_steps)
            summary.update(success_rate=res.success_rate, eval_episodes=res.episodes, per_task=res.to_dict()["per_task"])
            metrics.log(step, {"eval/success_rate": res.success_rate, "eval/episodes": res.episodes})
        if ema is not None:
            ema.swap(params)
        return summary


def _with_ema(ema: EMA | None, params: dict[str, torch.nn.Parameter], fn):  # noqa: ANN001, ANN202
    if ema is None:
        return fn()
    ema.swap(params)
    try:
        return fn()
    finally:
        ema.swap(params)


def _log_val(policy: FlowPolicyBase, data: DemoBatches, cfg: SFTConfig, metrics: MetricsLogger, step: int) -> float | None:
    val = validation_loss(policy, data, cfg.batch_size)
    if val is not None:
        metrics.log(step, {"val/loss": val})
    return val


def _save_resumable(path: Path, policy, opt, sched, ema, gen, step: int, env: EnvConfig) -> None:  # noqa: ANN001
    buf = io.BytesIO()
    torch.save(
        {
            "step": step,
            "optimizer": opt.state_dict(),
            "scheduler": sched.state_dict(),
            "ema": None if ema is None else ema.shadow,
            "rng": _rng_state(gen),
        },
        buf,
    )
    save_policy(policy, path, extra_files={TRAIN_STATE: buf.getvalue()}, env=env)


def _restore(path: Path, policy, opt, sched, ema, gen) -> int:  # noqa: ANN001

    try:
        state = torch.load(path / TRAIN_STATE, map_location="cpu", weights_only=False)
    except (OSError, RuntimeError, EOFError) as exc:
        raise SavlaError(f"cannot resume: '{path / TRAIN_STATE}' is corrupt ({exc}); start a new run") from None
    load_weights_strict(policy, load_file(str(path / "model.safetensors")), str(path))
    check_same_spatial(policy, path)
    opt.load_state_dict(state["optimizer"])
    sched.load_state_dict(state["scheduler"])
    if ema is not None:
        if state["ema"] is None:
            raise SavlaError("cannot resume: the checkpoint was trained without EMA; set ema_decay=0")
        ema.shadow = {k: v.to(ema.shadow[k].device, copy=True) for k, v in state["ema"].items()}
    _set_rng_state(state["rng"], gen)
    return int(state["step"])
