"""The Ray cluster a run uses: join one (``engine.address``) or start a private one, once per process.

Every Ray user in savla (RL env workers, rollout actors, learners, evaluation fan-out) goes through
:func:`acquire_cluster` / :func:`release_cluster`, so one process shares one connection and a
private cluster stops when its last user closes.
"""

from __future__ import annotations

import itertools
import logging
from typing import Any

import numpy as np
import ray
from ray.exceptions import RayActorError

from savla.rl.engines.config import EngineConfig
from savla.errors import SavlaError

log = logging.getLogger(__name__)


def start_private_cluster(num_cpus: int | None, namespace: str, attempts: int = 3) -> None:
    """``ray.init`` of a single-machine cluster, retried: on a loaded machine its raylet can miss
    Ray's fixed 30 s start-up window. No dashboard (it needs extra packages and a port)."""
    for attempt in range(1, attempts + 1):
        try:
            ray.init(num_cpus=num_cpus, namespace=namespace, include_dashboard=False, log_to_driver=False)
            return
        except Exception as err:  # Ray raises a plain Exception for this one case; anything else propagates
            if "timed out during startup" not in str(err) or attempt == attempts:
                raise
            log.warning("ray start-up timed out (attempt %d/%d); retrying", attempt, attempts)
            ray.shutdown()


class _Session:
    """Joins (or starts) the cluster once per process and leaves when its last user closes."""

    users = 0
    started = False

    @classmethod
    def acquire(cls, cfg: EngineConfig) -> None:
        if not ray.is_initialized():
            if cfg.address:
                ray.init(address=cfg.address, namespace=cfg.namespace, log_to_driver=False)
            else:
                start_private_cluster(cfg.num_cpus, cfg.namespace)
                cls.started = True
            log.info("ray cluster resources: %s", ray.cluster_resources())
        cls.users += 1

    @classmethod
    def release(cls) -> None:
        cls.users = max(0, cls.users - 1)
        if cls.users == 0 and cls.started:
            ray.shutdown()
            cls.started = False


acquire_cluster = _Session.acquire
release_cluster = _Session.release


def check_cpus(engine: EngineConfig) -> None:
    """Fail fast when a private cluster can never host all of the run's actors at once (Ray would wait for ever)."""
    parts = engine.ray_cpus()
    needed = sum(parts.values())
    total = float(ray.cluster_resources().get("CPU", 0.0))
    if needed <= total:
        return
    listed = ", ".join(f"{name} {cpus:g}" for name, cpus in parts.items())
    msg = (f"the run's actors ask for {needed:g} Ray CPUs ({listed}) but the cluster has {total:g}; lower "
           "engine.num_env_workers or engine.cpus_per_env_worker / cpus_per_rollout_worker / cpus_per_learner, or add nodes")
    if _Session.started:
        raise SavlaError(msg)
    log.warning("%s (waiting for the cluster to grow)", msg)


def kill_actors(actors: list[Any]) -> None:
    """Stop these actors for good (no restart); one that is already gone is skipped."""
    for a in actors:
        try:
            ray.kill(a, no_restart=True)
        except RayActorError:
            pass


def split(n: int, parts: int) -> list[tuple[int, int]]:
    """``parts`` contiguous near-equal slices of ``range(n)`` (the first ones one longer)."""
    bounds = np.cumsum([0] + [n // parts + (i < n % parts) for i in range(parts)])
    return [(int(a), int(b)) for a, b in itertools.pairwise(bounds)]
