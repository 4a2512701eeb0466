"""The online phase machine Reach -> Place -> Leave, vectorised over N envs.

A phase is inferred from evidence that *holds over a window* of steps, never from the clock or
from one noisy step:

* **held** (Reach -> Place): every step of the window the gripper is closed on something
  (``empty_below < opening < closed_below``) near the object, the opening varies by less than
  ``gripper_tol`` and the object-eef offset by less than ``offset_tol``: the object moves with the hand.
* **placed** (-> Leave): the object was held once in this episode and, over the whole window, is
  no longer in the hand (gripper open or object out of reach), at rest and at the destination;
  or (``leave_on_success``) the task predicate holds, which itself requires released and at rest.
* **dropped** (Place -> Reach): as *placed*, but the object rests away from the destination.

Priority is Leave > Place > Reach. Hysteresis: Leave is final; a switch needs a full window of
evidence gathered after the previous switch (``min_dwell``), and "held" and "dropped" cannot both
hold on any step (closed vs open thresholds), so a hovering eef or a chattering gripper cannot
flip the phase back and forth.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

from savla.rewards.config import DenseRewardConfig
from savla.rewards.geometry import GeometryBatch


class Phase(IntEnum):
    REACH = 0
    PLACE = 1
    LEAVE = 2


PHASE_NAMES = tuple(p.name.lower() for p in Phase)


class PhaseMachine:
    """Phase state of N envs; :meth:`update` pushes one step and returns the (possibly new) phases."""

    def __init__(self, num_envs: int, cfg: DenseRewardConfig) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.n = num_envs
        self.cfg = cfg
        w = cfg.window
        self.phase = np.zeros(num_envs, dtype=np.int64)  # (N,) Phase values
        self._rel = np.zeros((num_envs, w, 3))  # (N, W, 3) obj - eef per step
        self._obj = np.zeros((num_envs, w, 3))  # (N, W, 3) object position
        self._opening = np.zeros((num_envs, w))  # (N, W)
        self._d_ro = np.zeros((num_envs, w))  # (N, W)
        self._at_dest = np.zeros((num_envs, w), dtype=bool)  # (N, W)
        self._success_now = np.zeros(num_envs, dtype=bool)  # (N,) task predicate at the latest step
        self._pos = np.zeros(num_envs, dtype=np.int64)  # (N,) next write position in the windows
        self._filled = np.zeros(num_envs, dtype=np.int64)  # (N,) valid window entries (<= W)
        self._since_switch = np.zeros(num_envs, dtype=np.int64)  # (N,) steps since the last switch/reset
        self.ever_held = np.zeros(num_envs, dtype=bool)  # (N,)

    def reset(self, geom: GeometryBatch, mask: np.ndarray | None = None) -> None:
        """Start new episodes (Reach, empty window) for the envs in ``mask`` (all when None)."""
        m = np.ones(self.n, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        self.phase[m] = Phase.REACH
        self._filled[m] = 0
        self._pos[m] = 0
        self._since_switch[m] = 0
        self.ever_held[m] = False
        self._push(geom, m)

    def _push(self, geom: GeometryBatch, mask: np.ndarray) -> None:
        """Write this step into the ring-buffer windows of the envs in ``mask``.

        Every window statistic (all, range, deviation from the mean) ignores order, so a per-env
        write position replaces shifting the buffers.
        """
        idx = np.flatnonzero(mask)  # (M,)
        col = self._pos[idx]  # (M,)
        self._rel[idx, col] = (geom.obj_pos - geom.eef_pos)[idx]
        self._obj[idx, col] = geom.obj_pos[idx]
        self._opening[idx, col] = geom.gripper_opening[idx]
        self._d_ro[idx, col] = geom.d_ro[idx]
        self._at_dest[idx, col] = (geom.success | (geom.d_od < self.cfg.dest_radius))[idx]
        self._success_now[idx] = geom.success[idx]
        self._pos[idx] = (col + 1) % self.cfg.window
        self._filled[idx] = np.minimum(self._filled[idx] + 1, self.cfg.window)

    def conditions(self) -> dict[str, np.ndarray]:
        """(N,) bool evidence over the current window: held, released, still, at_dest."""
        c = self.cfg
        closed = (self._opening > c.empty_below) & (self._opening < c.closed_below)  # (N, W)
        near = self._d_ro < c.grasp_distance  # (N, W)
        grip_stable = np.ptp(self._opening, axis=1) < c.gripper_tol  # (N,)
        offset_dev = np.linalg.norm(self._rel - self._rel.mean(axis=1, keepdims=True), axis=-1).max(axis=1)  # (N,)
        obj_dev = np.linalg.norm(self._obj - self._obj.mean(axis=1, keepdims=True), axis=-1).max(axis=1)  # (N,)
        full = self._filled >= c.window
        released = ((self._opening > c.open_above) | ~near).all(axis=1)  # not in the hand at any step
        return {
            "held": full & (closed & near).all(axis=1) & grip_stable & (offset_dev < c.offset_tol),
            "released": full & released,
            "still": full & (obj_dev < c.still_tol),
            "at_dest": full & self._at_dest.all(axis=1),
            "away": full & (~self._at_dest).all(axis=1),
        }

    def update(self, geom: GeometryBatch, mask: np.ndarray | None = None) -> np.ndarray:
        """Push one step for the envs in ``mask`` (all when None); return (N,) bool, True where the phase switched."""
        m = np.ones(self.n, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        self._push(geom, m)
        self._since_switch[m] += 1
        c = self.conditions()
        can = m & (self._since_switch >= self.cfg.min_dwell)
        rest = c["released"] & c["still"]
        placed = rest & c["at_dest"]
        if self.cfg.leave_on_success:
            placed |= self._success_now
        to_leave = can & (self.phase != Phase.LEAVE) & self.ever_held & placed
        to_place = can & (self.phase == Phase.REACH) & c["held"] & ~to_leave
        to_reach = can & (self.phase == Phase.PLACE) & rest & c["away"] & ~to_leave
        new = self.phase.copy()
        new[to_leave] = Phase.LEAVE
        new[to_place] = Phase.PLACE
        new[to_reach] = Phase.REACH
        switched = new != self.phase
        self.phase = new
        self.ever_held |= to_place
        self._since_switch[switched] = 0
        return switched
