"""The tabletop task suite: language-conditioned pick-and-place in clutter.

In the spirit of LIBERO-spatial / LIBERO-object: most scenes hold look-alike objects (same shape,
same colour) that only their place names ("the left red cube", "the cube between the plate and
the mug"), plus distractors, and two kinds of destination (a flat plate, a tray with walls).

A task is data: its objects, a nominal layout, the target, the destination and the *relations*
that make its instruction true. Every sampled layout (per-seed jitter, layout perturbation) is
checked against those relations, overlaps and the table bounds, so an instruction never lies.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Final

import numpy as np

from savla.envs.perturbations import layout_offsets
from savla.envs.tabletop.scene import KINDS, ObjectSpec

# A relation maps planar positions {name: (2,)} to a margin; the instruction holds when > 0.
Relation = Callable[[dict[str, np.ndarray]], float]

REL_MARGIN: Final = 0.04  # how clearly a referring expression must hold (m)
GAP_GRASPABLE: Final = 0.035  # free space around pickable objects so open fingers fit (m)
GAP_STATIC: Final = 0.01
REACH_X: Final = (-0.33, 0.33)  # where object centres may lie (reachable, in view)
REACH_Y: Final = (-0.26, 0.28)
JITTER_OBJECT: Final = 0.012  # per-seed per-object jitter (m), unperturbed episodes
JITTER_SHIFT: Final = 0.02  # per-seed whole-layout shift (m)
JITTER_YAW: Final = 0.5  # per-seed yaw of pickable objects (rad, +-)


def extreme(target: str, group: tuple[str, ...], axis: int, sign: float) -> Relation:
    """``target`` is the most ``sign`` member of ``group`` along ``axis`` (x: left/right, y: front/back)."""

    def rel(p: dict[str, np.ndarray]) -> float:
        return min(sign * (p[target][axis] - p[o][axis]) for o in group if o != target) - REL_MARGIN

    return rel


def middle(target: str, group: tuple[str, ...], axis: int) -> Relation:
    """``target`` lies between the other members of ``group`` along ``axis``."""

    def rel(p: dict[str, np.ndarray]) -> float:
        others = sorted(p[o][axis] for o in group if o != target)
        t = p[target][axis]
        return min(t - others[0], others[-1] - t) - REL_MARGIN

    return rel


def _segment_distance(x: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    ab = b - a
    s = float(np.dot(x - a, ab) / max(float(np.dot(ab, ab)), 1e-9))
    return float(np.linalg.norm(x - (a + np.clip(s, 0, 1) * ab))), s


def between(target: str, group: tuple[str, ...], a: str, b: str) -> Relation:
    """``target`` sits on the segment from ``a`` to ``b``; every other member is clearly off it."""

    def rel(p: dict[str, np.ndarray]) -> float:
        d, s = _segment_distance(p[target], p[a], p[b])
        on = min(0.05 - d, s - 0.25, 0.75 - s)
        others = min(_segment_distance(p[o], p[a], p[b])[0] for o in group if o != target)
        return min(on, others - d - REL_MARGIN)

    return rel


def nearest(target: str, group: tuple[str, ...], landmark: str) -> Relation:
    """``target`` is clearly the member of ``group`` closest to ``landmark``."""

    def rel(p: dict[str, np.ndarray]) -> float:
        dt = float(np.linalg.norm(p[target] - p[landmark]))
        return min(float(np.linalg.norm(p[o] - p[landmark])) - dt for o in group if o != target) - REL_MARGIN

    return rel


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """One task: what is on the table, where nominally, what to move where, and why it is unambiguous."""

    name: str
    instruction: str
    objects: tuple[ObjectSpec, ...]
    nominal: dict[str, tuple[float, float]]  # planar centre of every object
    target: str  # the object to pick
    destination: str  # a plate or a tray
    relations: tuple[Relation, ...] = ()

    def __post_init__(self) -> None:
        names = [o.name for o in self.objects]
        if len(set(names)) != len(names) or set(names) != set(self.nominal):
            raise ValueError(f"task {self.name}: object names and nominal layout disagree")
        kinds = {o.name: o.kind for o in self.objects}
        if not KINDS[kinds[self.target]].graspable:
            raise ValueError(f"task {self.name}: target {self.target} is not graspable")
        if kinds[self.destination] not in ("plate", "tray"):
            raise ValueError(f"task {self.name}: destination {self.destination} is not a plate or tray")
        if layout_violation(self, {k: np.asarray(v) for k, v in self.nominal.items()}, 0.0) > 0:
            raise ValueError(f"task {self.name}: nominal layout breaks its own constraints")

    def kind(self, name: str) -> str:
        return next(o.kind for o in self.objects if o.name == name)


def layout_violation(task: TaskSpec, pos: dict[str, np.ndarray], margin: float) -> float:
    """How badly a layout breaks overlap, bounds or relations (0 = fine); ``margin`` adds slack."""
    worst = 0.0
    names = list(pos)
    for i, a in enumerate(names):
        ka = KINDS[task.kind(a)]
        x, y = pos[a]
        worst = max(worst, REACH_X[0] + margin - x, x - REACH_X[1] + margin, REACH_Y[0] + margin - y, y - REACH_Y[1] + margin)
        for b in names[i + 1 :]:
            kb = KINDS[task.kind(b)]
            gap = GAP_GRASPABLE if (ka.graspable or kb.graspable) else GAP_STATIC
            need = ka.footprint + kb.footprint + gap + margin
            worst = max(worst, need - float(np.linalg.norm(pos[a] - pos[b])))
    for rel in task.relations:
        worst = max(worst, margin - rel(pos))
    return worst


@dataclasses.dataclass(frozen=True)
class Layout:
    """A concrete initial scene: planar position and yaw of every object."""

    pos: dict[str, np.ndarray]  # (2,) per object
    yaw: dict[str, float]


def sample_layout(
    task: TaskSpec,
    rng: np.random.Generator,
    perturb_rng: np.random.Generator | None = None,
    perturb_level: int = 0,
    max_tries: int = 1000,
) -> Layout:
    """Nominal layout + (deterministic) layout perturbation + (per-seed) jitter, all constraints kept.

    The perturbation offsets are accepted against the nominal layout with slack for the jitter, so
    they depend only on the perturbation generator; the jitter (per object only, no whole-layout
    shift, when perturbed) is then redrawn until it fits, else left out.
    """
    names = [o.name for o in task.objects]
    base = {n: np.asarray(task.nominal[n], dtype=np.float64) for n in names}
    slack = 2 * JITTER_OBJECT
    perturbed = perturb_rng is not None and perturb_level > 0
    if perturbed:
        for _ in range(max_tries):
            off = layout_offsets(perturb_rng, perturb_level, len(names))  # (n, 2)
            cand = {n: base[n] + off[i] for i, n in enumerate(names)}
            if layout_violation(task, cand, slack) <= 0:
                base = cand
                break
        else:
            raise RuntimeError(f"task {task.name}: no valid layout perturbation at level {perturb_level}")
    pos = base
    for _ in range(max_tries):
        shift = np.zeros(2) if perturbed else rng.uniform(-JITTER_SHIFT, JITTER_SHIFT, size=2)
        cand = {n: base[n] + shift + rng.uniform(-JITTER_OBJECT, JITTER_OBJECT, size=2) for n in names}
        if layout_violation(task, cand, 0.0) <= 0:
            pos = cand
            break
    yaw = {}
    for o in task.objects:
        if o.kind == "tray":
            yaw[o.name] = float(rng.uniform(-0.15, 0.15))
        elif o.kind in ("plate", "mug"):
            yaw[o.name] = float(rng.uniform(-np.pi, np.pi))
        else:
            yaw[o.name] = float(rng.uniform(-JITTER_YAW, JITTER_YAW))
    return Layout(pos=pos, yaw=yaw)


# --- the suite -------------------------------------------------------------------------------------
def _o(name: str, kind: str, color: str) -> ObjectSpec:
    return ObjectSpec(name, kind, color)


def _suite() -> dict[str, TaskSpec]:
    two_red = ("cube_a", "cube_b")
    three_red = ("cube_a", "cube_b", "cube_c")
    tasks = [
        TaskSpec(
            "left-cube-plate",
            "pick up the left red cube and place it on the plate",
            (_o("cube_a", "cube", "red"), _o("cube_b", "cube", "red"), _o("plate", "plate", "white"), _o("can", "can", "blue")),
            {"cube_a": (-0.12, 0.1), "cube_b": (0.1, 0.1), "plate": (0.0, -0.12), "can": (0.22, -0.08)},
            "cube_a",
            "plate",
            (extreme("cube_a", two_red, 0, -1),),
        ),
        TaskSpec(
            "right-cube-tray",
            "pick up the right red cube and place it in the tray",
            (_o("cube_a", "cube", "red"), _o("cube_b", "cube", "red"), _o("tray", "tray", "wood"), _o("block", "block", "green")),
            {"cube_a": (-0.1, 0.12), "cube_b": (0.12, 0.12), "tray": (0.02, -0.12), "block": (-0.24, -0.06)},
            "cube_b",
            "tray",
            (extreme("cube_b", two_red, 0, 1),),
        ),
        TaskSpec(
            "front-cube-plate",
            "pick up the red cube in front and place it on the plate",
            (_o("cube_a", "cube", "red"), _o("cube_b", "cube", "red"), _o("plate", "plate", "white"), _o("mug", "mug", "teal")),
            {"cube_a": (0.0, -0.1), "cube_b": (0.02, 0.13), "plate": (-0.2, 0.02), "mug": (0.21, 0.04)},
            "cube_a",
            "plate",
            (extreme("cube_a", two_red, 1, -1),),
        ),
        TaskSpec(
            "back-cube-tray",
            "pick up the red cube at the back and place it in the tray",
            (_o("cube_a", "cube", "red"), _o("cube_b", "cube", "red"), _o("tray", "tray", "wood"), _o("block", "block", "yellow")),
            {"cube_a": (-0.03, -0.1), "cube_b": (0.0, 0.13), "tray": (0.2, -0.02), "block": (-0.22, 0.05)},
            "cube_b",
            "tray",
            (extreme("cube_b", two_red, 1, 1),),
        ),
        TaskSpec(
            "middle-cube-plate",
            "pick up the middle red cube and place it on the plate",
            (_o("cube_a", "cube", "red"), _o("cube_b", "cube", "red"), _o("cube_c", "cube", "red"), _o("plate", "plate", "white"), _o("can", "can", "blue")),
            {"cube_a": (-0.16, 0.12), "cube_b": (0.0, 0.12), "cube_c": (0.16, 0.12), "plate": (0.02, -0.12), "can": (-0.22, -0.1)},
            "cube_b",
            "plate",
            (middle("cube_b", three_red, 0),),
        ),
        TaskSpec(
            "between-cube-plate",
            "pick up the red cube between the plate and the mug and place it on the plate",
            (_o("cube_a", "cube", "red"), _o("cube_b", "cube", "red"), _o("cube_c", "cube", "red"), _o("plate", "plate", "white"), _o("mug", "mug", "teal")),
            {"cube_a": (0.0, 0.02), "cube_b": (-0.02, -0.17), "cube_c": (0.12, 0.19), "plate": (-0.18, 0.02), "mug": (0.17, 0.02)},
            "cube_a",
            "plate",
            (between("cube_a", three_red, "plate", "mug"),),
        ),
        TaskSpec(
            "mug-cube-tray",
            "pick up the red cube next to the mug and place it in the tray",
            (_o("cube_a", "cube", "red"), _o("cube_b", "cube", "red"), _o("mug", "mug", "teal"), _o("tray", "tray", "wood")),
            {"cube_a": (-0.06, 0.14), "cube_b": (0.16, 0.14), "mug": (-0.2, 0.14), "tray": (0.06, -0.12)},
            "cube_a",
            "tray",
            (nearest("cube_a", two_red, "mug"),),
        ),
        TaskSpec(
            "tray-cube-plate",
            "pick up the red cube closest to the tray and place it on the plate",
            (_o("cube_a", "cube", "red"), _o("cube_b", "cube", "red"), _o("cube_c", "cube", "red"), _o("tray", "tray", "wood"), _o("plate", "plate", "white")),
            {"cube_a": (0.05, 0.12), "cube_b": (-0.12, 0.16), "cube_c": (-0.04, -0.04), "tray": (0.22, 0.12), "plate": (-0.18, -0.14)},
            "cube_a",
            "plate",
            (nearest("cube_a", three_red, "tray"),),
        ),
        TaskSpec(
            "can-left-plate",
            "pick up the blue can and place it on the left plate",
            (_o("can", "can", "blue"), _o("cube", "cube", "red"), _o("plate_a", "plate", "white"), _o("plate_b", "plate", "white")),
            {"can": (0.0, 0.12), "cube": (-0.16, 0.16), "plate_a": (-0.17, -0.1), "plate_b": (0.17, -0.1)},
            "can",
            "plate_a",
            (extreme("plate_a", ("plate_a", "plate_b"), 0, -1),),
        ),
        TaskSpec(
            "cube-right-tray",
            "pick up the green cube and place it in the right tray",
            (_o("cube", "cube", "green"), _o("block", "block", "yellow"), _o("tray_a", "tray", "wood"), _o("tray_b", "tray", "wood")),
            {"cube": (0.0, 0.13), "block": (0.17, 0.16), "tray_a": (-0.17, -0.1), "tray_b": (0.17, -0.1)},
            "cube",
            "tray_b",
            (extreme("tray_b", ("tray_a", "tray_b"), 0, 1),),
        ),
        TaskSpec(
            "yellow-block-tray",
            "pick up the yellow block and place it in the tray",
            (
                _o("block", "block", "yellow"),
                _o("cube_r", "cube", "red"),
                _o("can_b", "can", "blue"),
                _o("cube_p", "cube", "purple"),
                _o("can_g", "can", "green"),
                _o("tray", "tray", "wood"),
            ),
            {"block": (-0.08, 0.12), "cube_r": (0.08, 0.16), "can_b": (0.24, 0.06), "cube_p": (-0.25, 0.0), "can_g": (-0.12, -0.08), "tray": (0.1, -0.12)},
            "block",
            "tray",
        ),
        TaskSpec(
            "green-can-plate",
            "pick up the green can and place it on the plate",
            (
                _o("can_g", "can", "green"),
                _o("cube_o", "cube", "orange"),
                _o("can_b", "can", "blue"),
                _o("block", "block", "yellow"),
                _o("plate", "plate", "white"),
                _o("mug", "mug", "teal"),
            ),
            {"can_g": (0.1, 0.12), "cube_o": (-0.08, 0.14), "can_b": (-0.24, 0.02), "block": (0.26, 0.02), "plate": (-0.05, -0.12), "mug": (0.2, -0.15)},
            "can_g",
            "plate",
        ),
    ]
    return {t.name: t for t in tasks}


TASKS: Final[dict[str, TaskSpec]] = _suite()
