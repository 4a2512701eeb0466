"""Evaluation sets and RL training subsets of LIBERO episodes, as :class:`EpisodeSpec` lists.

The tabletop suite perturbs a task through a reset option; in LIBERO-PLUS the perturbation is a
task of its own (``<task>_view_..._initstate_k``), so a spec here names the LIBERO-PLUS task in
``task``, its family and level (parsed from the name) and LIBERO's init state in ``sample``.
A ``(family, level)`` cell of a LIBERO task draws its episodes from the LIBERO-PLUS tasks of that
task, family and level, so ``savla eval`` / ``savla train rl`` select them exactly as they select
tabletop cells (``perturb="none,camera:1-5"``).
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from typing import Final

import numpy as np

from savla.envs.eval_sets import NONE_FAMILY, EpisodeSpec
from savla.envs.libero import tasks as task_names
from savla.errors import SavlaError

NUM_INIT_STATES: Final = 50  # every LIBERO task ships 50 fixed init states (tests check it)


def resolve_libero_tasks(suite: str, tasks: Sequence[str]) -> list[str]:
    """Task names with named lists (``few_shot``, ``spatial_perturbation``) expanded; empty = the suite's LIBERO tasks."""
    if not tasks:
        return task_names.list_libero_tasks(suite)
    out: list[str] = []
    for name in tasks:
        if name in task_names.TASK_LISTS:
            out += task_names.libero_task_list(name, suite)
        else:
            task_names.check_task(name, suite)
            out.append(name)
    return list(dict.fromkeys(out))


def _rng(seed: int, *parts: str | int) -> np.random.Generator:
    """A generator keyed on the cell, so a cell's episodes do not change when other cells do."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, *(zlib.crc32(str(p).encode()) for p in parts)])


def libero_episode_specs(
    suite: str,
    tasks: Sequence[str],
    cells: Sequence[tuple[str, int]],
    samples_per_cell: int,
    seed: int = 0,
) -> list[EpisodeSpec]:
    """``samples_per_cell`` episodes per (LIBERO task, cell); LIBERO-PLUS names play as named.

    * ``cells``: ``("none", 0)`` or ``(family, level)`` with a LIBERO-PLUS family (``camera``,
      ``robot_init``); an unavailable family fails in one line.
    * a LIBERO task in ``tasks`` (empty = all of the suite) gets, per perturbed cell, LIBERO-PLUS
      tasks of that cell drawn without replacement (repeated only when the cell has fewer than
      ``samples_per_cell``), each from a random init state; a cell with no LIBERO-PLUS task for
      that LIBERO task contributes nothing (LIBERO-PLUS does not cover every task at every level);
    * a LIBERO-PLUS task in ``tasks`` is played ``samples_per_cell`` times from distinct init
      states, whatever ``cells`` says (its perturbation is its name).
    """
    if samples_per_cell < 1:
        raise SavlaError(f"samples_per_cell must be positive, got {samples_per_cell}")
    for family, level in cells:
        if family != NONE_FAMILY:
            task_names.check_family(family)
            task_names.check_level(int(level))
    specs: list[EpisodeSpec] = []
    n_init = min(samples_per_cell, NUM_INIT_STATES)
    for name in resolve_libero_tasks(suite, tasks):
        parsed = task_names.parse_task_name(name)
        if parsed.is_plus:
            rng = _rng(seed, suite, name)
            starts = rng.choice(NUM_INIT_STATES, size=n_init, replace=False)
            specs += [EpisodeSpec(name, str(parsed.family), int(parsed.level or 0), int(s)) for s in np.resize(starts, samples_per_cell)]
            continue
        for family, level in cells:
            rng = _rng(seed, suite, name, family, level)
            if family == NONE_FAMILY:
                starts = rng.choice(NUM_INIT_STATES, size=n_init, replace=False)
                specs += [EpisodeSpec(name, NONE_FAMILY, 0, int(s)) for s in np.resize(starts, samples_per_cell)]
                continue
            pool = [t for t in task_names.list_libero_tasks(suite, family, int(level)) if task_names.parse_task_name(t).base == name]
            if not pool:
                continue
            order = [pool[i] for i in rng.permutation(len(pool))]
            picks = [order[i % len(order)] for i in range(samples_per_cell)]
            starts = rng.integers(0, NUM_INIT_STATES, size=samples_per_cell)
            specs += [EpisodeSpec(t, family, int(level), int(s)) for t, s in zip(picks, starts)]
    if not specs:
        raise SavlaError(f"no {suite} episodes for these tasks and perturbation cells; LIBERO-PLUS may lack those levels")
    return specs
