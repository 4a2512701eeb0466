"""Collect demonstrations by running the env's scripted expert and recording successful episodes.

This is the one place in ``savla.data`` that runs environments. Episodes are spread round-robin
over the tasks (episode ``i`` runs ``tasks[i % len(tasks)]``), each with its own reset seed
``seed + i`` and perturbation sample ``i // len(tasks)``, so a file is reproducible episode by episode.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from savla import envs
from savla.data.episode import Episode, EpisodeRecorder
from savla.data.hdf5 import DemoWriter
from savla.errors import SavlaError

log = logging.getLogger(__name__)


@dataclass
class ExpertRollout:
    """One scripted-expert episode: the recorded demo and the geometry of every state."""

    episode: Episode | None  # None when not recorded
    geometries: list[dict[str, Any]] = field(default_factory=list)  # T + 1 entries: reset, then each step
    success: bool = False

    @property
    def steps(self) -> int:
        return len(self.geometries) - 1


def run_expert_episode(
    env: gym.Env,
    expert: Any,
    *,
    task: str,
    seed: int,
    sample: int | None = None,
    perturb: str | None = None,
    record: bool = True,
    steps_after_success: int | None = None,
) -> ExpertRollout:
    """Reset ``env``, let ``expert`` act until the episode ends, return what happened.

    ``steps_after_success``: stop this many steps after the first success (for envs built with
    ``terminate_on_success=False``, e.g. to watch the expert retreat); None runs to the env's end.
    """
    options = {} if sample is None else {"sample": int(sample)}
    obs, info = env.reset(seed=seed, options=options)
    expert.reset()
    recorder = EpisodeRecorder() if record else None
    geometries = [dict(info["geometry"])]
    success = bool(info["geometry"]["success"])
    since_success = 0
    while True:
        action = np.asarray(expert.act(obs, info), dtype=np.float32)  # (7,)
        next_obs, reward, terminated, truncated, info = env.step(action)
        done = bool(terminated or truncated)
        if recorder is not None:
            recorder.add(obs, action, float(reward), done)
        geometries.append(dict(info["geometry"]))
        success = success or bool(info["geometry"]["success"])
        since_success += success
        obs = next_obs
        if done or (steps_after_success is not None and since_success > steps_after_success):
            break  # the recorder marks the last step done
    episode = recorder.finish(task, str(obs["instruction"]), perturb) if recorder is not None else None
    return ExpertRollout(episode=episode, geometries=geometries, success=success)


def resolve_tasks(tasks: Sequence[str] | None, suite: str = "tabletop") -> list[str]:
    """``None`` or empty -> every task of the suite; unknown names -> one-line error."""
    known = list(envs.list_tasks(suite))
    if not tasks:
        return known
    unknown = [t for t in tasks if t not in known]
    if unknown:
        raise SavlaError(f"unknown {suite} task '{unknown[0]}'; run `savla envs list` to see the tasks")
    return list(tasks)


def collect_demos(
    tasks: Sequence[str] | None,
    episodes: int,
    out: str | Path,
    perturb: str | None = None,
    seed: int = 0,
    image_size: int = 64,
    max_steps: int | None = None,
    progress: bool = True,
    keep_failures: bool = False,
    suite: str = "tabletop",
) -> dict[str, Any]:
    """Run ``episodes`` expert episodes balanced over ``tasks`` and write the kept ones to ``out``.

    Returns ``{episodes, successes, success_rate, saved, steps, out}``. The file is written
    atomically: an interrupted collection leaves no file (and any previous ``out`` untouched).
    """
    if episodes < 1:
        raise SavlaError(f"--episodes must be >= 1, got {episodes}")
    task_list = resolve_tasks(tasks, suite)
    if perturb is not None:
        envs.parse_perturb(perturb)  # fail before building any env
    env_args = {"suite": suite, "tasks": task_list, "perturb": perturb, "image_size": image_size, "max_steps": max_steps, "seed": seed}
    cache: dict[str, tuple[gym.Env, Any]] = {}
    successes = saved = steps = 0
    try:
        with DemoWriter(out, env_args=env_args) as writer, tqdm(
            total=episodes, desc="collect", unit="ep", disable=not progress, dynamic_ncols=True
        ) as bar:
            for i in range(episodes):
                task = task_list[i % len(task_list)]
                if task not in cache:
                    env = envs.make_env(task, suite=suite, perturb=perturb, image_size=image_size, max_steps=max_steps)
                    cache[task] = (env, envs.make_expert(env))
                    fingerprint = getattr(env.unwrapped, "fingerprint", None)
                    if fingerprint:  # lets training notice demos from another version of the env
                        writer.env_args.setdefault("env_fingerprints", {})[task] = fingerprint
                env, expert = cache[task]
                rollout = run_expert_episode(
                    env, expert, task=task, seed=seed + i, sample=i // len(task_list), perturb=perturb
                )
                successes += rollout.success
                if rollout.episode is not None and (rollout.success or keep_failures):
                    writer.add(rollout.episode)
                    saved += 1
                    steps += len(rollout.episode)
                bar.set_postfix(success=f"{successes}/{i + 1}", refresh=False)
                bar.update(1)
    finally:
        for env, _ in cache.values():
            env.close()
    if saved == 0:
        log.warning("no episode was kept: %s holds no demos", out)
    return {
        "episodes": episodes,
        "successes": successes,
        "success_rate": successes / episodes,
        "saved": saved,
        "steps": steps,
        "out": str(out),
    }
