"""Where work runs: ``engine.kind: local`` (subprocess vector envs) or ``ray`` (actors).

The RL trainer asks :func:`make_collector` for its rollout collector and :func:`make_learner` for
its PPO update; the engine decides where the env groups live, where policy inference runs and
where the update runs. Evaluation's fan-out (:mod:`savla.eval.ray_eval`) shares the rest of the
package: ``config`` (the ``engine.*`` keys, no Ray import), ``cluster`` (joining or starting the
Ray cluster), ``transfer`` (a policy sent to actors as config + numpy weights) and ``netns``
(Ray inside a loopback-only network namespace). Ray is imported only when ``engine.kind`` is
``ray``, so a local run never needs it installed.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from savla.envs.config import EnvConfig
from savla.errors import SavlaError
from savla.rewards import make_reward
from savla.rl.chunk_env import make_chunk_vector_env
from savla.rl.engines.config import EngineConfig
from savla.rl.ppo import PPO
from savla.rl.rollout import RolloutCollector

__all__ = ["EngineConfig", "group_sizes", "make_collector", "make_env_groups", "make_learner", "require_ray"]


def require_ray() -> None:
    """Fail with the install hint when ``engine.kind=ray`` is asked for without Ray."""
    try:
        import ray  # noqa: F401
    except ImportError:
        raise SavlaError("engine.kind=ray needs Ray: pip install 'savla[ray]'") from None


def group_sizes(num_envs: int, pipeline: bool) -> list[int]:
    """Workers per group: two (near-)halves when pipelining, else one group of all."""
    if pipeline and num_envs >= 2:
        return [num_envs - num_envs // 2, num_envs // 2]
    return [num_envs]


def make_env_groups(engine: EngineConfig, firsts: Sequence[Sequence[Any]], n_exec: int, *, asynchronous: bool,
                    env: EnvConfig) -> list[Any]:
    """One vector env per group; ``firsts[g]`` are the first episodes of group ``g``'s envs."""
    if engine.kind == "local":
        return [make_chunk_vector_env(list(first), n_exec, asynchronous=asynchronous, max_restarts=engine.max_restarts,
                                      env=env) for first in firsts]
    require_ray()
    from savla.rl.engines.ray_engine import make_ray_env_groups

    return make_ray_env_groups(engine, firsts, n_exec, env)


def make_collector(cfg: Any, policy: Any, noise: Any, value: Any, specs: list[Any], steps_per_episode: int,
                   env: EnvConfig) -> Any:
    """The rollout collector of an :class:`~savla.rl.config.RLConfig` run, on its engine, its envs made with ``env``.

    colocated (and local): a :class:`~savla.rl.rollout.RolloutCollector` in this process over the
    engine's env groups. disaggregated: the same collector inside a rollout actor, driven through a
    proxy that sends it the learner's weights before every rollout. env_worker: one such collector
    per env worker over its own share of the envs, their rollouts merged.
    """
    if cfg.engine.kind == "ray" and cfg.engine.placement == "disaggregated":
        require_ray()
        from savla.rl.engines.rollout_actor import RemoteCollector

        return RemoteCollector(cfg, policy, noise, value, specs, steps_per_episode, env)
    if cfg.engine.kind == "ray" and cfg.engine.placement == "env_worker":
        require_ray()
        from savla.rl.engines.rollout_actor import ShardedCollector

        return ShardedCollector(cfg, policy, noise, value, specs, steps_per_episode, env)
    return build_local_collector(cfg, policy, noise, value, specs, steps_per_episode, env)


def make_learner(cfg: Any, policy: Any, noise: Any, value: Any, reference: Any = None, demo_loss: Any = None) -> Any:
    """The PPO update of an :class:`~savla.rl.config.RLConfig` run: in this process
    (``engine.num_learners=0``) or in learner actors (DDP ranks when there are several).
    ``reference``: the frozen starting policy of ``ppo.ref_kl_coef`` (this process only); ``demo_loss``:
    the behaviour-cloning term of ``rl.demo_loss`` (this process only). With
    ``engine.overlap_update`` (this process only) the buffers lag the learner by one update."""
    if cfg.engine.num_learners == 0:
        return PPO(policy, noise, value, cfg.ppo, n_exec=int(policy.cfg.n_exec), reference=reference,
                   lagged=cfg.engine.overlap_update, demo_loss=demo_loss)
    require_ray()
    from savla.rl.engines.learners import RemoteLearners

    return RemoteLearners(cfg, policy, noise, value)


def build_local_collector(cfg: Any, policy: Any, noise: Any, value: Any, specs: list[Any], steps_per_episode: int,
                          env: EnvConfig, worker_specs: list[list[Any]] | None = None) -> Any:
    """A collector in this process; its env groups come from ``cfg.engine`` (every env made with ``env``).

    ``worker_specs``: the episode pool of each env (default: ``specs`` dealt out by cell).
    """
    sizes = group_sizes(cfg.rollout.num_envs, cfg.rollout.pipeline)
    pools = worker_specs or [[specs[i % len(specs)]] for i in range(sum(sizes))]
    bounds = [sum(sizes[:g]) for g in range(len(sizes) + 1)]
    firsts = [[pools[i][0] for i in range(bounds[g], bounds[g + 1])] for g in range(len(sizes))]
    vecs = make_env_groups(cfg.engine, firsts, int(policy.cfg.n_exec), asynchronous=cfg.rollout.asynchronous, env=env)
    rewards = [make_reward(cfg.reward.kind, size, cfg.reward.dense) for size in sizes]
    try:
        return RolloutCollector(vecs, policy, noise, value, rewards, specs, cfg.rollout, seed=cfg.seed,
                                episode_steps=steps_per_episode, worker_specs=worker_specs)
    except BaseException:
        for v in vecs:
            v.close()
        raise
