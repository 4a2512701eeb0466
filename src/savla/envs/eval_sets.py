"""Deterministic evaluation sets: which (task, family, level, sample) episodes to run.

An :class:`EpisodeSpec` names an episode's task and perturbation sample; the reset seed decides the
rest of the scene (object layout jitter, robot home jitter). An evaluation passes seeds by position
(``seed + i``), so two evaluations of one set with one seed are comparable episode by episode. A spec
with ``env_seed`` set pins the whole initial state: every play of it starts from the same scene,
whatever seed the caller passes (the RL few-shot training subset, so that its training rollouts and
its evaluation play the same starts).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from savla import envs  # the package's entry points, looked up at call time (the package imports this module)
from savla.envs.perturbations import LEVELS, PERTURBATION_FAMILIES
from savla.errors import SavlaError

NONE_FAMILY = "none"  # the unperturbed cell (level 0)


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    """One evaluation episode: ``family`` is a perturbation family or ``"none"`` (then level 0)."""

    task: str
    family: str
    level: int
    sample: int
    env_seed: int | None = None
    """Reset seed that overrides the caller's (None: the caller's seed decides layout and robot jitter)."""
    scale: float = 1.0
    """Fraction of the perturbation's offset played (camera, robot_init; 1 = the cell's own): a step of
    an RL training curriculum (``rollout.curriculum``), never of an evaluation set."""

    @property
    def perturb(self) -> str | None:
        """The ``perturb`` string for :func:`savla.envs.make_env` / reset options (None = unperturbed)."""
        return None if self.family == NONE_FAMILY else f"{self.family}:{self.level}"

    def reset_kwargs(self) -> dict:
        """Arguments for ``env.reset`` of a single env: ``env_seed`` (else the sample) seeds the layout jitter."""
        seed = self.sample if self.env_seed is None else self.env_seed
        options: dict[str, Any] = {"sample": self.sample, "perturb": self.perturb}
        if self.scale != 1.0:
            options["perturb_scale"] = self.scale
        return {"seed": seed, "options": options}

    def pinned(self) -> EpisodeSpec:
        """This episode with its whole initial state fixed (``env_seed`` = the sample unless set)."""
        return self if self.env_seed is not None else dataclasses.replace(self, env_seed=self.sample)


def make_eval_set(
    tasks: list[str],
    families: list[str],
    levels: list[int],
    samples_per_cell: int,
    seed: int = 0,
) -> list[EpisodeSpec]:
    """Every task x family x level cell with ``samples_per_cell`` samples drawn from ``seed``.

    ``"none"`` in ``families`` adds one unperturbed cell per task (level 0, levels ignored). The
    samples of a cell depend only on ``(seed, task, family, level)``, so growing ``tasks`` or
    ``levels`` keeps the episodes already in the set.
    """
    if samples_per_cell <= 0:
        raise SavlaError(f"samples_per_cell must be positive, got {samples_per_cell}")
    if not tasks:
        raise SavlaError("an evaluation set needs at least one task")
    for f in families:
        if f != NONE_FAMILY and f not in PERTURBATION_FAMILIES:
            raise SavlaError(f"unknown perturbation family '{f}'; choose from none, {', '.join(PERTURBATION_FAMILIES)}")
    for lv in levels:
        if lv not in LEVELS:
            raise SavlaError(f"perturbation level {lv} is out of range; use 1-5")
    known = set(envs.list_tasks())
    for t in tasks:
        if t not in known:
            raise SavlaError(f"unknown tabletop task '{t}'; run 'savla envs list' to see the tasks")
    specs: list[EpisodeSpec] = []
    for task in tasks:
        for family in families:
            cell_levels = [0] if family == NONE_FAMILY else list(levels)
            for level in cell_levels:
                key = [int(seed) & 0xFFFFFFFF, *task.encode(), 0, *family.encode(), level]
                rng = np.random.default_rng(key)
                samples = rng.choice(2**31 - 1, size=samples_per_cell, replace=False)
                specs.extend(EpisodeSpec(task, family, level, int(s)) for s in samples)
    return specs
