"""Where rollouts run: ``engine.kind: local|ray`` and the Ray cluster's knobs.

A plain dataclass with no Ray import, so configs that never ask for Ray never load it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass
class EngineConfig:
    """The execution engine of env workers (and of evaluation fan-out)."""

    kind: Literal["local", "ray"] = "local"
    """local: vector envs in subprocesses of this machine; ray: env workers as Ray actors."""
    address: str | None = None
    """Ray cluster to join (``auto`` or ``HOST:PORT`` of ``ray start --head``); None starts a private one."""
    num_env_workers: int = 2
    """Ray actors that step envs; each holds a share of ``rollout.num_envs`` (eval: of the episodes)."""
    placement: Literal["colocated", "disaggregated", "env_worker"] = "colocated"
    """Where policy inference runs. colocated: in the learner process, batched over every env
    worker (no weight copies); disaggregated: in a rollout actor that holds a copy of the policy and
    receives the learner's weights after each update, so the learner's device only trains;
    env_worker: every env worker holds a policy copy and plays its share of the envs on its own
    (inference and stepping in one process, no per-chunk round trips; weights broadcast per update)."""
    num_learners: int = 0
    """0: the PPO update runs in the ``savla train rl`` process. 1: in a learner actor. >= 2: that
    many learner actors as torch.distributed (gloo) DDP ranks, each scoring a share of every
    minibatch; gradients all-reduced, so the step equals one learner's."""
    overlap_update: bool = False
    """Run iteration k's PPO update in a background thread of this process while iteration k+1's
    rollout plays with an acting copy of the trained parts (the weights of before update k): an
    iteration then takes about max(rollout, update) on two cores instead of their sum. A policy lag
    of one: buffer k+1 stores that older policy's log-probs and PPO's ratio (and clip) is taken
    against them. The pipeline drains at checkpoint iterations and the last one (the rollout after a
    checkpointed update uses its weights), so ``--resume`` replays the uninterrupted run. The rollout's
    inference keeps its threads (``rollout.policy_threads``) and the update runs on as many (not
    ``torch_threads``: MKL's thread count is one per process, and one count on both sides keeps a
    seeded run exact). Costs one copy of the trained weights (the frozen encoders are shared). ``kind: local``
    only (the update and the rollout share this process's parts)."""
    cpus_per_learner: float = 1.0
    """Ray CPU resource each learner actor asks for."""
    max_restarts: int = 3
    """Times each env worker (a Ray actor, or a local subprocess with ``kind: local``) may be replaced
    after it dies; its running episodes are dropped and counted (``rollout/dropped_episodes``)."""
    cpus_per_env_worker: float = 1.0
    """Ray CPU resource each env worker asks for (one simulator process per core is the intended layout)."""
    cpus_per_rollout_worker: float = 1.0
    """Ray CPU resource of the rollout actor (placement disaggregated)."""
    num_cpus: int | None = None
    """CPUs of the private cluster started when ``address`` is None (None = every core)."""
    namespace: str = "savla"
    """Ray namespace this run's jobs and actors live in (keeps runs sharing a cluster apart)."""

    def __post_init__(self) -> None:
        if self.kind not in ("local", "ray"):
            raise ValueError(f"engine.kind must be local or ray, got {self.kind!r}")
        if self.placement not in ("colocated", "disaggregated", "env_worker"):
            raise ValueError(f"engine.placement must be colocated, disaggregated or env_worker, got {self.placement!r}")
        if self.num_learners < 0:
            raise ValueError("engine.num_learners must be >= 0 (0 = the update runs in the trainer process)")
        if self.num_learners and self.kind != "ray":
            raise ValueError("engine.num_learners >= 1 runs learner actors on Ray; set engine.kind=ray (or num_learners=0)")
        if self.overlap_update and self.kind != "local":
            raise ValueError("engine.overlap_update runs the update in a thread of the trainer beside a local rollout; "
                             "set engine.kind=local (or engine.overlap_update=false)")
        if self.num_env_workers < 1:
            raise ValueError("engine.num_env_workers must be >= 1")
        if self.max_restarts < 0:
            raise ValueError("engine.max_restarts must be >= 0")
        if min(self.cpus_per_env_worker, self.cpus_per_rollout_worker, self.cpus_per_learner) < 0:
            raise ValueError("engine.cpus_per_env_worker, cpus_per_rollout_worker and cpus_per_learner must be >= 0")
        if self.num_cpus is not None and self.num_cpus < 1:
            raise ValueError("engine.num_cpus must be >= 1 (or null = every core)")

    def ray_cpus(self) -> dict[str, float]:
        """Ray CPUs each kind of actor of one RL run asks for. They all live at the same time, so a
        cluster must fit their sum: checking one kind at a time let a run whose learners and env
        workers together overfill the cluster wait for ever."""
        parts = {"env workers": self.num_env_workers * self.cpus_per_env_worker}
        if self.placement == "disaggregated":
            parts["rollout actor"] = self.cpus_per_rollout_worker
        if self.num_learners:
            parts["learner actors"] = self.num_learners * self.cpus_per_learner
        return parts
