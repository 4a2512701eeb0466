"""Chunk-level rollouts from a vector env with batched policy inference (one call per chunk).

Every iteration starts all workers on fresh episodes, so an iteration depends only on the saved
state (weights, optimisers, RNGs, episode counter): that is what makes ``--resume`` exact. Per chunk
step: encode the batched observations once (frozen prefix, cached in the buffer), sample one chain
per env, execute its first ``n_exec`` actions in one worker call (:mod:`savla.rl.chunk_env`). A
worker whose episode ends mid-chunk stops there and is reset at the chunk boundary (autoreset
off), so every episode starts on a fresh chunk. The chunk reward is the sum of its executed
step rewards; a time-limit end (or the end of the rollout) is bootstrapped with V(final obs).
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple

import numpy as np
import torch

from savla.config import check_choice
from savla.envs import SUITES
from savla.models.noise import ExplorationNoise
from savla.models.value import ValueHead
from savla.rewards import PHASE_NAMES
from savla.rl.buffer import RolloutBuffer
from savla.rl.chain import StochasticSteps, sample_chain, time_grid
from savla.rl.curriculum import CurriculumConfig
from savla.utils.device import cpu_has_native_bf16
from savla.utils.threads import torch_threads

log = logging.getLogger(__name__)


@dataclass
class RolloutConfig:
    """Which episodes the workers play and how long an iteration's rollout is."""

    suite: str = "tabletop"
    """Env suite (``savla envs list``): tabletop or a LIBERO suite such as libero_spatial."""
    tasks: list[str] = field(default_factory=list)
    """Training tasks; empty = every task of the suite (LIBERO: also LIBERO-PLUS names, or few_shot)."""
    perturb: list[str] = field(default_factory=lambda: ["none", "camera:3", "robot_init:3", "layout:3"])
    """Perturbation cells ``family:level`` (``none`` = unperturbed) the training episodes come from."""
    train_subset: int = 3
    """Few-shot training set: this many samples per (task, perturbation) cell."""
    subset_seed: int = 12345
    """Seed of the training subset (kept apart from evaluation sets' seeds)."""
    pin_starts: bool = True
    """Each training episode is one fixed initial state (layout and robot jitter pinned by its
    sample), replayed by every play and by the few-shot evaluation; False: every play draws a fresh
    layout around the episode's perturbation (the subset fixes only the perturbation samples)."""
    grouped_starts: bool = False
    """At the start of every iteration, workers with the same episode pool start the same episode
    (entry ``iteration mod pool size``): their plays form the groups of ``ppo.advantage=group``."""
    start_sampling: Literal["uniform", "failures"] = "uniform"
    """Which episode of its pool a worker plays next. uniform: any, alike. failures: weighted by
    ``start_floor + 1 - s``, where ``s`` is a running estimate of that start's success over its
    finished plays, so the plays go where the policy still fails; a start that is solved keeps
    ``start_floor`` of the weight, so it is still played and a regression on it is still seen.
    Unplayed starts count as failing (s = 0), so the first iterations sample uniformly."""
    start_pool: Literal["cell", "all"] = "cell"
    """The episodes a worker draws from. cell: whole (task, perturbation) cells dealt out to workers, so
    every cell keeps its share of workers (``num_envs / cells``) however well it is solved. all: every
    worker draws from every training episode, so ``start_sampling=failures`` moves plays across cells, to
    the ones the policy still fails (tabletop: a worker then holds one simulator per task; a LIBERO
    worker rebuilds its simulator whenever the task changes)."""
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)
    """Training starts of these families played at a growing fraction of their offset (off by default;
    e.g. ``rollout.curriculum.families=[robot_init]``): see :mod:`savla.rl.curriculum`."""
    start_floor: float = 0.1
    """failures: the weight a start the policy always solves keeps (against 1 + floor for one it never solves)."""
    start_success_decay: float = 0.8
    """failures: the running estimate's weight on the past at each finished play of a start (0.8: ~5 plays)."""
    num_envs: int = 4
    """Parallel env workers (one chain sampled per worker per chunk)."""
    chunks_per_iter: int = 0
    """Chunk steps per iteration; 0 = enough for one full episode (ceil(max_steps / n_exec))."""
    max_steps: int | None = None
    """Episode step limit (None = the env's default)."""
    n_exec: int = 0
    """Actions of each sampled chunk the env executes before the next decision; 0 = the policy
    checkpoint's own. At most the policy's horizon; the RL checkpoints record it. More actions per
    decision, fewer decisions: executing all 8 actions of the quickstart policy's chunks makes 13 decisions
    per 100 steps instead of 20 (a quarter off its RL stage, but a smaller gain: docs/results/rl.md)."""
    fast_render: bool = False
    """LIBERO suites only: MSAA and reflections off (about 3x faster; use the setting of the demos)."""
    asynchronous: bool = True
    """Run workers in subprocesses (False: in-process, for tiny tests)."""
    pipeline: bool = False
    """Split the workers into two groups and overlap one group's env steps with the other's inference
    (pays off when a chunk's env time exceeds the policy time; inference on half batches costs more)."""
    policy_threads: int = 0
    """Intra-op torch threads of inference during the rollout; 0 = auto: every core without pipelining
    (the workers idle while the policy decides), also beside the update of ``engine.overlap_update``
    (the update then runs at the same count; on a quiet 2-core AMD EPYC that gave 320 env steps/s against
    275 with one thread and 262 without the overlap; docs/results/performance.md), 1 with pipelining (the other group's
    workers hold the cores). The trainer thread's own count is restored afterwards (``torch_threads``, or with
    the overlap the count both sides share)."""
    stochastic_steps: StochasticSteps = "all"
    """all: every denoising step draws noise (joint log-prob); one: a random step per chunk; last: only
    the final step, so the executed action is Gaussian around the deterministic policy's action."""
    prefix_precision: Literal["auto", "fp32", "bf16"] = "auto"
    """Precision of the frozen prefix at rollout: bf16 runs the spatial encoder, fusion and prefix
    transformer under bfloat16 autocast (the vision backbone, the expert, values and every log-prob
    stay float32; the update reads the same cached prefix, so its log-probs match the stored ones);
    auto = bf16 on CPUs with bfloat16 units (``amx_bf16`` or ``avx512_bf16``), where it halves their
    CPU time, else fp32. The small
    policy only: pi0.5's prefix runs at ``pi05.dtype`` (its ``bf16_prefix`` is False)."""

    def __post_init__(self) -> None:
        if self.train_subset < 1:
            raise ValueError("train_subset must be >= 1")
        if self.num_envs < 1:
            raise ValueError("num_envs must be >= 1")
        if self.chunks_per_iter < 0:
            raise ValueError("chunks_per_iter must be >= 0 (0 = one episode)")
        if self.n_exec < 0:
            raise ValueError("rollout.n_exec must be >= 0 (0 = the policy checkpoint's)")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError("max_steps must be positive (or null)")
        if self.stochastic_steps not in ("all", "one", "last"):
            raise ValueError(f"rollout.stochastic_steps must be all, one or last, got {self.stochastic_steps!r}")
        if self.policy_threads < 0:
            raise ValueError("policy_threads must be >= 0 (0 = auto)")
        if self.start_sampling not in ("uniform", "failures"):
            raise ValueError(f"rollout.start_sampling must be uniform or failures, got {self.start_sampling!r}")
        if self.start_pool not in ("cell", "all"):
            raise ValueError(f"rollout.start_pool must be cell or all, got {self.start_pool!r}")
        if self.start_floor <= 0:
            raise ValueError("rollout.start_floor must be > 0 (a solved start must keep some plays)")
        if not 0.0 <= self.start_success_decay < 1.0:
            raise ValueError("rollout.start_success_decay must be in [0, 1)")
        if self.prefix_precision not in ("auto", "fp32", "bf16"):
            raise ValueError(f"rollout.prefix_precision must be auto, fp32 or bf16, got {self.prefix_precision!r}")
        if self.fast_render and self.suite == "tabletop":
            raise ValueError("fast_render applies to the LIBERO suites only")
        if self.curriculum.enabled:
            if self.suite != "tabletop":
                raise ValueError("rollout.curriculum scales perturbations of the tabletop suite only")
            cells = {c.split(":")[0] for c in self.perturb}
            missing = [f for f in self.curriculum.families if f not in cells]
            if missing:
                raise ValueError(f"rollout.curriculum.families names '{missing[0]}', but no cell of rollout.perturb "
                                 f"({', '.join(self.perturb)}) is of that family")
        check_choice("rollout.suite", self.suite, SUITES)


def prefix_in_bf16(precision: str, device: torch.device | str) -> bool:
    """Whether ``rollout.prefix_precision`` runs the prefix in bfloat16 on ``device`` (``auto``: CPUs with bfloat16 units only)."""
    if precision == "auto":
        return torch.device(device).type == "cpu" and cpu_has_native_bf16()
    return precision == "bf16"


def take_obs(obs: dict[str, Any], idx: Sequence[int]) -> dict[str, Any]:
    """Rows ``idx`` of a batched observation dict (arrays and the instruction sequence)."""
    out: dict[str, Any] = {}
    for k, v in obs.items():
        out[k] = [v[i] for i in idx] if isinstance(v, (list, tuple)) else np.asarray(v)[list(idx)]
    return out


def partition_specs(specs: Sequence[Any], num_workers: int, pool: str = "cell") -> list[list[Any]]:
    """Episodes each worker draws from (``rollout.start_pool``): whole (task, perturbation) cells dealt
    out round-robin, or (``all``) every episode for every worker.

    A worker keeps one simulator per cell it has played, so dealing cells (not episodes) bounds
    every worker's memory to about ``cells / num_workers`` simulators while all cells stay in play.
    """
    if pool == "all":
        return [list(specs) for _ in range(num_workers)]
    cells: dict[tuple[str, Any, Any], list[Any]] = {}
    for s in specs:
        cells.setdefault((s.task, getattr(s, "family", None), getattr(s, "level", None)), []).append(s)
    groups = list(cells.values())
    pools: list[list[Any]] = [[] for _ in range(num_workers)]
    if len(groups) >= num_workers:
        for i, cell in enumerate(groups):
            pools[i % num_workers].extend(cell)
    else:
        for w in range(num_workers):
            pools[w] = list(groups[w % len(groups)])
    return pools


@dataclass
class EpisodeStats:
    """Running totals of one worker's current episode."""

    ret: np.ndarray
    length: np.ndarray
    success: np.ndarray

    @classmethod
    def zeros(cls, n: int) -> EpisodeStats:
        return cls(np.zeros(n), np.zeros(n, dtype=np.int64), np.zeros(n, dtype=bool))

    def clear(self, mask: np.ndarray) -> None:
        self.ret[mask], self.length[mask], self.success[mask] = 0.0, 0, False


class FinishedEpisode(NamedTuple):
    """One episode that ended in the rollout (time limit or termination)."""

    ret: float
    length: int
    success: bool


class FirstEpisode(NamedTuple):
    """A worker's first episode of the iteration, by training cell (``task/family:level``)."""

    cell: str
    success: bool
    weight: float = 1.0
    """Uniform over the pool / the probability it was drawn with: with ``start_sampling=failures`` the
    weighted mean of the first episodes estimates the success of uniformly drawn starts (what an
    evaluation over the training starts measures), not of the hard starts the sampling prefers."""


@dataclass
class RolloutTallies:
    """What one rollout counted; :meth:`metrics` turns it into the iteration's logged ``rollout/*``,
    ``reward/*``, ``noise/*`` and ``time/*`` keys. Shards played in parallel merge with :meth:`merge`."""

    phase: dict[str, float] = field(default_factory=lambda: dict.fromkeys(PHASE_NAMES, 0.0))
    """Dense reward earned under each phase (by the phase the step was taken in), live steps only."""
    success_reward: float = 0.0
    """Success bonus paid, live steps only."""
    stds: list[torch.Tensor] = field(default_factory=list)
    """Per chunk: the executed part's exploration stds on stochastic steps (flattened)."""
    step_std: list[tuple[torch.Tensor, torch.Tensor]] = field(default_factory=list)
    """Per chunk: (K,) std sums and (K,) counts of the executed part per denoising step."""
    dropped: int = 0
    """Episodes lost with env workers that died (and were replaced)."""
    finished: list[FinishedEpisode] = field(default_factory=list)
    """Every episode that ended (and was not dropped), in the order they ended."""
    first_finished: list[FirstEpisode] = field(default_factory=list)
    """Each worker's first episode of the iteration, once it ended: one per start, whatever its length."""
    t_wait: float = 0.0
    """Seconds spent waiting for the env workers."""
    t_policy: float = 0.0
    """Seconds spent in the policy (prefix, value, chain sampling)."""
    running_success: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    """Success so far of the episodes still running at the rollout end (those with a step)."""
    running_steps: int = 0
    """Env steps of the episodes still running at the rollout end."""

    @classmethod
    def merge(cls, tallies: Sequence[RolloutTallies]) -> RolloutTallies:
        """The tallies of several collectors' rollouts (shards played in parallel) as one rollout's."""
        return cls(
            phase={name: float(sum(a.phase[name] for a in tallies)) for name in PHASE_NAMES},
            success_reward=sum(a.success_reward for a in tallies),
            stds=[s for a in tallies for s in a.stds],
            step_std=[s for a in tallies for s in a.step_std],
            dropped=sum(a.dropped for a in tallies),
            finished=[f for a in tallies for f in a.finished],
            first_finished=[f for a in tallies for f in a.first_finished],
            t_wait=max((a.t_wait for a in tallies), default=0.0),  # the shards ran side by side
            t_policy=max((a.t_policy for a in tallies), default=0.0),
            running_success=np.concatenate([a.running_success for a in tallies]) if tallies else np.zeros(0, bool),
            running_steps=sum(a.running_steps for a in tallies),
        )

    def metrics(self, noise: ExplorationNoise, num_steps: int, iteration: int, wall: float) -> dict[str, float]:
        """The iteration's rollout metrics (``wall``: the rollout's wall time)."""
        finished, running, first = self.finished, self.running_success, self.first_finished
        out: dict[str, float] = {
            "rollout/episodes": float(len(finished)),
            "rollout/dropped_episodes": float(self.dropped),  # episodes of env workers that died (and were replaced)
            "rollout/success_rate": float(np.mean([f.success for f in finished])) if finished else float("nan"),
            "rollout/return_mean": float(np.mean([f.ret for f in finished])) if finished else float("nan"),
            "rollout/length_mean": float(np.mean([f.length for f in finished])) if finished else float("nan"),
            # every worker's first episode of the iteration: one per start, unlike success_rate, where
            # workers that finish early play (and count) more episodes
            "rollout/start_success_rate": _weighted_success(first),
            # episodes still running at the rollout end count towards "any success seen"
            "rollout/success_any": float(np.mean([f.success for f in finished] + list(running))) if finished or len(running) else 0.0,
            "reward/success_total": self.success_reward,
        }
        if any(f.weight != 1.0 for f in first):  # start_sampling=failures: the plays' own success, hard starts preferred
            out["rollout/start_success_drawn"] = float(np.mean([f.success for f in first]))
        for name, v in self.phase.items():
            out[f"reward/phase_{name}_total"] = v
        by_cell: dict[str, list[FirstEpisode]] = {}
        for f in first:
            by_cell.setdefault(f.cell, []).append(f)
        for cell, eps in sorted(by_cell.items()):  # first episodes per training cell: which cells RL lifts
            out[f"rollout/start_success/{cell}"] = _weighted_success(eps)
        if self.step_std:
            sums = torch.stack([a for a, _ in self.step_std]).sum(0)  # (K,)
            counts = torch.stack([c for _, c in self.step_std]).sum(0)  # (K,)
            for k in range(len(sums)):
                if counts[k] > 0:  # the executed part's mean std at denoising step k (t = 1 - k / K)
                    out[f"noise/std_step{k}"] = float(sums[k] / counts[k])
        if self.stds:
            s = torch.cat(self.stds)
            out.update({"noise/std_mean": float(s.mean()), "noise/std_min": float(s.min()), "noise/std_max": float(s.max())})
        if noise.cfg.mode == "scan":
            floor = noise.floor_value(time_grid(num_steps), 1.0 / num_steps, iteration)
            out["noise/scan_alpha"] = noise.schedule.alpha(iteration)
            out["noise/scan_floor_mean"] = float(floor.mean())
        steps = float(self.running_steps + sum(f.length for f in finished))
        out["rollout/env_steps"] = steps
        out["time/rollout_s"] = wall
        out["time/env_wait_s"] = self.t_wait
        out["time/policy_s"] = self.t_policy
        out["time/env_steps_per_s"] = steps / max(wall, 1e-9)
        return out


def _weighted_success(first: Sequence[FirstEpisode]) -> float:
    """Success of first episodes, each weighted back to uniform start sampling (NaN when none)."""
    if not first:
        return float("nan")
    w = np.array([f.weight for f in first])
    return float(np.dot(w, [f.success for f in first]) / w.sum())


@dataclass
class _Group:
    """Workers stepped together (one vector env) and their own reward state."""

    vec: Any
    reward: Any
    offset: int  # index of the group's first worker in the buffer's env axis
    obs: dict[str, Any] = field(default_factory=dict)
    ep: EpisodeStats = field(default_factory=lambda: EpisodeStats.zeros(0))
    first_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # training-episode index each worker started the iteration with
    current_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # training-episode index of each worker's current episode
    first_weights: np.ndarray = field(default_factory=lambda: np.ones(0))  # uniform / drawn probability of each first episode
    episodes_done: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # episodes each worker finished this iteration
    current_scales: np.ndarray = field(default_factory=lambda: np.ones(0))  # curriculum fraction each worker's current episode is played at
    pending: Any = None  # actions sent, not yet waited for (sync vector envs)

    @property
    def n(self) -> int:
        return int(self.vec.num_envs)

    def send(self, actions: np.ndarray) -> None:
        if hasattr(self.vec, "step_async"):
            self.vec.step_async(actions)
        else:
            self.pending = actions

    def wait(self) -> tuple[Any, ...]:
        if hasattr(self.vec, "step_wait"):
            return self.vec.step_wait()
        actions, self.pending = self.pending, None
        return self.vec.step(actions)


@dataclass
class _Decision:
    """What the policy chose for one group at one chunk step."""

    prefix: Any
    values: torch.Tensor  # (n,)
    chain: Any  # ChainSample
    elapsed: torch.Tensor  # (n,) the fraction of the time limit each worker's episode had used


class RolloutCollector:
    """Plays the training episodes and fills a :class:`RolloutBuffer` per iteration.

    ``vec`` / ``reward`` may be lists (groups of workers). With two groups the loop is pipelined:
    while one group's workers execute their chunk, the policy computes the other group's next
    chunk, so env stepping and inference overlap instead of alternating.
    """

    def __init__(
        self,
        vec: Any,
        policy: Any,
        noise: ExplorationNoise,
        value: ValueHead,
        reward: Any,
        specs: Sequence[Any],
        cfg: RolloutConfig,
        *,
        seed: int,
        episode_steps: int,
        worker_specs: Sequence[Sequence[Any]] | None = None,
    ) -> None:
        if not specs:
            raise ValueError("no training episodes")
        vecs = list(vec) if isinstance(vec, (list, tuple)) else [vec]
        rewards = list(reward) if isinstance(reward, (list, tuple)) else [reward]
        if len(vecs) != len(rewards):
            raise ValueError("one reward object per group of workers")
        self.groups: list[_Group] = []
        offset = 0
        for v, r in zip(vecs, rewards):
            self.groups.append(_Group(v, r, offset))
            offset += int(v.num_envs)
        self.policy, self.noise, self.value = policy, noise, value
        self.specs = list(specs)
        self.spec_index = {spec: i for i, spec in reversed(list(enumerate(self.specs)))}  # first position of each episode
        self.worker_specs = [list(p) for p in worker_specs] if worker_specs is not None else partition_specs(self.specs, offset, cfg.start_pool)
        if len(self.worker_specs) != offset or not all(self.worker_specs):
            raise ValueError(f"need a non-empty episode pool for each of the {offset} workers")
        self.cfg = cfg
        self.num_envs = offset
        self.n_exec = int(policy.cfg.n_exec)
        self.seed = seed
        self.chunks = cfg.chunks_per_iter or math.ceil(episode_steps / self.n_exec)
        self.episode_steps = episode_steps  # the time limit: what a time-aware value head's input counts against
        self.generator = torch.Generator().manual_seed(seed)  # chain noise and stochastic-step choice
        self.rng = np.random.default_rng(seed)  # which training episode a worker plays next
        self._scale = 1.0  # the curriculum's fraction in the iteration being collected
        self.gated_scale = cfg.curriculum.start  # rollout.curriculum.mode=gated: the fraction of the next iteration
        self.start_scale: dict[int, float] = {}  # mode=per_start: each curriculum start's fraction (absent: ``start``)
        self.start_recent: dict[int, list[bool]] = {}  # mode=per_start: its finished plays at that fraction
        self.episodes_started = 0  # env seed of an episode = seed * 1_000_003 + its index
        self.start_success: dict[int, float] = {}  # start_sampling=failures: running success estimate per training-episode index
        device = next(iter(policy.parameters())).device
        self.prefix_bf16 = policy.bf16_prefix and prefix_in_bf16(cfg.prefix_precision, device)  # pi0.5: never
        log.info("rollout prefix precision: %s", "bf16" if self.prefix_bf16 else "fp32")

    # ------------------------------------------------------------------ state for resume
    def state_dict(self) -> dict[str, Any]:
        return {"torch_gen": self.generator.get_state(), "np_rng": self.rng.bit_generator.state,
                "episodes_started": self.episodes_started, "start_success": dict(self.start_success),
                "gated_scale": self.gated_scale, "start_scale": dict(self.start_scale),
                "start_recent": {k: list(v) for k, v in self.start_recent.items()}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.generator.set_state(state["torch_gen"])
        self.rng.bit_generator.state = state["np_rng"]
        self.episodes_started = int(state["episodes_started"])
        self.start_success = {int(k): float(v) for k, v in state.get("start_success", {}).items()}  # older checkpoints: none
        self.gated_scale = float(state.get("gated_scale", self.cfg.curriculum.start))
        self.start_scale = {int(k): float(v) for k, v in state.get("start_scale", {}).items()}
        self.start_recent = {int(k): [bool(x) for x in v] for k, v in state.get("start_recent", {}).items()}

    # ------------------------------------------------------------------ which start next
    def _spec_id(self, spec: Any) -> int:
        return self.spec_index.setdefault(spec, len(self.spec_index))

    def _draw_start(self, pool: Sequence[Any]) -> tuple[Any, float]:
        """The next episode of a worker's pool (``rollout.start_sampling``) and its importance weight
        (uniform probability / the probability it was drawn with; 1 for uniform sampling)."""
        if self.cfg.start_sampling == "uniform":
            return pool[int(self.rng.integers(len(pool)))], 1.0
        estimate = np.array([self.start_success.get(self._spec_id(s), 0.0) for s in pool])
        weight = self.cfg.start_floor + 1.0 - estimate
        p = weight / weight.sum()
        i = int(self.rng.choice(len(pool), p=p))
        return pool[i], float(1.0 / (len(pool) * p[i]))

    def _record_play(self, spec_id: int, success: bool) -> None:
        """Fold one finished play into its start's running success estimate (start_sampling=failures)."""
        d = self.cfg.start_success_decay
        self.start_success[spec_id] = d * self.start_success.get(spec_id, 0.0) + (1.0 - d) * float(success)

    def close(self) -> None:
        for g in self.groups:
            g.vec.close()

    # ------------------------------------------------------------------ env plumbing
    def _reset(self, g: _Group, mask: np.ndarray | None, iteration: int = 0) -> None:
        """Start the next training episodes on the group's workers in ``mask`` (all when None).

        With ``grouped_starts`` the iteration's first episodes are not drawn: every worker starts
        entry ``iteration mod len(pool)`` of its pool, so workers sharing a pool start the same one.
        """
        which = np.arange(g.n) if mask is None else np.flatnonzero(mask)
        pending: list[Any] = [None] * g.n
        seeds: list[int | None] = [None] * g.n
        for w in which:
            pool = self.worker_specs[g.offset + w]
            weight = 1.0
            if mask is None and self.cfg.grouped_starts:
                start = pool[iteration % len(pool)]
            else:
                start, weight = self._draw_start(pool)
            g.current_ids[w] = self._spec_id(start)  # tallied as the start it grows into
            g.current_scales[w] = self._scale_of(start, int(g.current_ids[w]))
            pending[w] = self.cfg.curriculum.apply(start, float(g.current_scales[w]))  # as played now
            if mask is None:
                g.first_ids[w] = g.current_ids[w]
                g.first_weights[w] = weight
            seeds[w] = self.seed * 1_000_003 + self.episodes_started
            self.episodes_started += 1
        g.vec.set_attr("pending", pending)
        if mask is None:
            g.obs, info = g.vec.reset(seed=seeds)
        else:
            g.obs, info = g.vec.reset(seed=seeds, options={"reset_mask": np.asarray(mask, dtype=bool)})
        g.reward.reset(info["geometry"], mask)

    def _scale_of(self, spec: Any, spec_id: int) -> float:
        """The curriculum fraction ``spec`` is played at now (1 when it does not grow)."""
        cur = self.cfg.curriculum
        if not cur.grows(spec):
            return 1.0
        return self.start_scale.get(spec_id, cur.start) if cur.mode == "per_start" else self._scale

    def _record_curriculum_play(self, spec_id: int, scale: float, success: bool) -> None:
        """mode=per_start: one finished play of a growing start; a play begun at an earlier fraction
        (another worker stepped the start up meanwhile) does not count toward the new one."""
        cur = self.cfg.curriculum
        if spec_id >= len(self.specs) or not cur.grows(self.specs[spec_id]):
            return
        now = self.start_scale.get(spec_id, cur.start)
        if scale != now:
            return
        self.start_scale[spec_id], self.start_recent[spec_id] = cur.next_per_start(now, [*self.start_recent.get(spec_id, []), success])

    def _cell_of(self, spec_id: int) -> str:
        """The training cell of episode ``spec_id``: ``task/none`` or ``task/family:level``."""
        if spec_id >= len(self.specs):
            return "unknown"
        spec = self.specs[spec_id]
        family, level = getattr(spec, "family", "none"), getattr(spec, "level", 0)
        return f"{spec.task}/{family}" if family in ("none", "") else f"{spec.task}/{family}:{level}"

    def _encode(self, obs: dict[str, Any]) -> Any:
        batch = self.policy.preprocess(obs)
        prefix = self.policy.encode_prefix(batch, bf16=True) if self.prefix_bf16 else self.policy.encode_prefix(batch)
        return prefix.detach()

    def _elapsed(self, steps: np.ndarray) -> torch.Tensor:
        """(n,) the fraction of the time limit that episodes of ``steps`` steps have used."""
        return torch.as_tensor(np.asarray(steps, dtype=np.float32) / float(self.episode_steps))

    def _values_of(self, obs: dict[str, Any], idx: np.ndarray, n: int, steps: np.ndarray) -> torch.Tensor:
        """(n,) V of the observations of workers ``idx`` (0 elsewhere), their episodes ``steps`` (n,) long."""
        out = torch.zeros(n, device="cpu")  # values, rewards and flags of the rollout are kept on the CPU
        if len(idx):
            pooled = self._encode(take_obs(obs, idx)).pooled
            out[torch.as_tensor(idx)] = self.value(pooled, self._elapsed(steps[idx]).to(pooled.device)).float().cpu()
        return out

    # ------------------------------------------------------------------ one group, one chunk
    def _decide(self, g: _Group, iteration: int) -> tuple[_Decision, np.ndarray]:
        """Prefix once, value, and one chain per worker: the chunk to send."""
        prefix = self._encode(g.obs)
        elapsed = self._elapsed(g.ep.length)
        values = self.value(prefix.pooled, elapsed.to(prefix.pooled.device)).float().cpu()  # (n,)
        sample = sample_chain(
            self.policy, self.noise, prefix, batch=g.n, n_exec=self.n_exec, train_step=iteration,
            stochastic_steps=self.cfg.stochastic_steps, generator=self.generator,
        )
        actions = self.policy.unnormalize_actions(sample.actions).clamp(-1.0, 1.0).cpu().numpy()  # (n, H, A)
        return _Decision(prefix, values, sample, elapsed), np.ascontiguousarray(actions[:, : self.n_exec])

    def _finish(self, g: _Group, d: _Decision, last: bool, acc: RolloutTallies) -> dict[str, Any]:
        """Wait for the group's chunk, score it step by step, bootstrap, reset finished workers."""
        n_exec = self.n_exec
        t0 = time.perf_counter()
        g.obs, _, te, tr, info = g.wait()
        acc.t_wait += time.perf_counter() - t0
        term = np.asarray(te, bool)
        trunc = np.asarray(tr, bool) & ~term
        done = term | trunc
        executed = np.asarray(info["executed"], dtype=np.int64)  # (n,)
        geometry = {k: np.asarray(v) for k, v in info["geometry"].items() if not k.startswith("_")}  # (n, n_exec, ...)
        step_success = np.asarray(info["success"], dtype=bool)  # (n, n_exec)
        chunk_reward = np.zeros(g.n)
        for j in range(n_exec):
            live = j < executed  # (n,) this step happened
            phase_before = g.reward.phase  # (n,) the phase each step is taken in; None: a reward without phases
            r, rinfo = g.reward.step({k: v[:, j] for k, v in geometry.items()})
            chunk_reward += np.where(live, r, 0.0)
            g.ep.success |= live & step_success[:, j]
            if phase_before is not None and "dense" in rinfo:
                for p, name in enumerate(PHASE_NAMES):
                    acc.phase[name] += float(np.sum(rinfo["dense"] * (live & (phase_before == p))))
            acc.success_reward += float(np.sum(np.asarray(rinfo.get("success", 0.0)) * live))
        g.ep.length += executed
        g.ep.ret += chunk_reward
        if d.chain.stochastic.any():
            acc.stds.append(d.chain.std[:, :, :n_exec][d.chain.stochastic].flatten())
            executed_std = d.chain.std[:, :, :n_exec].float()  # (n, K, n_exec, A), 0 on deterministic steps
            per_step_count = d.chain.stochastic.float().sum(0) * executed_std[0, 0].numel()  # (K,)
            acc.step_std.append((executed_std.sum(dim=(0, 2, 3)), per_step_count))

        # truncation (time limit) and the rollout end bootstrap with V(final obs); termination does not.
        # A time-aware value head (value.time_input) counts the time limit as the end: nothing follows it.
        # An episode lost with a dead worker (reported truncated at its last observation) was cut, not
        # ended, so it bootstraps with V either way.
        dropped = np.asarray(info.get("dropped", np.zeros(g.n, bool)), dtype=bool)  # (n,) lost with a dead worker
        if self.value.cfg.time_input:
            time_limit = trunc & ~dropped
            cut = (last | dropped) & ~term & ~time_limit
        else:
            cut = trunc | (last & ~term)
        bootstrap = self._values_of(g.obs, np.flatnonzero(cut), g.n, g.ep.length)
        acc.dropped += int(dropped.sum())
        for w in np.flatnonzero(done & ~dropped):
            acc.finished.append(FinishedEpisode(float(g.ep.ret[w]), int(g.ep.length[w]), bool(g.ep.success[w])))
            if self.cfg.start_sampling == "failures":
                self._record_play(int(g.current_ids[w]), bool(g.ep.success[w]))
            if self.cfg.curriculum.mode == "per_start":
                self._record_curriculum_play(int(g.current_ids[w]), float(g.current_scales[w]), bool(g.ep.success[w]))
            if g.episodes_done[w] == 0:  # the iteration's first episode: one per worker, whatever its length
                acc.first_finished.append(FirstEpisode(self._cell_of(int(g.first_ids[w])), bool(g.ep.success[w]),
                                                       float(g.first_weights[w])))
        g.episodes_done += done
        g.ep.clear(done)
        if done.any() and not last:
            self._reset(g, done)
        return {
            "prefix": d.prefix, "chain": d.chain.chain, "stochastic": d.chain.stochastic,
            "log_prob_terms": d.chain.terms, "values": d.values, "elapsed": d.elapsed,
            "rewards": torch.as_tensor(chunk_reward, dtype=torch.float32), "terminated": torch.as_tensor(term),
            "episode_end": torch.as_tensor(done | last), "bootstrap": bootstrap,
        }

    # ------------------------------------------------------------------ one iteration
    @property
    def inference_threads(self) -> int:
        """Torch threads while collecting (see ``RolloutConfig.policy_threads``)."""
        if self.cfg.policy_threads:
            return self.cfg.policy_threads
        return 1 if len(self.groups) > 1 else len(os.sched_getaffinity(0))

    def collect(self, iteration: int) -> tuple[RolloutBuffer, dict[str, float]]:
        """Play ``chunks`` chunk steps from fresh episodes; returns the buffer and rollout metrics."""
        buffer, tallies, wall = self.collect_raw(iteration)
        metrics = tallies.metrics(self.noise, int(self.policy.cfg.num_steps), iteration, wall)
        cur = self.cfg.curriculum
        if cur.enabled:
            if cur.mode == "per_start":  # the mean fraction over the growing starts, and how many play whole
                scales = [self._scale_of(spec, i) for i, spec in enumerate(self.specs) if cur.grows(spec)]
                metrics["rollout/curriculum_scale"] = float(np.mean(scales)) if scales else 1.0
                metrics["rollout/curriculum_starts_whole"] = float(sum(x >= 1.0 for x in scales))
            else:
                metrics["rollout/curriculum_scale"] = self._scale
            plays = [f.success for f in tallies.first_finished if f.cell.split("/")[-1].split(":")[0] in cur.families]
            success = float(np.mean(plays)) if plays else math.nan
            metrics["rollout/curriculum_success"] = success
            if cur.mode == "gated":
                self.gated_scale = cur.next_gated(self._scale, success)
        if self.cfg.start_sampling == "failures":  # the estimates the next iteration's starts are drawn by
            estimate = np.array([self.start_success.get(i, 0.0) for i in range(len(self.specs))])
            metrics["rollout/start_estimate_mean"] = float(estimate.mean())
            metrics["rollout/starts_estimated_solved"] = float(np.sum(estimate >= 0.8))
        return buffer, metrics

    def collect_raw(self, iteration: int) -> tuple[RolloutBuffer, RolloutTallies, float]:
        """The buffer, the raw tallies (episodes, rewards, stds; see :class:`RolloutTallies`) and the wall time."""
        with torch_threads(self.inference_threads):
            return self._collect(iteration)

    @torch.no_grad()
    def _collect(self, iteration: int) -> tuple[RolloutBuffer, RolloutTallies, float]:
        self.policy.eval()
        cur = self.cfg.curriculum
        self._scale = (self.gated_scale if cur.mode == "gated" else cur.scale(iteration)) if cur.enabled else 1.0
        acc = RolloutTallies()
        start = time.perf_counter()
        for g in self.groups:
            g.ep = EpisodeStats.zeros(g.n)
            g.first_ids = np.zeros(g.n, dtype=np.int64)
            g.current_ids = np.zeros(g.n, dtype=np.int64)
            g.first_weights = np.ones(g.n)
            g.episodes_done = np.zeros(g.n, dtype=np.int64)
            g.current_scales = np.ones(g.n)
            self._reset(g, None, iteration)
        rows: dict[tuple[int, int], dict[str, Any]] = {}
        inflight: deque[tuple[int, int, _Decision]] = deque()
        G = len(self.groups)
        for t in range(self.chunks):
            for gi, g in enumerate(self.groups):
                t0 = time.perf_counter()
                decision, actions = self._decide(g, iteration)
                acc.t_policy += time.perf_counter() - t0
                g.send(actions)
                inflight.append((gi, t, decision))
                if len(inflight) == G:  # the other group's chunk ran while this one was decided
                    gj, tj, dj = inflight.popleft()
                    rows[(tj, gj)] = self._finish(self.groups[gj], dj, tj == self.chunks - 1, acc)
        while inflight:
            gj, tj, dj = inflight.popleft()
            rows[(tj, gj)] = self._finish(self.groups[gj], dj, tj == self.chunks - 1, acc)

        buffer = RolloutBuffer(self.num_envs, group_ids=torch.as_tensor(np.concatenate([g.first_ids for g in self.groups])))
        for t in range(self.chunks):
            parts = [rows[(t, gi)] for gi in range(G)]
            cat = lambda key: torch.cat([p[key] for p in parts])  # noqa: E731
            prefix = parts[0]["prefix"] if G == 1 else type(parts[0]["prefix"]).cat([p["prefix"] for p in parts])
            buffer.add(prefix, cat("chain"), cat("stochastic"), cat("log_prob_terms"), cat("values"), cat("rewards"),
                       cat("terminated"), cat("episode_end"), cat("bootstrap"), elapsed=cat("elapsed"))
        acc.running_success = np.concatenate([g.ep.success[g.ep.length > 0] for g in self.groups])
        acc.running_steps = int(sum(int(g.ep.length.sum()) for g in self.groups))
        return buffer, acc, time.perf_counter() - start

