"""Disaggregated placement: policy inference in a rollout actor, the PPO update in the learner.

The rollout actor holds a copy of the policy and heads and the usual in-process
:class:`~savla.rl.rollout.RolloutCollector` over Ray env workers; the learner holds the
originals and trains them. Before every rollout the learner broadcasts the weights PPO changes
(the trainable policy parameters, the noise and value heads) through Ray's object store, so the
actor samples from exactly the policy being trained. The buffer (cached prefixes included) comes
back by value. Collector state (RNGs, episode counter) lives in the actor and travels with the
learner's checkpoints, so ``--resume`` works the same as on the other placements.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import ray
import torch

from savla.rl.engines.ray_engine import acquire_cluster, check_cpus, release_cluster
from savla.rl.engines.transfer import (
    load_heads,
    load_trainable,
    pack_heads,
    pack_policy,
    trainable_weights,
    unpack_policy,
)


class RolloutWorker:
    """A Ray actor running the collector with its own copy of the policy and heads."""

    def __init__(self, cfg: Any, policy_pack: dict[str, Any], heads_pack: dict[str, Any], specs: list[Any], steps: int,
                 env_kwargs: dict[str, Any]) -> None:
        from savla.models.noise import ExplorationNoise
        from savla.models.value import ValueHead
        from savla.rl.engines import build_local_collector

        if cfg.torch_threads:
            torch.set_num_threads(cfg.torch_threads)
        self.policy = unpack_policy(policy_pack, cfg.device)
        self.policy.freeze_for_rl()  # as in the learner: the same parameters are trainable, so the same ones travel
        width, action_dim = int(self.policy.cfg.width), int(self.policy.cfg.action_dim)
        self.noise = ExplorationNoise(cfg.noise, width, action_dim).to(cfg.device)
        self.value = ValueHead(width, cfg.value).to(cfg.device)
        load_heads(self.noise, self.value, heads_pack)
        inner = dataclasses.replace(cfg, engine=dataclasses.replace(cfg.engine, placement="colocated"))
        self.collector = build_local_collector(inner, self.policy, self.noise, self.value, specs, steps, env_kwargs)

    def load_weights(self, weights: dict[str, Any]) -> None:
        load_trainable(self.policy, weights["policy"])
        load_heads(self.noise, self.value, weights["heads"])

    def collect(self, iteration: int) -> tuple[Any, dict[str, float]]:
        return self.collector.collect(iteration)

    def state_dict(self) -> dict[str, Any]:
        return self.collector.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.collector.load_state_dict(state)

    def close(self) -> None:
        self.collector.close()


class RemoteCollector:
    """The learner's handle on the rollout actor, with the collector's interface."""

    def __init__(self, cfg: Any, policy: Any, noise: Any, value: Any, specs: list[Any], steps: int, env_kwargs: dict[str, Any]) -> None:
        acquire_cluster(cfg.engine)
        e = cfg.engine
        try:
            check_cpus(e.num_env_workers * e.cpus_per_env_worker + e.cpus_per_rollout_worker, f"{e.num_env_workers} env workers and the rollout actor")
        except BaseException:
            release_cluster()
            raise
        self.policy, self.noise, self.value = policy, noise, value
        actor_cls = ray.remote(RolloutWorker).options(num_cpus=cfg.engine.cpus_per_rollout_worker, max_restarts=0)
        self.actor = actor_cls.remote(cfg, pack_policy(policy), pack_heads(noise, value), specs, steps, env_kwargs)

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
