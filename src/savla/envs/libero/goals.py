"""Privileged goal geometry of a LIBERO task, read from its BDDL goal and the simulator state.

Dense rewards and the scripted expert need to know which object has to go where. LIBERO's BDDL
goal is a conjunction of predicates; savla understands the placing predicates ``On(obj, dest)``
and ``In(obj, dest)``, where ``dest`` is an object (a plate, a basket) or a region site of a
fixture (a stove's cook region, a drawer's inside). A goal of several placing predicates (LIBERO-10's
"put both ... in the basket") is worked in order: the geometry reports the first predicate that
does not hold yet. Other predicates (Open, Close, TurnOn, ...) have no object-to-destination
geometry; such tasks run, but :meth:`Goal.require_dense` raises :class:`SavlaError`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Final

import numpy as np

from savla.errors import SavlaError

PLACING_PREDICATES: Final = ("on", "in")


@dataclasses.dataclass(frozen=True)
class Placement:
    """One placing predicate of a goal: ``predicate(obj, dest)``."""

    predicate: str  # "on" or "in"
    obj: str  # the object to move (a body in ``objects_dict``)
    dest: str  # an object or a region site


@dataclasses.dataclass(frozen=True)
class Goal:
    """A task's goal as savla sees it."""

    task: str
    predicates: tuple[tuple[str, ...], ...]  # BDDL goal conjuncts, lower case
    placements: tuple[Placement, ...]  # the placing conjuncts, in BDDL order

    @property
    def dense_supported(self) -> bool:
        """Every conjunct places an object (so object / destination geometry is meaningful)."""
        return bool(self.placements) and len(self.placements) == len(self.predicates)

    def require_dense(self) -> None:
        """Raise :class:`SavlaError` when the goal has no object-to-destination geometry."""
        if not self.dense_supported:
            other = sorted({p[0] for p in self.predicates if p[0] not in PLACING_PREDICATES})
            raise SavlaError(
                f"task '{self.task}' has goal predicates {', '.join(other)}: not supported for dense reward "
                "or the scripted expert (only On/In goals); use reward=sparse"
            )


def parse_goal(task: str, goal_state: list[list[str]]) -> Goal:
    """Build a :class:`Goal` from a parsed BDDL ``goal_state`` (``[[pred, arg, ...], ...]``)."""
    predicates = tuple(tuple(str(a).lower() for a in conj) for conj in goal_state)
    placements = tuple(
        Placement(predicate=p[0], obj=p[1], dest=p[2]) for p in predicates if p[0] in PLACING_PREDICATES and len(p) == 3
    )
    return Goal(task=task, predicates=predicates, placements=placements)


class GeometryReader:
    """Reads ``info["geometry"]`` (see :mod:`savla.envs.contract`) from a LIBERO simulator.

    ``inner`` is the robosuite environment of a LIBERO task (``OffScreenRenderEnv.env``).
    """

    def __init__(self, inner: Any, goal: Goal) -> None:
        self.inner = inner
        self.goal = goal
        robot = inner.robots[0]
        self._gripper = robot.gripper
        self._finger_qpos = np.asarray(robot._ref_gripper_joint_pos_indexes)
        ranges = inner.sim.model.jnt_range[np.asarray(_joint_ids(inner, robot.gripper.joints))]  # (2, 2)
        # Panda fingers: left in [0, w/2], right in [-w/2, 0]; opening = (left - right) / w
        self._full_width = float(ranges[0, 1] - ranges[1, 0])

    def current(self) -> Placement | None:
        """The first placing predicate that does not hold yet (the last one when all hold)."""
        if not self.goal.placements:
            return None
        for p in self.goal.placements:
            if not self.inner._eval_predicate([p.predicate, p.obj, p.dest]):
                return p
        return self.goal.placements[-1]

    def position(self, name: str) -> np.ndarray:
        """World position of an object body or region site (metres)."""
        return np.asarray(self.inner.object_states_dict[name].get_geom_state()["pos"], dtype=np.float64).copy()

    @property
    def eef_pos(self) -> np.ndarray:
        robot = self.inner.robots[0]
        return np.asarray(self.inner.sim.data.site_xpos[robot.eef_site_id], dtype=np.float64).copy()

    @property
    def gripper_opening(self) -> float:
        q = self.inner.sim.data.qpos[self._finger_qpos]
        return float(np.clip((q[0] - q[1]) / self._full_width, 0.0, 1.0))

    def read(self) -> dict[str, Any]:
        """The geometry dict of the current simulator state.

        For goals without placements ``obj_pos`` / ``dest_pos`` are NaN and ``grasped`` /
        ``obj_contact`` False; ``success`` is LIBERO's own check in every case.
        """
        place = self.current()
        if place is None:
            nan = np.full(3, np.nan, dtype=np.float32)
            obj_pos, dest_pos, grasped, contact = nan, nan.copy(), False, False
        else:
            obj_model = self.inner.get_object(place.obj)
            obj_pos = self.position(place.obj).astype(np.float32)
            dest_pos = self.position(place.dest).astype(np.float32)
            grasped = bool(self.inner._check_grasp(gripper=self._gripper, object_geoms=obj_model))
            contact = bool(self.inner.check_contact(self._gripper, obj_model))
        return {
            "eef_pos": self.eef_pos.astype(np.float32),
            "obj_pos": obj_pos,
            "dest_pos": dest_pos,
            "gripper_opening": self.gripper_opening,
            "grasped": grasped,
            "obj_contact": contact,
            "success": bool(self.inner._check_success()),
        }


def _joint_ids(inner: Any, joints: list[str]) -> list[int]:
    return [inner.sim.model.joint_name2id(j) for j in joints]
