"""A perturbation curriculum for the RL training starts: a cell the SFT policy never solves is
played at a fraction of its offset first, and the fraction grows to the whole perturbation.

On-policy RL reinforces only what the policy already does sometimes. From a robot start 6-9 cm and
12-18 deg away from its demos' (``robot_init:3``) the SFT policy fails every play, so every play
returns the same and PPO has nothing to push towards. The same start played at a quarter of its
offset is one the policy often solves; as the fraction grows linearly to 1, each step asks a little
more of a policy that has just learned the step before. ``linear``: the fraction depends on the
iteration alone; ``gated``: it grows by a step only after an iteration whose plays of those cells
succeeded often enough, so a policy that falls behind the schedule is not pushed on; ``per_start``:
every start has its own fraction, stepped up after its own last ``window`` plays at that fraction
succeeded often enough, so a start the policy has mastered moves on while a harder one (another
task, another direction of offset) keeps being played where it still succeeds sometimes (the
collector keeps the fractions in its state, so a resumed run plays the same starts either way). Without
``down_gate`` both stepped modes only go up, and a start that outruns its success stays where every
play fails (a per-start run stalled so); with it, such a start steps back down. The starts keep
their identity (task, cell, sample): their success is logged under the cell they grow into.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Literal

from savla.envs.perturbations import SCALABLE_FAMILIES


@dataclass
class CurriculumConfig:
    """``rollout.curriculum``: off while ``families`` is empty."""

    families: list[str] = field(default_factory=list)
    """Perturbation families whose training starts grow (``camera``, ``robot_init``); empty = off."""
    mode: Literal["linear", "gated", "per_start"] = "linear"
    """linear: from ``start`` to 1 over ``iterations``; gated: ``step`` up after every iteration whose
    first plays of the curriculum's cells succeeded at least ``gate`` of the time; per_start: each
    start's own fraction ``step`` up once its last ``window`` plays at that fraction succeeded at
    least ``gate`` of the time. Both step down only with ``down_gate``."""
    start: float = 0.25
    """Fraction of each start's offset played at iteration 0 (0 = the unperturbed start)."""
    iterations: int = 100
    """linear: iterations over which the fraction grows from ``start`` to 1 (then stays at 1)."""
    step: float = 0.05
    """linear: the fraction is rounded down to a multiple of this (few distinct offsets per start);
    gated: the increment."""
    gate: float = 0.5
    """gated: the play success of the curriculum's cells an iteration needs for the next step;
    per_start: the success of a start's last ``window`` plays its next step needs."""
    window: int = 4
    """per_start: how many finished plays at a start's current fraction its step reads."""
    down_gate: float | None = None
    """gated / per_start: a step down (never below ``start``) once the success the step reads is at
    most this (an iteration's curriculum plays, or a start's last ``window`` plays); None = never
    down. Keeps a start the policy has lost where it still succeeds sometimes, instead of leaving
    it at a fraction where every play fails and PPO has nothing to reinforce."""

    def __post_init__(self) -> None:
        bad = [f for f in self.families if f not in SCALABLE_FAMILIES]
        if bad:
            raise ValueError(f"rollout.curriculum.families: '{bad[0]}' cannot be scaled; choose from {', '.join(SCALABLE_FAMILIES)}")
        if not 0.0 <= self.start <= 1.0:
            raise ValueError(f"rollout.curriculum.start must be in [0, 1], got {self.start}")
        if self.iterations < 1:
            raise ValueError("rollout.curriculum.iterations must be >= 1")
        if not 0.0 < self.step <= 1.0:
            raise ValueError(f"rollout.curriculum.step must be in (0, 1], got {self.step}")
        if self.mode not in ("linear", "gated", "per_start"):
            raise ValueError(f"rollout.curriculum.mode must be linear, gated or per_start, got {self.mode!r}")
        if self.window < 1:
            raise ValueError("rollout.curriculum.window must be >= 1")
        if not 0.0 <= self.gate <= 1.0:
            raise ValueError(f"rollout.curriculum.gate must be in [0, 1], got {self.gate}")
        if self.down_gate is not None and not 0.0 <= self.down_gate < self.gate:
            raise ValueError(f"rollout.curriculum.down_gate must be in [0, gate) = [0, {self.gate}), got {self.down_gate}")

    @property
    def enabled(self) -> bool:
        return bool(self.families)

    def scale(self, iteration: int) -> float:
        """linear: the fraction of the offset played at ``iteration`` (1.0 when off or finished)."""
        if not self.enabled:
            return 1.0
        f = self.start + (1.0 - self.start) * min(1.0, iteration / self.iterations)
        return min(1.0, math.floor(f / self.step + 1e-9) * self.step)

    def next_gated(self, scale: float, success: float) -> float:
        """gated: the fraction after an iteration played at ``scale`` whose curriculum plays succeeded
        ``success`` of the time (NaN: none ended, so no step)."""
        if success >= self.gate:
            return min(1.0, round(scale + self.step, 6))
        if self.down_gate is not None and success <= self.down_gate:  # NaN compares False: no step
            return max(self.start, round(scale - self.step, 6))
        return scale

    def next_per_start(self, scale: float, recent: list[bool]) -> tuple[float, list[bool]]:
        """per_start: a start's fraction and its plays at that fraction (oldest first) after one more
        finished play was appended to ``recent``: a step up (and a fresh record) once the last
        ``window`` plays succeeded at least ``gate`` of the time; with ``down_gate``, a step down
        (and a fresh record) once they succeeded at most ``down_gate`` of the time."""
        recent = recent[-self.window:]
        if len(recent) < self.window:
            return scale, recent
        wins = sum(recent)
        if scale < 1.0 and wins >= self.gate * self.window:
            return min(1.0, round(scale + self.step, 6)), []
        if self.down_gate is not None and scale > self.start and wins <= self.down_gate * self.window:
            return max(self.start, round(scale - self.step, 6)), []
        return scale, recent

    def grows(self, spec: Any) -> bool:
        """Whether ``spec``'s family is one the curriculum scales."""
        return self.enabled and getattr(spec, "family", "none") in self.families

    def apply(self, spec: Any, scale: float) -> Any:
        """``spec`` as it is played at fraction ``scale``: scaled when its family grows, else itself."""
        if getattr(spec, "family", "none") not in self.families or scale >= 1.0:
            return spec
        return dataclasses.replace(spec, scale=round(scale, 6))
