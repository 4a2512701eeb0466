"""Learners as Ray actors: one, or several as torch.distributed DDP ranks (``engine.num_learners``).

Each :class:`LearnerActor` rebuilds the policy and heads from the trainer's package (config +
numpy weights, :mod:`savla.rl.engines.transfer`) and runs :class:`savla.rl.ppo.PPO`; with two or
more, they join one gloo process group (rank 0's node address, a free port) and PPO's update
shares every minibatch between them (see :mod:`savla.rl.ppo`). The trainer process keeps the
reference copy of the weights: before each update it sends the trainable weights (so the
learners always start from what the rollout used, also after a resume), and it takes rank 0's
weights back afterwards, for the next rollout, the rollout actors and the checkpoints.

A learner that dies mid-update ends the update on every rank (the others would wait in the
all-reduce) and raises :class:`~savla.errors.LearnerLost`; the trainer then rewinds to its newest
checkpoint and restarts the learners (``savla.rl.trainer``).
"""

from __future__ import annotations

import datetime
import os
import socket
from typing import Any

import ray
import torch
import torch.distributed as dist
from ray.exceptions import RayActorError

from savla.errors import LearnerLost
from savla.models.noise import ExplorationNoise
from savla.models.value import ValueHead
from savla.rl.engines.cluster import acquire_cluster, check_cpus, kill_actors, release_cluster
from savla.rl.engines.transfer import (
    load_heads,
    load_trainable,
    pack_heads,
    pack_policy,
    trainable_weights,
    unpack_policy,
)
from savla.rl.ppo import PPO


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("", 0))
        return int(s.getsockname()[1])


class LearnerActor:
    """One learner (rank ``rank`` of ``world``) holding a policy copy, the heads and PPO's optimisers."""

    def __init__(self, rank: int, world: int, cfg: Any, policy_pack: dict[str, Any], heads_pack: dict[str, Any]) -> None:
        if cfg.torch_threads:
            torch.set_num_threads(cfg.torch_threads)
        self.rank, self.world, self.cfg = rank, world, cfg
        self.policy = unpack_policy(policy_pack, cfg.device)
        self.policy.freeze_for_rl()
        self.noise = ExplorationNoise(cfg.noise, self.policy.feature_width, int(self.policy.cfg.action_dim)).to(cfg.device)
        self.value = ValueHead(self.policy.pooled_width, cfg.value).to(cfg.device)
        load_heads(self.noise, self.value, heads_pack)
        self.ppo: Any = None

    def rendezvous(self) -> tuple[str, int]:
        """Rank 0's address and a free port for the process group."""
        return ray.util.get_node_ip_address(), _free_port()

    def join(self, address: str, port: int, timeout_s: float) -> None:
        """Join the process group (world >= 2), then build PPO (which wraps its loss in DDP)."""
        if self.world > 1:
            if address in ("127.0.0.1", "localhost"):
                os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")  # single machine: ranks meet on loopback
            dist.init_process_group("gloo", init_method=f"tcp://{address}:{port}", rank=self.rank,
                                    world_size=self.world, timeout=datetime.timedelta(seconds=timeout_s))
        self.ppo = PPO(self.policy, self.noise, self.value, self.cfg.ppo, n_exec=int(self.policy.cfg.n_exec))

    def update(self, weights: dict[str, Any], data: Any, train_step: int, gen_state: torch.Tensor) -> Any:
        load_trainable(self.policy, weights["policy"])
        load_heads(self.noise, self.value, weights["heads"])
        gen = torch.Generator()
        gen.set_state(gen_state)
        stats = self.ppo.update(data, train_step=train_step, generator=gen)
        if self.rank != 0:
            return None
        return stats, {"policy": trainable_weights(self.policy), "heads": pack_heads(self.noise, self.value)}, gen.get_state()

    def state_dict(self) -> dict[str, Any]:
        return self.ppo.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.ppo.load_state_dict(state)

    def pid(self) -> int:
        return os.getpid()


class RemoteLearners:
    """The trainer's handle on the learner actors, with :class:`~savla.rl.ppo.PPO`'s interface."""

    def __init__(self, cfg: Any, policy: Any, noise: Any, value: Any, timeout_s: float = 300.0) -> None:
        self.rl_cfg, self.cfg = cfg, cfg.ppo  # .cfg: what savla.rl.trainer.train_iteration reads (gamma, lambda)
        self.policy, self.noise, self.value = policy, noise, value
        self.timeout_s = timeout_s
        e = cfg.engine
        acquire_cluster(e)
        try:
            check_cpus(e)
            self.actors: list[Any] = []
            self._spawn()
        except BaseException:
            release_cluster()
            raise

    def _spawn(self) -> None:
        e = self.rl_cfg.engine
        actor_cls = ray.remote(LearnerActor).options(num_cpus=e.cpus_per_learner, max_restarts=0)
        pack = ray.put(pack_policy(self.policy))
        heads = pack_heads(self.noise, self.value)
        self.actors = [actor_cls.remote(r, e.num_learners, self.rl_cfg, pack, heads) for r in range(e.num_learners)]
        address, port = ray.get(self.actors[0].rendezvous.remote())
        self._wait([a.join.remote(address, port, self.timeout_s) for a in self.actors], "joining the process group")

    def _wait(self, refs: list[Any], what: str) -> list[Any]:
        """Results in order; the first dead learner stops every rank (the others wait on it)."""
        pending, by_ref = list(refs), {}
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            try:
                by_ref[done[0]] = ray.get(done[0])
            except RayActorError as err:
                self._kill()
                raise LearnerLost(f"a learner actor died while {what} ({type(err).__name__})") from err
        return [by_ref[r] for r in refs]

    def update(self, data: Any, train_step: int, generator: torch.Generator) -> dict[str, float]:
        weights = ray.put({"policy": trainable_weights(self.policy), "heads": pack_heads(self.noise, self.value)})
        data_ref = ray.put(data)  # one copy in the object store, read by every rank
        results = self._wait([a.update.remote(weights, data_ref, train_step, generator.get_state()) for a in self.actors],
                             f"updating (training step {train_step})")
        stats, new, gen_state = results[0]
        load_trainable(self.policy, new["policy"])
        load_heads(self.noise, self.value, new["heads"])
        generator.set_state(gen_state)
        return stats

    def restart(self) -> None:
        """Fresh learners from the trainer's current weights (optimiser state: load it next)."""
        self._kill()
        self._spawn()

    def state_dict(self) -> dict[str, Any]:
        return self._wait([self.actors[0].state_dict.remote()], "saving the optimiser state")[0]

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._wait([a.load_state_dict.remote(state) for a in self.actors], "loading the optimiser state")

    def _kill(self) -> None:
        kill_actors(self.actors)
        self.actors = []

    def close(self) -> None:
        self._kill()
        release_cluster()
