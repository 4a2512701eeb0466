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
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from savla.models.noise import ExplorationNoise
from savla.models.value import ValueHead
from savla.rl.buffer import RolloutBuffer
from savla.rl.chain import StochasticSteps, sample_chain, time_grid

log = logging.getLogger(__name__)

PHASES = ("reach", "place", "leave")


@dataclass
class RolloutConfig:
    """Which episodes the workers play and how long an iteration's rollout is."""

    tasks: list[str] = field(default_factory=list)
    """Training tasks; empty = every task of the suite."""
    perturb: list[str] = field(default_factory=lambda: ["none"])
    """Perturbation cells ``family:level`` (``none`` = unperturbed) the training episodes come from."""
    train_subset: int = 3
    """Few-shot training set: this many samples per (task, perturbation) cell."""
    subset_seed: int = 12345
    """Seed of the training subset (kept apart from evaluation sets' seeds)."""
    num_envs: int = 4
    """Parallel env workers (one chain sampled per worker per chunk)."""
    chunks_per_iter: int = 0
    """Chunk steps per iteration; 0 = enough for one full episode (ceil(max_steps / n_exec))."""
    max_steps: int | None = None
    """Episode step limit (None = the env's default)."""
    image_size: int = 64
    """Camera resolution; must match the policy's."""
    asynchronous: bool = True
    """Run workers in subprocesses (False: in-process, for tiny tests)."""
    stochastic_steps: StochasticSteps = "all"
    """all: every denoising step draws noise (joint log-prob); one: a random step per chunk."""

    def __post_init__(self) -> None:
        if self.train_subset < 1:
            raise ValueError("train_subset must be >= 1")
        if self.num_envs < 1:
            raise ValueError("num_envs must be >= 1")
        if self.chunks_per_iter < 0:
            raise ValueError("chunks_per_iter must be >= 0 (0 = one episode)")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError("max_steps must be positive (or null)")
        if self.image_size <= 0:
            raise ValueError("image_size must be positive")
        if self.stochastic_steps not in ("all", "one"):
            raise ValueError("stochastic_steps must be all or one")


def take_obs(obs: dict[str, Any], idx: Sequence[int]) -> dict[str, Any]:
    """Rows ``idx`` of a batched observation dict (arrays and the instruction sequence)."""
    out: dict[str, Any] = {}
    for k, v in obs.items():
        out[k] = [v[i] for i in idx] if isinstance(v, (list, tuple)) else np.asarray(v)[list(idx)]
    return out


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


class RolloutCollector:
    """Plays the training episodes in ``vec`` and fills a :class:`RolloutBuffer` per iteration."""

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
    ) -> None:
        if not specs:
            raise ValueError("no training episodes")
        self.vec, self.policy, self.noise, self.value, self.reward = vec, policy, noise, value, reward
        self.specs = list(specs)
        self.cfg = cfg
        self.num_envs = int(vec.num_envs)
        self.n_exec = int(policy.cfg.n_exec)
        self.seed = seed
        self.chunks = cfg.chunks_per_iter or math.ceil(episode_steps / self.n_exec)
        self.generator = torch.Generator().manual_seed(seed)  # chain noise and stochastic-step choice
        self.rng = np.random.default_rng(seed)  # which training episode a worker plays next
        self.episodes_started = 0  # env seed of an episode = seed * 1_000_003 + its index

    # ------------------------------------------------------------------ state for resume
    def state_dict(self) -> dict[str, Any]:
        return {"torch_gen": self.generator.get_state(), "np_rng": self.rng.bit_generator.state,
                "episodes_started": self.episodes_started}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.generator.set_state(state["torch_gen"])
        self.rng.bit_generator.state = state["np_rng"]
        self.episodes_started = int(state["episodes_started"])

    # ------------------------------------------------------------------ env plumbing
    def _reset(self, mask: np.ndarray | None) -> tuple[dict[str, Any], dict[str, Any]]:
        """Start the next training episodes on the workers in ``mask`` (all when None)."""
        n = self.num_envs
        which = np.arange(n) if mask is None else np.flatnonzero(mask)
        pending: list[Any] = [None] * n
        seeds: list[int | None] = [None] * n
        for w in which:
            pending[w] = self.specs[int(self.rng.integers(len(self.specs)))]
            seeds[w] = self.seed * 1_000_003 + self.episodes_started
            self.episodes_started += 1
        self.vec.set_attr("pending", pending)
        if mask is None:
            obs, info = self.vec.reset(seed=seeds)
        else:
            obs, info = self.vec.reset(seed=seeds, options={"reset_mask": np.asarray(mask, dtype=bool)})
        self.reward.reset(info["geometry"], None if mask is None else mask)
        return obs, info

    @torch.no_grad()
    def _encode(self, obs: dict[str, Any]) -> Any:
        return self.policy.encode_prefix(self.policy.preprocess(obs)).detach()

    @torch.no_grad()
    def _values_of(self, obs: dict[str, Any], idx: np.ndarray) -> torch.Tensor:
        """(N,) V of the observations of workers ``idx`` (0 elsewhere)."""
        out = torch.zeros(self.num_envs)
        if len(idx):
            out[torch.as_tensor(idx)] = self.value(self._encode(take_obs(obs, idx)).pooled).float().cpu()
        return out

    # ------------------------------------------------------------------ one iteration
    @torch.no_grad()
    def collect(self, iteration: int) -> tuple[RolloutBuffer, dict[str, float]]:
        """Play ``chunks`` chunk steps from fresh episodes; returns the buffer and rollout metrics."""
        self.policy.eval()
        n, n_exec = self.num_envs, self.n_exec
        buffer = RolloutBuffer(n)
        ep = EpisodeStats.zeros(n)
        finished: list[tuple[float, int, bool]] = []
        phase_totals = dict.fromkeys(PHASES, 0.0)
        success_reward, stds = 0.0, []
        t_env = t_policy = 0.0
        start = time.perf_counter()
        obs, _ = self._reset(None)
        for t in range(self.chunks):
            # ---- policy: one batched prefix + chain per chunk
            t0 = time.perf_counter()
            prefix = self._encode(obs)
            values = self.value(prefix.pooled).float().cpu()  # (N,)
            sample = sample_chain(
                self.policy, self.noise, prefix, batch=n, n_exec=n_exec, train_step=iteration,
                stochastic_steps=self.cfg.stochastic_steps, generator=self.generator,
            )
            actions = self.policy.unnormalize_actions(sample.actions).clamp(-1.0, 1.0).cpu().numpy()  # (N, H, A)
            if sample.stochastic.any():
                stds.append(sample.std[:, :, :n_exec][sample.stochastic].flatten())
            t1 = time.perf_counter()
            t_policy += t1 - t0

            # ---- env: each worker executes its chunk and stops early if the episode ends
            obs, _, te, tr, info = self.vec.step(np.ascontiguousarray(actions[:, :n_exec]))
            term, trunc = np.asarray(te, bool), np.asarray(tr, bool) & ~np.asarray(te, bool)
            done = term | trunc
            executed = np.asarray(info["executed"], dtype=np.int64)  # (N,)
            geometry = info["geometry"]  # {key: (N, n_exec, ...)}
            step_success = np.asarray(info["success"], dtype=bool)  # (N, n_exec)
            chunk_reward = np.zeros(n)
            for j in range(n_exec):
                live = j < executed  # (N,) this step happened
                phase_before = getattr(self.reward, "phase", None)
                r, rinfo = self.reward.step({k: np.asarray(v)[:, j] for k, v in geometry.items() if not k.startswith("_")})
                chunk_reward += np.where(live, r, 0.0)
                ep.success |= live & step_success[:, j]
                if phase_before is not None and "dense" in rinfo:
                    for p, name in enumerate(PHASES):
                        phase_totals[name] += float(np.sum(rinfo["dense"] * (live & (phase_before == p))))
                success_reward += float(np.sum(np.asarray(rinfo.get("success", 0.0)) * live))
            ep.length += executed
            ep.ret += chunk_reward
            t_env += time.perf_counter() - t1

            # ---- bookkeeping: truncation and the rollout end bootstrap with V(final obs)
            last = t == self.chunks - 1
            cut = trunc | (last & ~term)
            bootstrap = self._values_of(obs, np.flatnonzero(cut))
            episode_end = done | last
            buffer.add(
                prefix, sample.chain, sample.stochastic, sample.log_prob, values,
                torch.as_tensor(chunk_reward, dtype=torch.float32), torch.as_tensor(term),
                torch.as_tensor(episode_end), bootstrap,
            )
            for w in np.flatnonzero(done):
                finished.append((float(ep.ret[w]), int(ep.length[w]), bool(ep.success[w])))
            ep.clear(done)
            if done.any() and not last:
                obs, _ = self._reset(done)
        wall = time.perf_counter() - start
        return buffer, self._stats(finished, ep, phase_totals, success_reward, stds, iteration, t_env, t_policy, wall)

    def _stats(self, finished, ep, phase_totals, success_reward, stds, iteration, t_env, t_policy, wall) -> dict[str, float]:
        rets = [f[0] for f in finished]
        out: dict[str, float] = {
            "rollout/episodes": float(len(finished)),
            "rollout/success_rate": float(np.mean([f[2] for f in finished])) if finished else float("nan"),
            "rollout/return_mean": float(np.mean(rets)) if finished else float("nan"),
            "rollout/length_mean": float(np.mean([f[1] for f in finished])) if finished else float("nan"),
            # episodes still running at the rollout end count towards "any success seen"
            "rollout/success_any": float(np.mean([f[2] for f in finished] + list(ep.success[ep.length > 0]))),
            "reward/success_total": success_reward,
        }
        for name, v in phase_totals.items():
            out[f"reward/phase_{name}_total"] = v
        if stds:
            s = torch.cat(stds)
            out.update({"noise/std_mean": float(s.mean()), "noise/std_min": float(s.min()), "noise/std_max": float(s.max())})
        if self.noise.cfg.mode == "scan":
            K = int(self.policy.cfg.num_steps)
            floor = self.noise.floor_value(time_grid(K), 1.0 / K, iteration)
            out["noise/scan_alpha"] = self.noise.schedule.alpha(iteration)
            out["noise/scan_floor_mean"] = float(floor.mean())
        steps = float(ep.length.sum() + sum(f[1] for f in finished))
        out["rollout/env_steps"] = steps
        out["time/rollout_s"] = wall
        out["time/env_s"] = t_env
        out["time/policy_s"] = t_policy
        out["time/env_steps_per_s"] = steps / max(wall, 1e-9)
        return out
