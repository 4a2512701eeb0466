"""An env that plays a given list of episodes, so a vector env can run an evaluation set.

Evaluation sets and few-shot training subsets are lists of ``EpisodeSpec(task, family, level,
sample)``: each episode may need a different task and perturbation. :class:`EpisodeEnv` keeps one
underlying env per (task, perturbation) and, at every reset (including a vector env's autoreset),
starts the episode named by its ``pending`` attribute, set per worker with ``VectorEnv.set_attr``.
After an episode ends, further steps hold the final observation until the worker is reset, so a
caller executing action chunks can reset finished workers at chunk boundaries (autoreset off).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from savla.errors import SavlaError


def spec_perturb(spec: Any) -> str | None:
    """The ``family:level`` string of an episode spec (None when unperturbed)."""
    family = getattr(spec, "family", None)
    if family in (None, "", "none"):
        return None
    return f"{family}:{int(spec.level)}"


class EpisodeEnv(gym.Env):
    """Delegates to a cached env per (task, perturbation); which episode comes next is ``pending``."""

    metadata = {"render_modes": []}

    def __init__(self, first: Any, make: Callable[..., gym.Env], env_kwargs: dict[str, Any] | None = None) -> None:
        self._make = make
        self._env_kwargs = dict(env_kwargs or {})
        self._envs: dict[tuple[str, str | None], gym.Env] = {}
        self.pending: Any = first
        self.current: Any = None
        self._final: tuple[Any, dict[str, Any]] | None = None
        self._final_flags: tuple[bool, bool] = (False, False)
        env = self._env_for(first)
        self.observation_space = env.observation_space
        self.action_space = env.action_space

    def _env_for(self, spec: Any) -> gym.Env:
        key = (spec.task, spec_perturb(spec))
        if key not in self._envs:
            self._envs[key] = self._make(spec.task, perturb=key[1], **self._env_kwargs)
        return self._envs[key]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if self.pending is None:
            raise SavlaError("EpisodeEnv.reset called with no pending episode; set one with set_attr('pending', ...)")
        self.current, self.pending = self.pending, None
        self._final = None
        opts = dict(options or {})
        opts["sample"] = int(self.current.sample)
        obs, info = self._env_for(self.current).reset(seed=seed, options=opts)
        info = dict(info)
        info["episode_spec"] = self.current
        return obs, info

    def step(self, action: np.ndarray):
        if self._final is not None:
            # The episode ended mid-chunk: hold still until the caller resets this worker at the
            # next chunk boundary, so every episode starts on a fresh chunk.
            obs, info = self._final
            return obs, 0.0, self._final_flags[0], self._final_flags[1], info
        obs, reward, terminated, truncated, info = self._env_for(self.current).step(action)
        if terminated or truncated:
            self._final = (obs, dict(info, held=True))
            self._final_flags = (bool(terminated), bool(truncated))
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()


def make_episode_vector_env(
    first_specs: Sequence[Any],
    *,
    asynchronous: bool = True,
    **env_kwargs: Any,
) -> gym.vector.VectorEnv:
    """One :class:`EpisodeEnv` worker per entry of ``first_specs`` (their first episodes)."""
    from savla.envs import make_env

    fns = [lambda s=s: EpisodeEnv(s, make_env, env_kwargs) for s in first_specs]
    mode = gym.vector.AutoresetMode.DISABLED  # the caller resets finished workers at chunk boundaries
    if asynchronous and len(fns) > 1:
        return gym.vector.AsyncVectorEnv(fns, autoreset_mode=mode)
    return gym.vector.SyncVectorEnv(fns, autoreset_mode=mode)
