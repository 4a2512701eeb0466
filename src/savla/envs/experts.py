"""Play the scripted expert of a suite: the one episode runner behind demos, checks and plots.

Every caller of an expert episode goes through :func:`run_expert_episode`: demo collection
(:mod:`savla.data.collect`, LIBERO demos in :mod:`savla.data.libero_demos`) records each step
through ``on_step``; the expert's success rate (:func:`evaluate_expert`, ``savla envs expert``),
the dense-reward phase plot and the LIBERO measurements read the geometry and the outcome.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from savla import config as config_lib
from savla.envs import make_env, make_expert
from savla.errors import SavlaError

# (observation the action was chosen from, action (7,), reward, episode ended with this step)
StepCallback = Callable[[dict[str, Any], np.ndarray, float, bool], None]


@dataclass
class ExpertEpisode:
    """What one scripted-expert episode did."""

    geometries: list[dict[str, Any]] = field(default_factory=list)  # T + 1 entries: reset, then each step
    success: bool = False  # the task predicate held at some state of the episode
    last_obs: dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def steps(self) -> int:
        return len(self.geometries) - 1


POSE_DIMS = 6  # an action's hand-motion part (position 3 + rotation 3); the last entry is the gripper


@dataclass(frozen=True)
class ActionNoise:
    """Noise on the actions a scripted expert *executes*, while the demo records the action the expert
    chose (DART-style corrective demos, Laskey et al. 2017).

    Why: clean demos only visit the states near the expert's own path, so a cloned policy that starts
    a few centimetres off it (``robot_init``) meets states no demo shows. Executing noisy actions
    pushes the hand off the path and the recorded labels are the expert's corrections from there.
    The noise is on the hand's motion only (the first :data:`POSE_DIMS` entries, in action units,
    i.e. times ``max_dpos`` metres / ``max_drot`` radians per step), never on the gripper, and each
    draw is held for ``hold`` steps, so that it moves the hand by several steps' worth before the
    expert answers (a push), not by a jitter the controller averages out.
    """

    std: float = 0.0
    """Standard deviation of each pose entry of the executed action's noise; 0 = clean demos."""
    hold: int = 1
    """Steps each noise draw is executed for."""
    fraction: float = 1.0
    """Share of episodes played with noise (each episode decides from its own seed); the others are clean."""
    steps: int = 0
    """Noise on the first this many steps of an episode only (0 = every step). Noise through a grasp or
    a placement makes most episodes fail (and failed episodes are not kept); noise on the approach
    only covers the starts and paths a displaced hand takes, which is what a cloned policy lacks."""

    drop_pushed: bool = config_lib.added_setting(False)
    """Leave the pushed first ``steps`` steps of a noisy episode out of its demo, so that it starts where
    the push left the hand. Why: a chunked policy learns the next several labels from each state, and the
    labels of a pushed step's chunk answer pushes that no observation foretells; from the last push on,
    every label is the expert's answer to what the hand will actually meet. Needs ``steps`` > 0."""

    def __post_init__(self) -> None:
        if self.std < 0 or self.hold < 1 or self.steps < 0 or not 0.0 <= self.fraction <= 1.0:
            raise SavlaError(f"action noise needs std >= 0, hold >= 1, steps >= 0 and 0 <= fraction <= 1; got "
                             f"std={self.std}, hold={self.hold}, steps={self.steps}, fraction={self.fraction}")
        if self.drop_pushed and self.steps == 0:
            raise SavlaError("action noise drop_pushed needs steps > 0 (the pushed steps to leave out)")

    @property
    def active(self) -> bool:
        return self.std > 0 and self.fraction > 0

    def sampler(self, seed: int) -> Callable[[int], np.ndarray] | None:
        """The noise of the episode reset with ``seed`` as a function of the step (None: played clean).

        Drawn from a generator of its own (seeded by the episode seed), so the env's and the expert's
        randomness are those of the clean episode and a demo file stays reproducible episode by episode.
        """
        if not self.active:
            return None
        rng = np.random.default_rng([seed, zlib.crc32(b"savla-action-noise")])
        if rng.random() >= self.fraction:
            return None
        draws: list[np.ndarray] = []

        def noise(step: int) -> np.ndarray:
            out = np.zeros(POSE_DIMS + 1, dtype=np.float32)
            if self.steps and step >= self.steps:
                return out
            while len(draws) <= step // self.hold:
                draws.append(rng.normal(0.0, self.std, size=POSE_DIMS))
            out[:POSE_DIMS] = draws[step // self.hold]
            return out

        return noise


def run_expert_episode(
    env: gym.Env,
    expert: Any,
    *,
    seed: int,
    options: dict[str, Any] | None = None,
    steps_after_success: int | None = None,
    on_step: StepCallback | None = None,
    noise: ActionNoise | None = None,
) -> ExpertEpisode:
    """Reset ``env`` with ``seed`` and ``options``, let ``expert`` act until the episode ends.

    ``steps_after_success``: stop this many steps after the first success (for envs built with
    ``terminate_on_success=False``, e.g. to watch the expert retreat); None runs to the env's end.
    ``on_step`` sees every transition (a demo recorder's ``add``) with the action the expert chose;
    with ``noise`` the env executes that action plus the noise (clipped to the action box).
    """
    obs, info = env.reset(seed=seed, options=options)
    expert.reset()
    geometries = [dict(info["geometry"])]
    success = bool(info["geometry"]["success"])
    since_success = 0
    push = noise.sampler(seed) if noise is not None else None
    step = 0
    while True:
        action = np.asarray(expert.act(obs, info), dtype=np.float32)  # (7,)
        executed = action if push is None else np.clip(action + push(step), -1.0, 1.0).astype(np.float32)
        step += 1
        next_obs, reward, terminated, truncated, info = env.step(executed)
        done = bool(terminated or truncated)
        if on_step is not None:
            on_step(obs, action, float(reward), done)
        geometries.append(dict(info["geometry"]))
        success = success or bool(info["geometry"]["success"])
        since_success += success
        obs = next_obs
        if done or (steps_after_success is not None and since_success > steps_after_success):
            break
    return ExpertEpisode(geometries=geometries, success=success, last_obs=obs)


def evaluate_expert(tasks: list[str], perturb: str | None, episodes: int, seed: int = 0, image_size: int = 32) -> dict[str, Any]:
    """The tabletop expert's success rate per task over ``episodes`` seeds (sample = seed, for perturbed runs)."""
    per_task: dict[str, float] = {}
    failures: list[dict[str, Any]] = []
    for task in tasks:
        env = make_env(task, image_size=image_size)
        expert = make_expert(env)
        wins = 0
        try:
            for s in range(seed, seed + episodes):
                out = run_expert_episode(env, expert, seed=s, options={"sample": s, "perturb": perturb})
                wins += out.success
                if not out.success:
                    failures.append({"task": task, "seed": s, "success": False, "steps": out.steps,
                                     "attempts": expert.attempts + 1, "phase": expert.phase})
        finally:
            env.close()
        per_task[task] = wins / episodes
    total = sum(per_task.values()) / max(len(per_task), 1)
    return {"perturb": perturb or "none", "episodes_per_task": episodes, "success": total, "per_task": per_task, "failures": failures}
