"""How much the policy in the loop costs: bare vector-env rate vs. RL rollout rate, in one run.

``bare``: the env package's vector env (:func:`savla.envs.make_vector_env`) stepped with random
actions, one step per call, gymnasium's autoreset. ``chunk``: the RL workers
(:mod:`savla.rl.chunk_env`) with random chunks, no policy. ``rollout``: the real
:class:`~savla.rl.rollout.RolloutCollector` (prefix encoding, chain sampling, value, dense reward,
buffer). All three run the same tasks with the same number of workers, measured after a warm-up.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from savla.envs import list_tasks, make_vector_env
from savla.envs.config import EnvConfig
from savla.envs.eval_sets import make_eval_set
from savla.models.checkpoint import load_policy
from savla.models.noise import ExplorationNoise, NoiseConfig
from savla.models.policy import FlowMatchingPolicy, PolicyConfig
from savla.models.value import ValueHead
from savla.rewards import make_reward
from savla.rl.chunk_env import make_chunk_vector_env
from savla.rl.engines import group_sizes
from savla.rl.rollout import RolloutCollector, RolloutConfig

log = logging.getLogger(__name__)


def _tasks(num_envs: int) -> list[str]:
    names = list_tasks()
    return [names[i % len(names)] for i in range(num_envs)]


def bare_rate(tasks: list[str], steps: int, asynchronous: bool = True, env: EnvConfig | None = None) -> float:
    """Env steps per second of the plain vector env under random actions, every env made with ``env``."""
    vec = make_vector_env(tasks, asynchronous=asynchronous, **(env or EnvConfig()).constructor_kwargs())
    try:
        vec.reset(seed=0)
        rng = np.random.default_rng(0)
        vec.step(rng.uniform(-1, 1, (len(tasks), 7)).astype(np.float32))  # warm-up
        t0 = time.perf_counter()
        for _ in range(steps):
            vec.step(rng.uniform(-1, 1, (len(tasks), 7)).astype(np.float32))
        return steps * len(tasks) / (time.perf_counter() - t0)
    finally:
        vec.close()


def chunk_rate(vec: Any, specs: list[Any], n_exec: int, chunks: int) -> float:
    """Env steps per second of the chunk workers under random chunks (resets at boundaries)."""
    n = vec.num_envs
    rng = np.random.default_rng(0)
    vec.set_attr("pending", [specs[i % len(specs)] for i in range(n)])
    vec.reset(seed=list(range(n)))
    steps, t0 = 0, time.perf_counter()
    for c in range(chunks):
        _, _, te, tr, info = vec.step(rng.uniform(-1, 1, (n, n_exec, 7)).astype(np.float32))
        steps += int(np.sum(info["executed"]))
        done = np.asarray(te) | np.asarray(tr)
        if done.any():
            vec.set_attr("pending", [specs[i % len(specs)] if done[i] else None for i in range(n)])
            vec.reset(seed=[1000 + c * n + i if done[i] else None for i in range(n)], options={"reset_mask": done})
    return steps / (time.perf_counter() - t0)


def rollout_rate(policy: Any, specs: list[Any], num_envs: int, iterations: int, chunks_per_iter: int,
                 asynchronous: bool, pipeline: bool, noise: str, policy_threads: int = 0) -> dict[str, float]:
    """Env steps per second of the RL collector (policy in the loop), after one warm-up iteration."""
    n_exec, image_size = int(policy.cfg.n_exec), int(policy.cfg.image_size)
    sizes = group_sizes(num_envs, pipeline)
    vecs = [make_chunk_vector_env([specs[i % len(specs)] for i in range(k)], n_exec, asynchronous=asynchronous,
                                  env=EnvConfig(image_size=image_size)) for k in sizes]
    cfg = RolloutConfig(num_envs=num_envs, chunks_per_iter=chunks_per_iter, asynchronous=asynchronous, pipeline=pipeline,
                        policy_threads=policy_threads)
    head = ExplorationNoise(NoiseConfig(mode=noise), policy.feature_width, int(policy.cfg.action_dim))
    value = ValueHead(policy.pooled_width)
    collector = RolloutCollector(vecs, policy, head, value, [make_reward("dense", k) for k in sizes], specs, cfg,
                                 seed=0, episode_steps=chunks_per_iter * n_exec)
    try:
        collector.collect(0)  # warm-up: instruction embeddings, allocator, worker start-up
        steps = wall = wait = pol = 0.0
        for it in range(iterations):
            _, stats = collector.collect(it)
            steps += stats["rollout/env_steps"]
            wall += stats["time/rollout_s"]
            wait += stats["time/env_wait_s"]
            pol += stats["time/policy_s"]
    finally:
        collector.close()
    chunks = iterations * chunks_per_iter
    return {"env_steps_per_s": steps / wall, "policy_ms_per_chunk": 1e3 * pol / chunks, "env_wait_ms_per_chunk": 1e3 * wait / chunks,
            "threads": float(collector.inference_threads)}


def bench_rollout(
    num_envs: int = 2,
    iterations: int = 3,
    *,
    chunks_per_iter: int = 8,
    policy_path: str | Path | None = None,
    asynchronous: bool = True,
    noise: str = "scan",
    policy_threads: int = 0,
) -> dict[str, float]:
    """Bare, chunk-worker and policy-in-the-loop env rates (serial and pipelined); a flat dict."""
    policy = load_policy(policy_path) if policy_path else FlowMatchingPolicy(PolicyConfig()).eval()
    policy.freeze_for_rl()
    n_exec, image_size = int(policy.cfg.n_exec), int(policy.cfg.image_size)
    tasks = _tasks(num_envs)
    specs = make_eval_set(sorted(set(tasks)), ["none"], [], 1, 0)
    bare = bare_rate(tasks, iterations * chunks_per_iter * n_exec, asynchronous, EnvConfig(image_size=image_size))
    vec = make_chunk_vector_env([specs[i % len(specs)] for i in range(num_envs)], n_exec, asynchronous=asynchronous,
                                env=EnvConfig(image_size=image_size))
    try:
        chunk = chunk_rate(vec, specs, n_exec, iterations * chunks_per_iter)
    finally:
        vec.close()
    serial = rollout_rate(policy, specs, num_envs, iterations, chunks_per_iter, asynchronous, False, noise, policy_threads)
    piped = (rollout_rate(policy, specs, num_envs, iterations, chunks_per_iter, asynchronous, True, noise, policy_threads)
             if num_envs >= 2 else serial)
    best = max(serial["env_steps_per_s"], piped["env_steps_per_s"])
    return {
        "num_envs": float(num_envs),
        "serial_torch_threads": serial["threads"],
        "pipelined_torch_threads": piped["threads"],
        "policy_ms_per_chunk": serial["policy_ms_per_chunk"],
        "chunk_env_steps_per_s": chunk,
        "rollout_serial_env_steps_per_s": serial["env_steps_per_s"],
        "rollout_pipelined_env_steps_per_s": piped["env_steps_per_s"],
        "bare_env_steps_per_s": bare,
        "rollout_env_steps_per_s": best,
        "ratio": best / bare,
    }
