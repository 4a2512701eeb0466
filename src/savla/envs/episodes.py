"""An env that plays a given list of episodes, so a vector env can run an evaluation set.

Evaluation sets and few-shot training subsets are lists of ``EpisodeSpec(task, family, level,
sample)``: each episode may need a different task and perturbation. :class:`EpisodeEnv` keeps one
underlying env per task (the perturbation is a reset option) and, at every reset (including a vector env's autoreset),
starts the episode named by its ``pending`` attribute, set per worker with ``VectorEnv.set_attr``.
After an episode ends, further steps hold the final observation until the worker is reset, so a
caller executing action chunks resets finished workers at chunk boundaries (``reset_mask``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from savla.envs import make_env
from savla.envs.config import TABLETOP, EnvConfig
from savla.envs.vector import configure_worker_threads
from savla.errors import SavlaError


def spec_perturb(spec: Any) -> str | None:
    """The ``family:level`` string of an episode spec (None when unperturbed)."""
    family = getattr(spec, "family", None)
    if family in (None, "", "none"):
        return None
    return f"{family}:{int(spec.level)}"


class EpisodeEnv(gym.Env):
    """Delegates to a cached env per task; which episode comes next is ``pending``."""

    metadata = {"render_modes": []}

    def __init__(self, first: Any, make: Callable[[str, EnvConfig], gym.Env], env: EnvConfig | None = None) -> None:
        self._make = make
        self._settings = env or EnvConfig()
        self._envs: dict[str, gym.Env] = {}
        self.pending: Any = first
        self.current: Any = None
        self._final: tuple[Any, dict[str, Any]] | None = None
        self._render_images = True
        self.record_video = False
        """True while this worker plays an episode whose video is kept: :meth:`video_frame` renders."""
        env = self._env_for(first)
        self.observation_space = env.observation_space
        self.action_space = env.action_space

    def _env_for(self, spec: Any) -> gym.Env:
        if spec.task not in self._envs:
            if self._settings.suite != TABLETOP:
                # a LIBERO simulator holds 1-2 GB and each LIBERO-PLUS perturbation is a task: keep one
                for env in self._envs.values():
                    env.close()
                self._envs.clear()
            env = self._make(spec.task, self._settings)
            if hasattr(env.unwrapped, "render_images"):
                env.unwrapped.render_images = self._render_images
            self._envs[spec.task] = env
        return self._envs[spec.task]

    @property
    def active_env(self) -> gym.Env:
        """The env playing the current episode (for in-process inspection, e.g. an expert)."""
        return self._env_for(self.current)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if self.pending is None:
            raise SavlaError("EpisodeEnv.reset called with no pending episode; set one with set_attr('pending', ...)")
        self.current, self.pending = self.pending, None
        self._final = None
        opts = dict(options or {})
        opts.update(sample=int(self.current.sample), perturb=spec_perturb(self.current))
        scale = float(getattr(self.current, "scale", 1.0))
        if scale != 1.0:  # a curriculum step (rollout.curriculum); absent otherwise, so every other reset is as before
            opts["perturb_scale"] = scale
        pinned = getattr(self.current, "env_seed", None)  # a spec may fix its whole initial state
        obs, info = self._env_for(self.current).reset(seed=seed if pinned is None else int(pinned), options=opts)
        return obs, dict(info, episode_done=False, terminated=False, held=False)

    def step(self, action: np.ndarray):
        """Step the current episode; its end is reported in ``info``, never to the vector env.

        ``info["episode_done"]`` is True from the step the episode ends on, and ``info["held"]``
        on the steps after it, which hold the final observation without simulating. The vector
        env never sees a done flag, so it never autoresets; the caller resets at chunk boundaries.
        """
        if self._final is not None:
            obs, info = self._final
            return obs, 0.0, False, False, info
        obs, reward, terminated, truncated, info = self._env_for(self.current).step(action)
        info = dict(info, episode_done=bool(terminated or truncated), terminated=bool(terminated), held=False)
        if terminated or truncated:
            self._final = (obs, dict(info, held=True))
        return obs, reward, False, False, info

    @property
    def render_images(self) -> bool:
        """False: the inner steps of a chunk skip camera renders (see ChunkEnv)."""
        return self._render_images

    @render_images.setter
    def render_images(self, on: bool) -> None:
        self._render_images = bool(on)
        for env in self._envs.values():  # applied at once, so no later reset or step sees a stale switch
            if hasattr(env.unwrapped, "render_images"):
                env.unwrapped.render_images = self._render_images

    def refresh_observation(self) -> Any:
        """The current episode's observation rendered now, or None when its env cannot skip renders."""
        env = self._env_for(self.current).unwrapped
        if not hasattr(env, "refresh_observation"):
            return None
        obs = env.refresh_observation()
        if self._final is not None:
            self._final = (obs, self._final[1])
        return obs

    def video_frame(self) -> np.ndarray | None:
        """The current episode's agentview at the env's ``video_size`` while :attr:`record_video`
        is set, else None (so a vector env's ``call`` costs a render only where a video is kept)."""
        if not self.record_video:
            return None
        env = self._env_for(self.current).unwrapped
        if not hasattr(env, "video_frame"):
            raise SavlaError(f"{type(env).__name__} renders no video frames; video_size is for the tabletop suite")
        return env.video_frame()

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()


def make_episode_vector_env(
    first_specs: Sequence[Any],
    *,
    asynchronous: bool = True,
    render_threads: int = 1,
    env: EnvConfig | None = None,
) -> gym.vector.VectorEnv:
    """One :class:`EpisodeEnv` worker per entry of ``first_specs`` (their first episodes), each env
    made with the settings ``env``."""
    mode = gym.vector.AutoresetMode.DISABLED  # the caller resets finished workers at chunk boundaries
    if asynchronous and len(first_specs) > 1:
        fns = [functools.partial(_worker, s, render_threads, env) for s in first_specs]
        # Text spaces cannot live in shared memory; forkserver so no GL state is inherited.
        return gym.vector.AsyncVectorEnv(fns, shared_memory=False, context="forkserver", autoreset_mode=mode)
    return gym.vector.SyncVectorEnv([functools.partial(EpisodeEnv, s, make_env, env) for s in first_specs], autoreset_mode=mode)


def _worker(first: Any, render_threads: int, env: EnvConfig | None) -> EpisodeEnv:
    """Runs in the worker process: one rendering thread per worker, before any GL context exists."""
    configure_worker_threads(render_threads)
    return EpisodeEnv(first, make_env, env)
