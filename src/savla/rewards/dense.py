"""The step-level dense reward: lambda times the progress of the active phase, plus the success bonus.

Each phase has a progress ``p`` in [0, 1] computed from one distance, normalised when the phase
starts (``d_ro``: eef -> object, ``d_od``: object -> destination)::

    Reach   p = 1 - clip(d_ro / d_ro(start), 0, 1)           getting the hand to the object
    Place   p = 1 - clip(d_od / d_od(start), 0, 1)           carrying the object to the destination
    Leave   p = clip((d_ro - d_ro(start)) / leave_distance, 0, 1)   retreating from the placed object

The step reward is ``lambda_ * (p_t - p_{t-1})`` under the phase that was active when the action
was taken (a signed change: moving the wrong way costs), optionally clipped, plus
``success_bonus`` on the first successful step. A phase run from start to end thus earns at most
``lambda_``, and an episode at most ``3 * lambda_ + success_bonus``, however long it is.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from savla.rewards.config import DenseRewardConfig
from savla.rewards.geometry import GeometryBatch, as_batch
from savla.rewards.phases import PHASE_NAMES, Phase, PhaseMachine

Geometry = Mapping[str, Any] | Sequence[Mapping[str, Any]]


def phase_progress(phase: np.ndarray, d_ro: np.ndarray, d_od: np.ndarray, ref: np.ndarray, leave_distance: float) -> np.ndarray:
    """(N,) progress of each env's phase given its start-of-phase reference distance ``ref``."""
    den = np.maximum(ref, 1e-9)  # Leave's ref may be 0; Reach/Place refs are >= min_ref
    reach = 1.0 - np.clip(d_ro / den, 0.0, 1.0)
    place = 1.0 - np.clip(d_od / den, 0.0, 1.0)
    leave = np.clip((d_ro - ref) / leave_distance, 0.0, 1.0)
    return np.select([phase == Phase.REACH, phase == Phase.PLACE], [reach, place], leave)


class VectorReward:
    """Dense phase reward for N envs stepping in lockstep; envs are reset individually.

    Call :meth:`reset` with the reset geometry, then :meth:`step` with each step's geometry. For
    gymnasium's NEXT_STEP autoreset pass ``reset_mask`` (the previous step's ``terminated |
    truncated``): those envs' geometry is a fresh episode's, they restart and earn 0.
    """

    def __init__(self, num_envs: int, cfg: DenseRewardConfig | None = None) -> None:
        self.cfg = cfg or DenseRewardConfig()
        self.num_envs = num_envs
        self.machine = PhaseMachine(num_envs, self.cfg)
        self._ref = np.ones(num_envs)  # (N,) start-of-phase distance of the active phase
        self._progress = np.zeros(num_envs)  # (N,) progress at the previous step
        self._succeeded = np.zeros(num_envs, dtype=bool)  # (N,) success bonus already paid
        self._started = np.zeros(num_envs, dtype=bool)  # (N,) reset at least once

    @property
    def phase(self) -> np.ndarray:
        """(N,) current Phase of every env."""
        return self.machine.phase.copy()

    def _start_phase(self, geom: GeometryBatch, mask: np.ndarray) -> None:
        """Take the reference distance of each masked env's (new) phase from this step."""
        phase = self.machine.phase
        d_ro, d_od = geom.d_ro, geom.d_od
        ref = np.select([phase == Phase.REACH, phase == Phase.PLACE], [d_ro, d_od], d_ro)
        ref = np.where(phase == Phase.LEAVE, ref, np.maximum(ref, self.cfg.min_ref))
        self._ref[mask] = ref[mask]
        progress = phase_progress(phase, d_ro, d_od, self._ref, self.cfg.leave_distance)
        self._progress[mask] = progress[mask]

    def reset(self, geometry: Geometry, mask: np.ndarray | None = None) -> None:
        """Start new episodes for the envs in ``mask`` (all when None) from their reset geometry."""
        m = np.ones(self.num_envs, dtype=bool) if mask is None else self._mask(mask)
        self._reset_batch(as_batch(geometry, self.num_envs), m)

    def _mask(self, mask: np.ndarray) -> np.ndarray:
        return np.asarray(mask, dtype=bool).reshape(self.num_envs)

    def _reset_batch(self, geom: GeometryBatch, mask: np.ndarray) -> None:
        self.machine.reset(geom, mask)
        self._succeeded[mask] = geom.success[mask]  # an episode that starts solved earns no bonus
        self._started[mask] = True
        self._start_phase(geom, mask)

    def step(self, geometry: Geometry, reset_mask: np.ndarray | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Reward (N,) float32 for the step that produced ``geometry``, and per-env details.

        Details (all (N,)): ``phase`` (int, see :class:`Phase`), ``d_ro``, ``d_od``, ``progress``,
        ``dense`` (shaping term), ``success`` (bonus term), ``switched`` (phase changed this step).
        """
        geom = as_batch(geometry, self.num_envs)
        fresh = np.zeros(self.num_envs, dtype=bool) if reset_mask is None else self._mask(reset_mask)
        fresh |= ~self._started
        if fresh.any():
            self._reset_batch(geom, fresh)
        live = ~fresh
        cfg = self.cfg
        d_ro, d_od = geom.d_ro, geom.d_od

        # shaping under the phase the action was taken in
        progress = phase_progress(self.machine.phase, d_ro, d_od, self._ref, cfg.leave_distance)
        dense = cfg.lambda_ * (progress - self._progress)
        if cfg.clip is not None:
            dense = np.clip(dense, -cfg.clip, cfg.clip)
        dense[fresh] = 0.0
        self._progress[live] = progress[live]

        # phase update; a new phase takes its reference distance from this step
        switched = self.machine.update(geom, live)
        if switched.any():
            self._start_phase(geom, switched)

        bonus = np.where(live & geom.success & ~self._succeeded, cfg.success_bonus, 0.0)
        self._succeeded |= live & geom.success
        reward = (dense + bonus).astype(np.float32)
        info = {
            "phase": self.machine.phase.copy(),
            "d_ro": d_ro,
            "d_od": d_od,
            "progress": self._progress.copy(),
            "dense": dense,
            "success": bonus,
            "switched": switched,
        }
        return reward, info


class PhaseRewardTracker:
    """The dense reward of one env, with plain-Python outputs (for plots, tests and single envs)."""

    def __init__(self, cfg: DenseRewardConfig | None = None) -> None:
        self._vec = VectorReward(1, cfg)
        self.cfg = self._vec.cfg

    @property
    def phase(self) -> Phase:
        return Phase(int(self._vec.machine.phase[0]))

    def reset(self, geometry: Mapping[str, Any]) -> None:
        self._vec.reset(geometry)

    def step(self, geometry: Mapping[str, Any]) -> tuple[float, dict[str, Any]]:
        """(reward, {phase, phase_id, d_ro, d_od, progress, switched, components: {dense, success}})."""
        reward, info = self._vec.step(geometry)
        phase_id = int(info["phase"][0])
        return float(reward[0]), {
            "phase": PHASE_NAMES[phase_id],
            "phase_id": phase_id,
            "d_ro": float(info["d_ro"][0]),
            "d_od": float(info["d_od"][0]),
            "progress": float(info["progress"][0]),
            "switched": bool(info["switched"][0]),
            "components": {"dense": float(info["dense"][0]), "success": float(info["success"][0])},
        }


def reward_trace(geometries: Sequence[Mapping[str, Any]], cfg: DenseRewardConfig | None = None) -> dict[str, np.ndarray]:
    """Replay a recorded episode (reset geometry first, then one per step) through the dense reward.

    Returns arrays of length T + 1 indexed by state: ``step``, ``d_ro``, ``d_od``,
    ``gripper_opening``, ``phase``, ``reward`` (0 at the reset state), ``dense``, ``success``.
    """
    if not geometries:
        raise ValueError("reward_trace needs at least the reset geometry")
    tracker = PhaseRewardTracker(cfg)
    tracker.reset(geometries[0])
    first = as_batch(geometries[0], 1)
    rows = [(float(first.d_ro[0]), float(first.d_od[0]), int(tracker.phase), 0.0, 0.0, 0.0)]
    for g in geometries[1:]:
        r, info = tracker.step(g)
        rows.append((info["d_ro"], info["d_od"], info["phase_id"], r, info["components"]["dense"], info["components"]["success"]))
    cols = np.array(rows, dtype=np.float64)  # (T + 1, 6)
    return {
        "step": np.arange(len(rows)),
        "d_ro": cols[:, 0],
        "d_od": cols[:, 1],
        "gripper_opening": np.array([float(g["gripper_opening"]) for g in geometries]),
        "phase": cols[:, 2].astype(np.int64),
        "reward": cols[:, 3],
        "dense": cols[:, 4],
        "success": cols[:, 5],
    }
