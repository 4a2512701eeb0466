"""Policy inference away from the learner: one rollout actor (``disaggregated``) or every env
worker (``env_worker``), each with a policy copy fed the learner's weights before every rollout.

The rollout actor holds a copy of the policy and heads and the usual in-process
:class:`~savla.rl.rollout.RolloutCollector` over Ray env workers; the learner holds the
originals and trains them. Before every rollout the learner broadcasts the weights PPO changes
(the trainable policy parameters, the noise and value heads) through Ray's object store, so the
actor samples from exactly the policy being trained. The buffer (cached prefixes included) comes
back by value. Collector state (RNGs, episode counter) lives in the actor and travels with the
learner's checkpoints, so ``--resume`` works the same as on the other placements.

``env_worker``: :class:`ShardedCollector` starts ``engine.num_env_workers`` rollout actors, each
with a contiguous share of ``rollout.num_envs`` stepped in its own process (no env-worker
actors behind it, so no per-chunk round trips) and its own seed; their buffers are joined env by
env and their tallies merged, so the learner sees one rollout of all the envs. A shard that dies
is replaced (``engine.max_restarts``); its iteration is lost, and its envs' episodes are counted
as dropped (one per env).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any

import ray
import torch
from ray.exceptions import RayActorError

from savla.envs.config import EnvConfig
from savla.errors import SavlaError
from savla.models.noise import ExplorationNoise
from savla.models.value import ValueHead
from savla.rl.buffer import RolloutBuffer
from savla.rl.engines import build_local_collector
from savla.rl.engines.cluster import acquire_cluster, check_cpus, kill_actors, release_cluster, split
from savla.rl.engines.transfer import (
    load_heads,
    load_trainable,
    pack_heads,
    pack_policy,
    trainable_weights,
    unpack_policy,
)
from savla.rl.rollout import RolloutTallies, partition_specs

log = logging.getLogger(__name__)


class RolloutWorker:
    """A Ray actor running the collector with its own copy of the policy and heads."""

    def __init__(self, cfg: Any, policy_pack: dict[str, Any], heads_pack: dict[str, Any], specs: list[Any], steps: int,
                 env: EnvConfig, worker_specs: list[list[Any]] | None = None) -> None:
        if cfg.torch_threads:
            torch.set_num_threads(cfg.torch_threads)
        self.policy = unpack_policy(policy_pack, cfg.device)
        self.policy.freeze_for_rl()  # as in the learner: the same parameters are trainable, so the same ones travel
        self.noise = ExplorationNoise(cfg.noise, self.policy.feature_width, int(self.policy.cfg.action_dim)).to(cfg.device)
        self.value = ValueHead(self.policy.pooled_width, cfg.value).to(cfg.device)
        load_heads(self.noise, self.value, heads_pack)
        inner = dataclasses.replace(cfg, engine=dataclasses.replace(cfg.engine, placement="colocated"))
        self.collector = build_local_collector(inner, self.policy, self.noise, self.value, specs, steps, env, worker_specs)

    def load_weights(self, weights: dict[str, Any]) -> None:
        load_trainable(self.policy, weights["policy"])
        load_heads(self.noise, self.value, weights["heads"])

    def collect(self, iteration: int) -> tuple[Any, dict[str, float]]:
        return self.collector.collect(iteration)

    def collect_raw(self, iteration: int) -> tuple[Any, RolloutTallies, float]:
        return self.collector.collect_raw(iteration)

    def state_dict(self) -> dict[str, Any]:
        return self.collector.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.collector.load_state_dict(state)

    def close(self) -> None:
        self.collector.close()


class RemoteCollector:
    """The learner's handle on the rollout actor, with the collector's interface."""

    def __init__(self, cfg: Any, policy: Any, noise: Any, value: Any, specs: list[Any], steps: int, env: EnvConfig) -> None:
        acquire_cluster(cfg.engine)
        e = cfg.engine
        try:
            check_cpus(e)
        except BaseException:
            release_cluster()
            raise
        self.policy, self.noise, self.value = policy, noise, value
        actor_cls = ray.remote(RolloutWorker).options(num_cpus=cfg.engine.cpus_per_rollout_worker, max_restarts=0)
        self.actor = actor_cls.remote(cfg, pack_policy(policy), pack_heads(noise, value), specs, steps, env)

    def collect(self, iteration: int) -> tuple[Any, dict[str, float]]:
        weights = ray.put({"policy": trainable_weights(self.policy), "heads": pack_heads(self.noise, self.value)})  # one copy, every reader
        self.actor.load_weights.remote(weights)  # calls from one handle run in order: collect sees these weights
        buffer, stats = ray.get(self.actor.collect.remote(iteration))
        return buffer, stats

    def state_dict(self) -> dict[str, Any]:
        return ray.get(self.actor.state_dict.remote())

    def load_state_dict(self, state: dict[str, Any]) -> None:
        ray.get(self.actor.load_state_dict.remote(state))

    def close(self) -> None:
        try:
            ray.get(self.actor.close.remote())
        finally:
            ray.kill(self.actor, no_restart=True)
            release_cluster()


class ShardedCollector:
    """``placement=env_worker``: every env worker a rollout actor over its share of the envs."""

    def __init__(self, cfg: Any, policy: Any, noise: Any, value: Any, specs: list[Any], steps: int, env: EnvConfig) -> None:
        e = cfg.engine
        if e.num_env_workers > cfg.rollout.num_envs:
            raise SavlaError(f"{e.num_env_workers} env workers for {cfg.rollout.num_envs} envs; raise rollout.num_envs "
                             "or lower engine.num_env_workers")
        if cfg.rollout.pipeline:
            raise SavlaError("rollout.pipeline overlaps inference with remote env steps; with engine.placement=env_worker "
                             "each worker does both in one process: set rollout.pipeline=false")
        acquire_cluster(e)
        try:
            check_cpus(e)
        except BaseException:
            release_cluster()
            raise
        self.cfg, self.specs, self.steps, self.env = cfg, specs, steps, env
        self.policy, self.noise, self.value = policy, noise, value
        pools = partition_specs(specs, cfg.rollout.num_envs, cfg.rollout.start_pool)  # the same pool per env as one collector would use
        self.slices = split(cfg.rollout.num_envs, e.num_env_workers)
        self.pools = [pools[lo:hi] for lo, hi in self.slices]
        self.restarts = [0] * e.num_env_workers
        self._actor_cls = ray.remote(RolloutWorker).options(num_cpus=e.cpus_per_env_worker, max_restarts=0)
        self.actors = [self._spawn(k) for k in range(e.num_env_workers)]

    def _shard_cfg(self, k: int) -> Any:
        """Shard ``k``'s run config: its envs in its own process, its own seed (replacements get new ones)."""
        lo, hi = self.slices[k]
        rollout = dataclasses.replace(self.cfg.rollout, num_envs=hi - lo, asynchronous=False, pipeline=False)
        seed = self.cfg.seed + 10_007 * (k + 1) + 1_000_003 * self.restarts[k]
        return dataclasses.replace(self.cfg, seed=seed, rollout=rollout, engine=dataclasses.replace(self.cfg.engine, kind="local"))

    def _spawn(self, k: int) -> Any:
        return self._actor_cls.remote(self._shard_cfg(k), pack_policy(self.policy), pack_heads(self.noise, self.value),
                                      self.specs, self.steps, self.env, self.pools[k])

    def collect(self, iteration: int) -> tuple[Any, dict[str, float]]:
        start = time.perf_counter()
        weights = ray.put({"policy": trainable_weights(self.policy), "heads": pack_heads(self.noise, self.value)})
        refs = []
        for a in self.actors:
            a.load_weights.remote(weights)  # in order: collect_raw sees these weights
            refs.append(a.collect_raw.remote(iteration))
        buffers, tallies, dropped = [], [], 0
        for k, ref in enumerate(refs):
            try:
                buf, acc, _ = ray.get(ref)
            except RayActorError as err:
                dropped += self._replace(k, err)
                continue
            buffers.append(buf)
            tallies.append(acc)
        if not buffers:
            raise SavlaError("every env worker died in this iteration; check the workers' logs")
        merged = RolloutTallies.merge(tallies)
        merged.dropped += dropped
        stats = merged.metrics(self.noise, int(self.policy.cfg.num_steps), iteration, time.perf_counter() - start)
        if self.cfg.rollout.curriculum.enabled:
            stats["rollout/curriculum_scale"] = self.cfg.rollout.curriculum.scale(iteration)
        return RolloutBuffer.concat_envs(buffers), stats

    def _replace(self, k: int, err: Exception) -> int:
        """A fresh shard ``k`` on the learner's current weights; returns the episodes lost (one per env)."""
        self.restarts[k] += 1
        if self.restarts[k] > self.cfg.engine.max_restarts:
            raise SavlaError(f"env worker {k} died {self.restarts[k]} times (last: {type(err).__name__}); "
                             "check the workers' logs or raise engine.max_restarts") from err
        log.warning("env worker %d died (%s); starting a replacement (%d/%d)", k, type(err).__name__,
                    self.restarts[k], self.cfg.engine.max_restarts)
        kill_actors([self.actors[k]])
        self.actors[k] = self._spawn(k)
        lo, hi = self.slices[k]
        return hi - lo

    def state_dict(self) -> dict[str, Any]:
        return {"shards": ray.get([a.state_dict.remote() for a in self.actors]), "restarts": list(self.restarts)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for k, restarts in enumerate(state["restarts"]):
            if restarts != self.restarts[k]:  # a replaced shard plays under its replacement's seed
                self.restarts[k] = restarts
                ray.kill(self.actors[k], no_restart=True)
                self.actors[k] = self._spawn(k)
        ray.get([a.load_state_dict.remote(s) for a, s in zip(self.actors, state["shards"])])

    def close(self) -> None:
        try:
            ray.get([a.close.remote() for a in self.actors])
        except RayActorError:
            pass
        finally:
            for a in self.actors:
                ray.kill(a, no_restart=True)
            release_cluster()
