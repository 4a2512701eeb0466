"""Shared fixtures for the env tests: tiny images keep rendering out of the time budget."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402

from savla.envs import make_env  # noqa: E402


@pytest.fixture
def small_env():
    """A factory of 16x16 envs that are closed after the test."""
    made = []

    def factory(task: str = "left-cube-plate", **kwargs):
        kwargs.setdefault("image_size", 16)
        env = make_env(task, **kwargs)
        made.append(env)
        return env

    yield factory
    for env in made:
        env.close()
