"""Env workers as Ray actors, behind the same vector-env calls :class:`RolloutCollector` makes.

A :class:`RayEnvGroup` is one group of the collector (one batch of policy inference): it deals
its envs out to several :class:`EnvWorker` actors, each stepping the same chunk vector env the
local engine runs (:func:`savla.rl.chunk_env.make_chunk_vector_env`, in-process inside the actor),
sends every actor its slice of the chunk at once and gathers the results, so the actors step in
parallel on whichever machines the cluster has. The collector cannot tell the engines apart:
same ``set_attr("pending")``, masked ``reset``, ``step_async`` / ``step_wait``.

Fault tolerance: an actor that dies (its process crashed, its node left, ``ray.kill``) is
replaced by a fresh one playing the same specs. The episodes it was playing are dropped: their
chunk comes back with ``executed = 0``, truncated at the last observation seen, and flagged in
``info["dropped"]`` so the collector counts them instead of scoring them. Errors raised *inside*
an env (bugs) are not caught: they end the run.
"""

from __future__ import annotations

import itertools
import logging
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import ray
from ray.exceptions import RayActorError

from savla.envs.config import EnvConfig
from savla.errors import SavlaError
from savla.rl.chunk_env import make_chunk_vector_env
from savla.rl.engines.cluster import acquire_cluster, check_cpus, kill_actors, release_cluster, split
from savla.rl.engines.config import EngineConfig

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------- the actor
class EnvWorker:
    """A Ray actor holding ``len(first_specs)`` chunk-stepping envs (stepped in this process)."""

    def __init__(self, first_specs: Sequence[Any], n_exec: int, env: EnvConfig) -> None:
        self.vec = make_chunk_vector_env(list(first_specs), n_exec, asynchronous=False, env=env)

    def reset(self, pending: list[Any], seeds: list[int | None], mask: np.ndarray | None) -> tuple[Any, dict[str, Any]]:
        self.vec.set_attr("pending", pending)
        options = None if mask is None else {"reset_mask": np.asarray(mask, dtype=bool)}
        obs, info = self.vec.reset(seed=seeds, options=options)
        return obs, {"geometry": _geometry(info)}

    def step(self, actions: np.ndarray) -> tuple[Any, np.ndarray, np.ndarray, dict[str, Any]]:
        obs, _, term, trunc, info = self.vec.step(actions)
        return obs, term, trunc, {"geometry": _geometry(info), "success": info["success"], "executed": info["executed"]}

    def pid(self) -> int:
        return os.getpid()

    def close(self) -> None:
        self.vec.close()


def _geometry(info: dict[str, Any]) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in info["geometry"].items() if not k.startswith("_")}


def _concat(parts: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Batched dicts of each worker -> one batch (copies, so nothing aliases Ray's read-only store)."""
    out: dict[str, Any] = {}
    for k, first in parts[0].items():
        vals = [p[k] for p in parts]
        if isinstance(first, dict):
            out[k] = _concat(vals)
        elif isinstance(first, (tuple, list)):
            out[k] = tuple(itertools.chain.from_iterable(vals))
        else:
            out[k] = np.concatenate([np.asarray(v) for v in vals])
    return out


# ---------------------------------------------------------------------------- the collector's view
class RayEnvGroup:
    """One group of env workers on Ray with the vector-env calls the collector uses."""

    def __init__(self, cfg: EngineConfig, first_specs: Sequence[Any], n_exec: int, env: EnvConfig, workers: int) -> None:
        if workers > len(first_specs):
            raise SavlaError(f"{workers} env workers for {len(first_specs)} envs; raise rollout.num_envs or lower engine.num_env_workers")
        acquire_cluster(cfg)
        self.cfg, self.n_exec, self.env = cfg, n_exec, env
        self.num_envs = len(first_specs)
        self.slices = split(self.num_envs, workers)
        self.current: list[Any] = list(first_specs)  # the spec each env plays (a replacement restarts it)
        self.pending: list[Any] = [None] * self.num_envs
        self.restarts = [0] * workers
        self.dropped_episodes = 0
        self._actor_cls = ray.remote(EnvWorker).options(num_cpus=cfg.cpus_per_env_worker, max_restarts=0)
        self.actors = [self._spawn(k) for k in range(workers)]
        self._obs: list[dict[str, Any] | None] = [None] * workers  # last observation rows of each worker
        self._geo: list[dict[str, np.ndarray] | None] = [None] * workers  # last geometry rows (n_k, ...)
        self._lost = np.zeros(self.num_envs, dtype=bool)  # episodes to report dropped at the next step
        self._inflight: list[Any] = []

    def _spawn(self, k: int) -> Any:
        lo, hi = self.slices[k]
        return self._actor_cls.remote(self.current[lo:hi], self.n_exec, self.env)

    def _replace(self, k: int, err: Exception) -> None:
        """A fresh actor for dead worker ``k``, within the restart budget."""
        self.restarts[k] += 1
        if self.restarts[k] > self.cfg.max_restarts:
            raise SavlaError(f"env worker {k} died {self.restarts[k]} times (last: {type(err).__name__}); "
                             "check the workers' logs or raise engine.max_restarts") from err
        log.warning("env worker %d died (%s); starting a replacement (%d/%d)", k, type(err).__name__,
                    self.restarts[k], self.cfg.max_restarts)
        kill_actors([self.actors[k]])
        self.actors[k] = self._spawn(k)

    # ------------------------------------------------------------------ the vector-env calls
    def set_attr(self, name: str, values: Sequence[Any]) -> None:
        if name != "pending":
            raise SavlaError(f"RayEnvGroup only sets 'pending', not {name!r}")
        self.pending = list(values)

    def reset(self, *, seed: Sequence[int | None] | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        mask = None if options is None else options.get("reset_mask")
        seeds = list(seed) if seed is not None else [None] * self.num_envs
        which = [k for k, (lo, hi) in enumerate(self.slices) if mask is None or np.any(mask[lo:hi])]
        refs = {k: self._reset_call(k, seeds, mask) for k in which}
        for k in which:
            while True:
                try:
                    self._obs[k], info = ray.get(refs[k])
                    break
                except RayActorError as err:
                    self._replace(k, err)
                    lo, hi = self.slices[k]
                    part = np.ones(hi - lo, bool) if mask is None else np.asarray(mask[lo:hi], bool)
                    self._lost[lo:hi] |= ~part  # its other envs were mid-episode: those episodes are gone
                    refs[k] = self._reset_call(k, seeds, None, fill=True)  # a new actor starts every env
            self._geo[k] = info["geometry"]
        for i in range(self.num_envs):
            if mask is None or mask[i]:
                self.current[i] = self.pending[i]
        return _concat(self._obs), {"geometry": _concat(self._geo)}

    def _reset_call(self, k: int, seeds: list[int | None], mask: np.ndarray | None, fill: bool = False) -> Any:
        lo, hi = self.slices[k]
        pending = self.pending[lo:hi]
        if fill:  # envs without a new episode replay the one they were playing
            pending = [p if p is not None else c for p, c in zip(pending, self.current[lo:hi])]
        return self.actors[k].reset.remote(pending, seeds[lo:hi], None if mask is None else np.asarray(mask[lo:hi], bool))

    def step_async(self, actions: np.ndarray) -> None:
        self._inflight = [a.step.remote(actions[lo:hi]) for a, (lo, hi) in zip(self.actors, self.slices)]

    def step_wait(self) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        obs, term, trunc, infos = [], [], [], []
        for k, ref in enumerate(self._inflight):
            lo, hi = self.slices[k]
            try:
                o, te, tr, info = ray.get(ref)
                info["dropped"] = self._lost[lo:hi].copy()
            except RayActorError as err:
                self._replace(k, err)
                o, te, tr, info = self._obs[k], None, None, {"dropped": np.ones(hi - lo, bool)}
            lost = info["dropped"]
            if lost.any():  # report these envs' episodes as cut at the last observation seen
                o, te, tr, info = self._drop_rows(k, o, te, tr, info, lost)
                self.dropped_episodes += int(lost.sum())
            self._obs[k], self._geo[k] = o, {key: v[:, -1] for key, v in info["geometry"].items()}
            obs.append(o), term.append(te), trunc.append(tr), infos.append(info)
        self._inflight, self._lost[:] = [], False
        return _concat(obs), np.zeros(self.num_envs), np.concatenate(term), np.concatenate(trunc), _concat(infos)

    def _drop_rows(self, k: int, o: Any, te: Any, tr: Any, info: dict[str, Any], lost: np.ndarray) -> tuple[Any, ...]:
        """Rows ``lost`` of worker ``k``'s step result replaced by 'truncated before this chunk'."""
        n = len(lost)
        prev_obs, prev_geo = self._obs[k], self._geo[k]
        assert prev_obs is not None and prev_geo is not None, "a worker steps only after a reset"
        stacked = {key: np.repeat(v[:, None], self.n_exec, axis=1) for key, v in prev_geo.items()}  # (n, n_exec, ...)
        if te is None:  # the whole worker is gone: every row comes from the cache
            return prev_obs, np.zeros(n, bool), np.ones(n, bool), {
                "geometry": stacked, "success": np.zeros((n, self.n_exec), bool),
                "executed": np.zeros(n, np.int64), "dropped": lost,
            }
        o = _concat([o])
        for key, v in o.items():
            if isinstance(v, tuple):
                o[key] = tuple(prev_obs[key][i] if lost[i] else v[i] for i in range(n))
            else:
                v[lost] = np.asarray(prev_obs[key])[lost]
        geometry = {key: np.where(lost.reshape((-1,) + (1,) * (v.ndim - 1)), stacked[key], v) for key, v in info["geometry"].items()}
        te, tr = np.asarray(te, bool) & ~lost, np.asarray(tr, bool) | lost
        success = np.asarray(info["success"], bool) & ~lost[:, None]
        executed = np.where(lost, 0, np.asarray(info["executed"]))
        return o, te, tr, {"geometry": geometry, "success": success, "executed": executed, "dropped": lost}

    def close(self) -> None:
        kill_actors(self.actors)
        self.actors = []
        release_cluster()


def make_ray_env_groups(cfg: EngineConfig, firsts: Sequence[Sequence[Any]], n_exec: int, env: EnvConfig) -> list[RayEnvGroup]:
    """Deal ``cfg.num_env_workers`` actors over the collector's groups (one group unless pipelining)."""
    G, W = len(firsts), cfg.num_env_workers
    if W < G:
        raise SavlaError(f"engine.num_env_workers={W} is fewer than the {G} env groups; raise it or set rollout.pipeline=false")
    acquire_cluster(cfg)
    try:
        check_cpus(cfg)
    finally:
        release_cluster()
    groups: list[RayEnvGroup] = []
    try:
        for g, first in enumerate(firsts):
            groups.append(RayEnvGroup(cfg, first, n_exec, env, W // G + (g < W % G)))
    except BaseException:
        for grp in groups:
            grp.close()
        raise
    return groups
