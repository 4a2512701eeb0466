"""The RL run (``savla train rl``): PPO iterations, read top to bottom.

Every step of an iteration is one call into the module that owns it:

* rollout -- ``collector.collect(it)``: chunk-level transitions from fresh episodes, prefix features
  cached (:mod:`savla.rl.rollout`; env workers :mod:`savla.rl.chunk_env`, chains :mod:`savla.rl.chain`);
* advantages -- ``buffer.finish(gamma, gae_lambda, advantage)``: GAE or group-relative
  (:mod:`savla.rl.buffer` over :mod:`savla.rl.advantages`);
* update -- ``ppo.update(data, it, generator)``: the clipped loss over shuffled minibatches
  (:mod:`savla.rl.ppo`; the chain's log-probs from :mod:`savla.rl.chain`);
* log -- ``logger.log(it, metrics)`` (:mod:`savla.utils.run_dir`);
* checkpoint -- ``save_rl_checkpoint(...)``, then ``update_best(...)``: the best checkpoint by the
  training plays since the previous one (:mod:`savla.rl.checkpoint`).

Where the rollout and the update run (in this process, Ray actors, DDP learners) is the engine's
business (:mod:`savla.rl.engines`): ``build`` asks it for a collector and a learner with the
interfaces above. Setup helpers come first (what the run plays, fresh start or resume, the parts),
then :func:`train_iteration`, then the loop :func:`train_rl`, then its logging helpers.

With ``engine.overlap_update`` the update of iteration k runs in a background thread while
iteration k+1's rollout plays with an acting copy of the trained parts (:mod:`savla.rl.overlap`,
:func:`overlapped_iteration`); the pipeline drains at checkpoint iterations.

A resumed run restores weights, optimisers, every RNG and the env seed counter from the newest
checkpoint, truncates the metrics log back to it and re-plays the following iterations exactly as
an uninterrupted run would (iterations start on fresh episodes, see :mod:`savla.rl.rollout`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from savla import config as config_lib
from savla.envs import episode_specs, list_tasks, parse_perturb
from savla.envs import EnvConfig, make_env
from savla.envs.eval_sets import make_eval_set
from savla.errors import LearnerLost, SavlaError
from savla.models.checkpoint import load_policy, read_env_config
from savla.models.noise import ExplorationNoise
from savla.models.value import ValueHead
from savla.rl.checkpoint import (
    PLAY_SCORE,
    latest_checkpoint,
    load_head,
    load_rl_checkpoint,
    resumed_best,
    save_rl_checkpoint,
    set_global_rng_state,
    update_best,
    window_score,
)
from savla.rl.config import RLConfig
from savla.rl.demo_loss import DemoFlowLoss
from savla.rl.engines import make_collector, make_learner
from savla.rl.overlap import ActingCopy, UpdateOverlap
from savla.rl.ppo import reference_policy
from savla.rl.rollout import RolloutCollector, RolloutConfig, partition_specs
from savla.utils.atomic import atomic_write_text
from savla.utils.cpu_time import tree_cpu_s
from savla.utils.device import resolve_device
from savla.utils.run_dir import MetricsLogger, prepare_run_dir

log = logging.getLogger(__name__)


# ====================================================================== setup: what the run plays
# Keys a resumed run may change: none of them moves what the run computes (no schedule is measured in
# ``iterations``), so a run extended on resume trains as if it had been started with the new length.
RESUME_OVERRIDES = ("iterations", "checkpoint_every", "keep_checkpoints", "tensorboard")


def resolve_config(preset: str | Path | None, overrides: list[str], out: Path, resume: bool) -> RLConfig:
    """The run's config: on resume the one saved in the run folder, where only the keys of
    :data:`RESUME_OVERRIDES` may be overridden (``iterations=480`` extends a finished run)."""
    if resume:
        saved = out / "config.yaml"
        if not saved.is_file():
            raise SavlaError(f"'{out}' has no config.yaml; it is not an RL run folder")
        changed = sorted({o.split("=", 1)[0].strip() for o in overrides} - set(RESUME_OVERRIDES))
        if changed:
            raise SavlaError(f"--resume continues the saved config; '{changed[0]}' cannot change on resume "
                             f"(only {', '.join(RESUME_OVERRIDES)} can): start a new run for other settings")
        data = config_lib.load_yaml(saved)
        if isinstance(data.get("rollout"), dict):  # runs saved while the rollout had its own copy of the image size
            data["rollout"].pop("image_size", None)
        return config_lib.resolve(RLConfig, diffs=[data], overrides=overrides)
    return config_lib.resolve(RLConfig, preset, overrides)


def training_specs(cfg: RolloutConfig) -> list[Any]:
    """The few-shot training set: ``train_subset`` samples per (task, perturbation) cell, each one
    fixed start when ``pin_starts``."""
    specs = _drawn_training_specs(cfg)
    return [s.pinned() for s in specs] if cfg.pin_starts else specs


def _drawn_training_specs(cfg: RolloutConfig) -> list[Any]:
    if cfg.suite != "tabletop":  # LIBERO: perturbed episodes are LIBERO-PLUS tasks
        cells = [("none", 0) if c in ("none", "") else parse_perturb(c) for c in cfg.perturb]
        return episode_specs(cfg.suite, list(cfg.tasks), cells, cfg.train_subset, cfg.subset_seed)
    tasks = list(cfg.tasks) or list_tasks()
    unknown = sorted(set(tasks) - set(list_tasks()))
    if unknown:
        raise SavlaError(f"unknown training task '{unknown[0]}'; see `savla envs list`")
    specs: list[Any] = []
    for cell in cfg.perturb:
        if cell in ("none", ""):
            specs += make_eval_set(tasks, ["none"], [], cfg.train_subset, cfg.subset_seed)
        else:
            family, level = parse_perturb(cell)
            specs += make_eval_set(tasks, [family], [level], cfg.train_subset, cfg.subset_seed)
    if not specs:
        raise SavlaError("the training set is empty; set rollout.perturb to at least one cell (e.g. [none])")
    return specs


def rollout_env(cfg: RolloutConfig, policy_env: EnvConfig) -> EnvConfig:
    """The settings of every env the rollout plays: what the policy observes (image size, depth,
    camera parameters) from its checkpoint, the suite, step limit and renderer from ``cfg``."""
    return policy_env.replace(suite=cfg.suite, max_steps=cfg.max_steps, fast_render=cfg.fast_render, video_size=None)


def episode_steps(env: EnvConfig, task: str) -> int:
    """The episode step limit (from the settings, else the env's default)."""
    if env.max_steps is not None:
        return env.max_steps

    probe = make_env(task, env)
    try:
        steps = getattr(probe.unwrapped, "max_steps", None) or getattr(probe.spec, "max_episode_steps", None)
    finally:
        probe.close()
    if not steps:
        raise SavlaError("the env has no step limit; set rollout.max_steps or rollout.chunks_per_iter")
    return int(steps)


def check_groups(cfg: RolloutConfig, specs: list[Any], episode_steps: int, n_exec: int) -> None:
    """``ppo.advantage=group`` scores whole first episodes of starts played by >= 2 workers: say
    which setting to change when the rollout cannot give that."""
    chunks = cfg.chunks_per_iter or math.ceil(episode_steps / n_exec)
    if chunks * n_exec < episode_steps:
        raise SavlaError(f"ppo.advantage=group scores whole episodes: rollout.chunks_per_iter={cfg.chunks_per_iter} covers "
                         f"{chunks * n_exec} of {episode_steps} steps; set it to 0 (one full episode)")
    shared = Counter(tuple(p) for p in partition_specs(specs, cfg.num_envs, cfg.start_pool))
    if min(shared.values()) < 2:
        cells = len({(s.task, s.family, s.level) for s in specs})
        raise SavlaError(f"ppo.advantage=group needs >= 2 workers per training cell ({cells} cells, rollout.num_envs="
                         f"{cfg.num_envs}); set rollout.num_envs to a multiple of {cells}, at least {2 * cells}")


# ====================================================================== setup: the run's parts
@dataclass
class RLParts:
    """Everything one run holds (built fresh or from a checkpoint)."""

    policy: Any
    noise: ExplorationNoise
    value: ValueHead
    ppo: Any  # savla.rl.ppo.PPO, or RemoteLearners (engine.num_learners >= 1) with its interface
    collector: RolloutCollector
    update_gen: torch.Generator
    reference: Any = None  # the frozen starting policy that ppo.ref_kl_coef anchors to (None: off)
    overlap: UpdateOverlap | None = None  # engine.overlap_update: the update thread and the collector's acting copy

    def heads(self) -> dict[str, torch.nn.Module]:
        """What a checkpoint stores beside the policy: the noise and value heads (and the anchor's expert)."""
        out: dict[str, torch.nn.Module] = {"noise": self.noise, "value": self.value}
        if self.reference is not None:
            out["reference"] = self.reference.expert
        return out


def build(cfg: RLConfig, policy: Any, specs: list[Any], steps_per_episode: int, env: EnvConfig) -> RLParts:
    """Heads, optimisers, vector env (of ``env``), reward and collector around a loaded policy."""
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)
    policy.to(cfg.device)
    policy.freeze_for_rl()
    policy.eval()
    noise = ExplorationNoise(cfg.noise, policy.feature_width, int(policy.cfg.action_dim)).to(cfg.device)  # reads expert features
    value = ValueHead(policy.pooled_width, cfg.value).to(cfg.device)  # reads the pooled prefix
    # the anchor's starting point; a resumed run loads the saved one over it (_load_heads)
    reference = reference_policy(policy) if cfg.ppo.ref_kl_coef > 0 else None
    demo_loss = DemoFlowLoss(cfg.demo_loss, policy) if cfg.demo_loss.enabled else None
    ppo = make_learner(cfg, policy, noise, value, reference, demo_loss)  # engine.num_learners: in this process or learner actors
    acting = ActingCopy(policy, noise, value) if cfg.engine.overlap_update else None
    # what the collector acts with: the acting copy beside a running update, else the learner's own parts
    actor = (acting.policy, acting.noise, acting.value) if acting else (policy, noise, value)
    try:
        collector = make_collector(cfg, *actor, specs, steps_per_episode, env)  # engine: local | ray
    except BaseException:
        _close_learner(ppo)  # learner actors (and their Ray cluster) must not outlive a failed set-up
        raise
    # beside the rollout the update (and this thread between rollouts) takes the rollout's thread count:
    # torch.set_num_threads also sets MKL's one process-wide count, so two counts would change each
    # other's matmuls at moments that depend on timing
    overlap = UpdateOverlap(acting, collector.inference_threads) if acting else None
    if overlap:
        torch.set_num_threads(overlap.update_threads)
    update_gen = torch.Generator().manual_seed(cfg.seed + 1)
    return RLParts(policy, noise, value, ppo, collector, update_gen, reference, overlap)


def _close_learner(ppo: Any) -> None:
    if hasattr(ppo, "close"):  # RemoteLearners own actors; the in-process PPO owns nothing to close
        ppo.close()


def close_parts(parts: RLParts) -> None:
    """Stop the update thread, the collector's env workers and the learner's actors (the learner
    even if the collector fails to close)."""
    try:
        if parts.overlap is not None:
            parts.overlap.close()
        parts.collector.close()
    finally:
        _close_learner(parts.ppo)


@dataclass
class RunStart:
    """Where a run starts: its policy (from ``--init`` or the newest checkpoint) and what it plays."""

    policy: Any
    env: EnvConfig
    """The settings of every env the rollout plays (:func:`rollout_env`)."""
    specs: list[Any]
    """The training episodes (:func:`training_specs`)."""
    steps_per_episode: int | None
    """Env steps one iteration's rollout covers per worker."""
    iteration: int = 0
    """The first iteration to play."""
    checkpoint: Path | None = None
    """The checkpoint resumed from (None on a fresh run)."""
    heads: dict[str, torch.Tensor] | None = None
    """The resumed noise and value heads' weights."""
    state: dict[str, Any] | None = None
    """The resumed trainer state (optimisers, RNGs, collector; see :func:`_trainer_state`)."""


def start_run(cfg: RLConfig, saved_cfg: RLConfig, init: str | Path | None, out: Path, resume: bool) -> RunStart:
    """Load the policy (``init`` or, resuming, the newest checkpoint in ``out``), check the settings
    against it, and write the run folder of a fresh run. Bad input fails before anything is written."""
    ckpt_root = out / "checkpoints"
    specs = training_specs(cfg.rollout)  # bad tasks / cells fail before anything is written
    start, ckpt, heads, state = 0, None, None, None
    if resume:
        ckpt = latest_checkpoint(ckpt_root)
        if ckpt is None:
            raise SavlaError(f"nothing to resume in '{out}' (no checkpoints/latest); run without --resume")
        policy, heads, state, start = load_rl_checkpoint(ckpt, device=cfg.device)
        if cfg.iterations < start:
            raise SavlaError(f"the run in '{out}' has done {start} iterations, more than iterations={cfg.iterations}; "
                             f"resume with iterations >= {start} (or without the override)")
        policy_env = read_env_config(ckpt)
        log.info("resuming from %s (iteration %d)", ckpt, start)
    else:
        if init is None:
            raise SavlaError("pass --init SFT_CHECKPOINT_DIR (a folder written by `savla train sft`)")
        if latest_checkpoint(ckpt_root) is not None:
            raise SavlaError(f"'{out}' already holds an RL run; pass --resume to continue it or pick another --out")
        policy = load_policy(init, device=cfg.device)
        policy_env = read_env_config(init)
    policy.set_n_exec(cfg.rollout.n_exec)  # before anything sizes itself by it (chunk envs, PPO, discount)
    env = rollout_env(cfg.rollout, policy_env)
    n_exec = int(policy.cfg.n_exec)
    needs_length = cfg.ppo.advantage == "group" or not cfg.rollout.chunks_per_iter
    full_episode = episode_steps(env, specs[0].task) if needs_length else None  # builds an env once, at most
    if cfg.ppo.advantage == "group":  # against the episode's own length, not the rollout's
        check_groups(cfg.rollout, specs, full_episode, n_exec)
    if not resume:
        prepare_run_dir(out, saved_cfg)
    else:  # the run folder documents the length it now runs to (RESUME_OVERRIDES)
        atomic_write_text(out / "config.yaml", config_lib.dumps(saved_cfg))
    steps = cfg.rollout.chunks_per_iter * n_exec if cfg.rollout.chunks_per_iter else full_episode
    return RunStart(policy, env, specs, steps, start, ckpt, heads, state)


def _load_heads(parts: RLParts, heads: dict[str, torch.Tensor]) -> None:
    for name, module in parts.heads().items():
        if name == "reference" and not any(k.startswith("reference.") for k in heads):
            raise SavlaError("this checkpoint was written without ppo.ref_kl_coef, so it holds no starting policy to "
                             "anchor to; resume with ppo.ref_kl_coef=0, or start a new run")
        load_head(module, heads, name)


def _load_trainer_state(parts: RLParts, state: dict[str, Any]) -> None:
    """Optimisers, the collector's RNGs and episode counter, the update's generator, the global RNGs;
    the acting copy (``engine.overlap_update``) takes the loaded weights, as it does after an update."""
    parts.ppo.load_state_dict(state["ppo"])
    parts.collector.load_state_dict(state["collector"])
    parts.update_gen.set_state(state["update_gen"])
    set_global_rng_state(state["global_rng"])
    if parts.overlap is not None:
        parts.overlap.acting.sync()


def _trainer_state(parts: RLParts) -> dict[str, Any]:
    return {"ppo": parts.ppo.state_dict(), "collector": parts.collector.state_dict(), "update_gen": parts.update_gen.get_state()}


def rewind(parts: RLParts, ckpt: Path, device: str, logger: MetricsLogger) -> int:
    """Put a running run back at checkpoint ``ckpt`` (weights, heads, optimisers, every RNG, the
    collector's episode counter), restart its learner actors, drop the metrics logged after it;
    returns the iteration to play next. Iterations replay as an uninterrupted run plays them."""
    policy, heads, state, done = load_rl_checkpoint(ckpt, device=device)
    parts.policy.load_state_dict(policy.state_dict())
    parts.policy.spatial_source = policy.spatial_source  # restarted actors read the encoder from a checkpoint that exists
    _load_heads(parts, heads)
    if hasattr(parts.ppo, "restart"):
        parts.ppo.restart()
    _load_trainer_state(parts, state)
    logger.truncate_after(done - 1)
    return done


def recover(err: LearnerLost, parts: RLParts, cfg: RLConfig, out: Path, logger: MetricsLogger, recoveries: int) -> int:
    """After a lost learner: rewind to the newest checkpoint and return the iteration to play next,
    or stop the run when there is none or ``engine.max_restarts`` is spent."""
    ckpt = latest_checkpoint(out / "checkpoints")
    if ckpt is None or recoveries > cfg.engine.max_restarts:
        raise SavlaError(f"{err}; no checkpoint to rewind to or engine.max_restarts spent: "
                         f"fix the cause, then `savla train rl --out {out} --resume`") from err
    log.warning("%s; rewinding to %s (%d/%d)", err, ckpt, recoveries, cfg.engine.max_restarts)
    return rewind(parts, ckpt, cfg.device, logger)


# ====================================================================== one iteration
def train_iteration(collector: Any, ppo: Any, iteration: int, generator: torch.Generator) -> dict[str, float]:
    """One PPO iteration: rollout -> advantages -> update. ``iteration`` is SCAN's training step k.

    Wall times: ``time/rollout_s`` (with ``time/env_wait_s`` and ``time/policy_s``) from the
    collector, ``time/advantages_s`` and ``time/update_s`` (the epochs of minibatch steps) here.
    """
    # ---- rollout: chunk-level transitions from the vector env, prefix features cached
    buffer, rollout_stats = collector.collect(iteration)
    # ---- advantages: chunk-level GAE (truncation bootstrapped, termination not), or group-relative
    t0 = time.perf_counter()
    data = buffer.finish(ppo.cfg.gamma, ppo.cfg.gae_lambda, ppo.cfg.advantage)
    t1 = time.perf_counter()
    # ---- loss + update: minibatches over the cached prefixes
    train_stats = ppo.update(data, train_step=iteration, generator=generator)
    t2 = time.perf_counter()
    return {**rollout_stats, **train_stats, **_data_stats(data), "time/advantages_s": t1 - t0, "time/update_s": t2 - t1}


Rollout = tuple[Any, dict[str, float]]  # a collector's (buffer, rollout metrics)


def overlapped_iteration(collector: Any, ppo: Any, iteration: int, generator: torch.Generator, overlap: UpdateOverlap,
                         ahead: Rollout | None, play_next: bool) -> tuple[dict[str, float], Rollout | None]:
    """One PPO iteration with ``engine.overlap_update``: its update runs in the update thread while
    the next iteration's rollout plays here with the acting copy (the weights of before this update).

    ``ahead``: this iteration's rollout if it was played beside the previous update (else it plays
    now, with the acting copy at the learner's current weights). ``play_next`` False drains the
    pipeline (checkpoint iterations, the last): the next rollout then waits for this update.
    Returns the iteration's metrics, as :func:`train_iteration`'s, and the next iteration's
    rollout (None when drained). Extra wall times: ``time/next_rollout_s`` (the rollout played
    beside the update), ``time/update_overlap_s`` (seconds both ran), ``time/rollout_ahead`` (1 when
    this iteration's ``time/rollout_s`` was spent in the previous iteration).
    """
    # ---- rollout: played beside the previous update, or now
    buffer, rollout_stats = ahead if ahead is not None else collector.collect(iteration)
    # ---- advantages
    t0 = time.perf_counter()
    data = buffer.finish(ppo.cfg.gamma, ppo.cfg.gae_lambda, ppo.cfg.advantage)
    t1 = time.perf_counter()
    # ---- update (the learner's parts, update thread) beside the next rollout (the acting copy, here)
    side = overlap.run(lambda: ppo.update(data, train_step=iteration, generator=generator),
                       (lambda: collector.collect(iteration + 1)) if play_next else None)
    times = {"time/advantages_s": t1 - t0, "time/update_s": side.update_s, "time/next_rollout_s": side.rollout_s,
             "time/update_overlap_s": side.overlap_s, "time/rollout_ahead": float(ahead is not None)}
    return {**rollout_stats, **side.train_stats, **_data_stats(data), **times}, side.rollout


def _data_stats(data: Any) -> dict[str, float]:
    return {"train/advantage_mean": float(data.advantages.mean()), "train/return_mean": float(data.returns.mean())}


def checkpoint_due(done: int, cfg: RLConfig) -> bool:
    """Whether a checkpoint follows the iteration that brings the run to ``done`` iterations."""
    return done % cfg.checkpoint_every == 0 or done >= cfg.iterations


def drains(iteration: int, cfg: RLConfig) -> bool:
    """Whether ``engine.overlap_update`` plays no rollout beside iteration ``iteration``'s update: after
    it a checkpoint may be written, and a checkpoint must hold no rollout played ahead, so a resumed
    run plays the next one just as the uninterrupted run did."""
    return checkpoint_due(iteration + 1, cfg)


# ====================================================================== the loop
def train_rl(cfg: RLConfig, init: str | Path | None, out: str | Path, resume: bool = False) -> dict[str, Any]:
    """Run (or resume) RL fine-tuning into ``out``; returns final metrics and the checkpoint path.

    Besides the newest checkpoint it keeps the best one (``checkpoints/best.json``): the checkpoint
    whose training plays since the previous one (``rollout/start_success_rate``, the iterations of
    its window) succeeded most; the result names it as ``best_checkpoint`` with its iteration and
    score. Its choice uses training plays only, never an evaluation.

    Besides the stage times of :func:`train_iteration`, every iteration logs
    ``time/iteration_s``: the wall time since the previous iteration's metrics were computed, so it
    holds that iteration's logging and checkpoint too, and the iterations' times add up to the run
    less its start-up and the last checkpoint. ``time/env_steps_per_s_total`` is the iteration's
    env steps over it; the first iteration of a process also logs ``time/startup_s`` (from this
    call to its start: loading, building the envs, the collector's and the learner's set-up).
    """
    called = time.perf_counter()
    out = Path(out)
    ckpt_root = out / "checkpoints"
    saved_cfg, cfg = cfg, dataclasses.replace(cfg, device=str(resolve_device(cfg.device)))  # the run folder keeps `auto`
    # ---- setup: policy, heads, optimisers, collector (and the resumed state)
    run = start_run(cfg, saved_cfg, init, out, resume)
    parts = build(cfg, run.policy, run.specs, run.steps_per_episode, run.env)
    try:
        if run.state is not None:
            _load_heads(parts, run.heads)
            _load_trainer_state(parts, run.state)
    except BaseException:
        close_parts(parts)  # env workers and actors of a run that cannot resume
        raise
    logger = MetricsLogger(out, tensorboard=cfg.tensorboard)
    logger.truncate_after(run.iteration - 1)  # drop lines of iterations after the checkpoint (or of a run killed before its first)
    ckpt_path = run.checkpoint
    metrics: dict[str, float] = json.loads((ckpt_path / "state.json").read_text()).get("metrics", {}) if ckpt_path else {}
    recoveries = nonfinite_streak = 0
    best = resumed_best(ckpt_root, ckpt_path)  # the checkpoint whose window of training plays succeeded most
    window: list[float] = []  # play success of each iteration since the last checkpoint (a resume starts at one)
    bar = tqdm(total=cfg.iterations, initial=run.iteration, desc="rl", unit="it", mininterval=10)
    mark, cpu_mark = time.perf_counter(), tree_cpu_s()  # where the next iteration's wall and CPU time start
    startup: float | None = mark - called
    try:
        it = run.iteration
        ahead: Rollout | None = None  # engine.overlap_update: the next iteration's rollout, played beside this update
        while it < cfg.iterations:
            # ---- rollout -> advantages -> update
            try:
                if parts.overlap is None:
                    metrics = train_iteration(parts.collector, parts.ppo, it, parts.update_gen)
                else:
                    metrics, ahead = overlapped_iteration(parts.collector, parts.ppo, it, parts.update_gen, parts.overlap,
                                                          ahead, play_next=not drains(it, cfg))
            except LearnerLost as err:
                recoveries += 1
                it, ahead, window = recover(err, parts, cfg, out, logger, recoveries), None, []
                mark, cpu_mark = time.perf_counter(), tree_cpu_s()
                continue
            # ---- log
            now, cpu_now = time.perf_counter(), tree_cpu_s()
            metrics.update(iteration_times(metrics, now - mark, startup, cpu_now - cpu_mark))
            mark, cpu_mark, startup = now, cpu_now, None
            logger.log(it, metrics)
            report(it, metrics, bar)
            # the best checkpoint is chosen on the cells' own starts: plays of a curriculum's easier ones do not count
            ramping = metrics.get("rollout/curriculum_scale", 1.0) < 1.0
            window.append(math.nan if ramping else float(metrics.get(PLAY_SCORE, math.nan)))
            it += 1
            # ---- checkpoint: never of an iteration whose every update was skipped as non-finite
            learnt = metrics.get("train/minibatches", 1.0) > 0 or not metrics.get("train/nonfinite_skipped", 0.0)
            nonfinite_streak = 0 if learnt else nonfinite_streak + 1
            if nonfinite_streak >= cfg.max_nonfinite_iterations:
                raise SavlaError(nonfinite_message(nonfinite_streak, latest_checkpoint(ckpt_root), out))
            if learnt and checkpoint_due(it, cfg):
                score = window_score(window)
                ckpt_path = save_rl_checkpoint(
                    ckpt_root, it, parts.policy, parts.heads(),
                    _trainer_state(parts), _public(metrics), cfg.keep_checkpoints, run.env,
                    protect=best["name"] if best else None, window=score,
                )
                best, window = update_best(ckpt_root, ckpt_path, it, score), []
    finally:
        bar.close()
        logger.close()
        close_parts(parts)
    chosen = {"best_checkpoint": str(ckpt_root / best["name"]), "best_iteration": best["iteration"],
              "best_play_success": best["score"]} if best else {}
    return {"iterations": cfg.iterations, "checkpoint": str(ckpt_path) if ckpt_path else None, **chosen, **_public(metrics)}


# ====================================================================== logging
def report(it: int, metrics: dict[str, float], bar: tqdm) -> None:
    """The iteration's log line and progress bar."""
    log.info("%s", iteration_line(it, metrics))
    bar.update(1)
    bar.set_postfix(success=f"{metrics.get('rollout/start_success_rate', math.nan):.2f}",
                    ret=f"{metrics.get('rollout/return_mean', math.nan):.2f}", refresh=False)


def iteration_line(it: int, metrics: dict[str, float]) -> str:
    """The log line of one iteration; a rollout in which no episode ended says so instead of 'nan'."""
    episodes = int(metrics.get("rollout/episodes", 0))
    if episodes:
        # success of every worker's first episode (one per start) first: the all-episodes rate counts a
        # start that succeeds early several times in one iteration, so it reads higher than evaluations
        start = metrics.get("rollout/start_success_rate", math.nan)
        line = f"iter {it} " + (f"start success {start:.3f}, " if not math.isnan(start) else "")
        line += (f"success {metrics['rollout/success_rate']:.3f} return {metrics['rollout/return_mean']:.3f} "
                 f"({episodes} episodes)")
    else:
        line = f"iter {it} no episode ended, success seen {metrics.get('rollout/success_any', 0.0):.3f}"  # e.g. chunks_per_iter short of one
    if metrics.get("rollout/dropped_episodes"):
        line += f" dropped {int(metrics['rollout/dropped_episodes'])}"
    if "train/approx_kl" in metrics:
        line += f" kl {metrics['train/approx_kl']:.4f}"
    if metrics.get("train/nonfinite_skipped"):
        line += f" skipped {int(metrics['train/nonfinite_skipped'])} non-finite updates"
    return line


def nonfinite_message(streak: int, checkpoint: Path | None, out: Path) -> str:
    """The one-line error that stops a run whose updates keep coming out non-finite."""
    head = f"{streak} iterations in a row had a non-finite loss or gradient in every PPO minibatch (all skipped)"
    if checkpoint is None:
        return f"{head}, before any checkpoint was written; fix the cause (e.g. a lower ppo.lr_policy) and start again"
    return (f"{head}; the last good checkpoint is {checkpoint}: fix the cause (e.g. a lower ppo.lr_policy in "
            f"{out / 'config.yaml'}), then `savla train rl --out {out} --resume`")


def iteration_times(metrics: dict[str, float], wall: float, startup: float | None, cpu: float | None = None) -> dict[str, float]:
    """``time/*`` keys of one iteration of ``wall`` seconds: its end-to-end env rate and the part
    spent outside the rollout and the update (advantages, logging, checkpoint, bookkeeping; with
    ``engine.overlap_update``, outside the stretches of rollout and update this iteration played).

    ``cpu``: CPU seconds the trainer and its env workers spent in the same span
    (:func:`savla.utils.cpu_time.tree_cpu_s`), logged as ``time/cpu_s`` and per env step as
    ``time/cpu_ms_per_step``: what other jobs on the machine disturb much less than wall time.
    """
    steps = metrics.get("rollout/env_steps", 0.0)
    # engine.overlap_update: the rollout may have played in the previous iteration, the next one beside the update
    rollout_here = 0.0 if metrics.get("time/rollout_ahead") else metrics.get("time/rollout_s", 0.0)
    next_alone = metrics.get("time/next_rollout_s", 0.0) - metrics.get("time/update_overlap_s", 0.0)  # not under the update
    out = {"time/iteration_s": wall,
           "time/other_s": wall - rollout_here - metrics.get("time/update_s", 0.0) - next_alone,
           "time/env_steps_per_s_total": steps / max(wall, 1e-9)}
    if cpu is not None:
        out["time/cpu_s"] = cpu
        out["time/cpu_ms_per_step"] = 1e3 * cpu / max(steps, 1.0)
    if startup is not None:
        out["time/startup_s"] = startup
    return out


def _public(metrics: dict[str, float]) -> dict[str, float]:
    keep = ("rollout/success_rate", "rollout/success_any", "rollout/return_mean", "rollout/episodes", "rollout/dropped_episodes",
            "train/approx_kl", "train/clipfrac", "noise/std_mean")
    def clean(v: Any) -> Any:
        return None if v is None or (isinstance(v, float) and math.isnan(v)) else v  # NaN is not JSON

    return {k: clean(metrics[k]) for k in keep if k in metrics}
