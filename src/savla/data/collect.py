"""Collect demonstrations by running the env's scripted expert and recording successful episodes.

This is the one place in ``savla.data`` that runs environments. Episodes are spread round-robin
over the tasks (episode ``i`` runs ``tasks[i % len(tasks)]``), each with its own reset seed
``seed + i`` and perturbation sample ``i // len(tasks)``, so a file is reproducible episode by episode.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
from tqdm import tqdm

from savla import config as config_lib
from savla import envs
from savla.data.episode import Episode, EpisodeRecorder
from savla.data.hdf5 import DemoWriter
from savla.envs.experts import ActionNoise, ExpertEpisode, run_expert_episode
from savla.errors import SavlaError

log = logging.getLogger(__name__)


def record_expert_episode(env: gym.Env, expert: Any, *, task: str, seed: int, options: dict[str, Any] | None = None,
                          perturb: str | None = None, instruction: str | None = None,
                          noise: ActionNoise | None = None) -> tuple[Episode, ExpertEpisode]:
    """One scripted-expert episode (:func:`savla.envs.experts.run_expert_episode`) recorded as a demo.

    ``perturb`` labels the demo; ``instruction`` defaults to the last observation's. With ``noise``
    the env executes noisy actions and the demo records the expert's own (corrective labels).
    """
    recorder = EpisodeRecorder()
    skip = noise.steps if noise is not None and noise.drop_pushed and noise.sampler(seed) is not None else 0
    seen = 0

    def on_step(obs: dict[str, Any], action: Any, reward: float, done: bool) -> None:
        nonlocal seen
        if seen >= skip or done:  # a pushed step that ends the episode still closes the demo
            recorder.add(obs, action, reward, done)
        seen += 1

    played = run_expert_episode(env, expert, seed=seed, options=options, on_step=on_step, noise=noise)  # the recorder marks the last step done
    text = str(played.last_obs["instruction"]) if instruction is None else instruction
    return recorder.finish(task, text, perturb), played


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
    noise: ActionNoise | None = None,
) -> dict[str, Any]:
    """Run ``episodes`` expert episodes balanced over ``tasks`` and write the kept ones to ``out``.

    ``noise``: executed-action noise with the expert's actions as labels (:class:`ActionNoise`);
    recorded in the file's ``env_args``. Returns ``{episodes, successes, success_rate, saved, steps,
    out}``. The file is written atomically: an interrupted collection leaves no file (and any
    previous ``out`` untouched).
    """
    if episodes < 1:
        raise SavlaError(f"--episodes must be >= 1, got {episodes}")
    task_list = resolve_tasks(tasks, suite)
    if perturb is not None:
        envs.parse_perturb(perturb)  # fail before building any env
    env_args = {"suite": suite, "tasks": task_list, "perturb": perturb, "image_size": image_size, "max_steps": max_steps, "seed": seed}
    if noise is not None and noise.active:
        env_args["action_noise"] = config_lib.cache_dict(noise)
    plays = [_Play(task_list[i % len(task_list)], perturb, seed + i, {"sample": i // len(task_list)}) for i in range(episodes)]
    return _record_plays(plays, out, env_args, suite=suite, image_size=image_size, max_steps=max_steps,
                         progress=progress, keep_failures=keep_failures, noise=noise)


@dataclass(frozen=True)
class _Play:
    """One expert episode to record: its task, perturbation cell, reset seed and reset options."""

    task: str
    perturb: str | None
    seed: int
    options: dict[str, Any]


def _record_plays(plays: Sequence[_Play], out: str | Path, env_args: dict[str, Any], *, suite: str, image_size: int,
                  max_steps: int | None, progress: bool, keep_failures: bool,
                  noise: ActionNoise | None = None) -> dict[str, Any]:
    """Play the expert once per entry of ``plays`` (one env per task and cell) and write the kept episodes to ``out``."""
    cache: dict[tuple[str, str | None], tuple[gym.Env, Any]] = {}
    successes = saved = steps = 0
    try:
        with DemoWriter(out, env_args=env_args) as writer, tqdm(
            total=len(plays), desc="collect", unit="ep", disable=not progress, dynamic_ncols=True
        ) as bar:
            for i, play in enumerate(plays):
                key = (play.task, play.perturb)
                if key not in cache:
                    env = envs.make_env(play.task, suite=suite, perturb=play.perturb, image_size=image_size, max_steps=max_steps)
                    cache[key] = (env, envs.make_expert(env))
                    fingerprint = getattr(env.unwrapped, "fingerprint", None)
                    if fingerprint:  # lets training notice demos from another version of the env
                        writer.env_args.setdefault("env_fingerprints", {})[play.task] = fingerprint
                env, expert = cache[key]
                episode, played = record_expert_episode(env, expert, task=play.task, seed=play.seed, options=play.options,
                                                        perturb=play.perturb, noise=noise)
                successes += played.success
                if played.success or keep_failures:
                    writer.add(episode)
                    saved += 1
                    steps += len(episode)
                bar.set_postfix(success=f"{successes}/{i + 1}", refresh=False)
                bar.update(1)
    finally:
        for env, _ in cache.values():
            env.close()
    if saved == 0:
        log.warning("no episode was kept: %s holds no demos", out)
    return {
        "episodes": len(plays),
        "successes": successes,
        "success_rate": successes / len(plays),
        "saved": saved,
        "steps": steps,
        "out": str(out),
    }


def collect_start_demos(
    specs: Sequence[Any],
    out: str | Path,
    image_size: int = 64,
    max_steps: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """The scripted expert played once from each of ``specs``' own starts, its successes written to ``out``.

    A spec (:class:`savla.envs.eval_sets.EpisodeSpec`) names the task, the perturbation sample, the
    pinned scene (``env_seed``) and the fraction of the offset played (``scale``), so the demos start
    exactly where an RL run's training starts do (for ``rl.demo_loss`` on the few-shot subset itself,
    with no sample from outside it). Tabletop suite only. Same return value as :func:`collect_demos`.
    """
    if not specs:
        raise SavlaError("collect_start_demos needs at least one start")
    unpinned = [s for s in specs if getattr(s, "env_seed", None) is None]
    if unpinned:
        raise SavlaError(f"start {unpinned[0]} is not pinned (env_seed unset): its scene would depend on the caller's seed")
    cells = sorted({s.perturb or "none" for s in specs})
    env_args = {"suite": "tabletop", "tasks": sorted({s.task for s in specs}), "perturb": ",".join(cells),
                "image_size": image_size, "max_steps": max_steps, "starts": len(specs)}
    plays = [_Play(s.task, s.perturb, **s.reset_kwargs()) for s in specs]
    return _record_plays(plays, out, env_args, suite="tabletop", image_size=image_size, max_steps=max_steps,
                         progress=progress, keep_failures=False)
