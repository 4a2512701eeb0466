"""The dense reward's configuration: the weight of the shaping term and the phase machine's thresholds."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class DenseRewardConfig:
    """Step-level phase reward (Reach -> Place -> Leave) plus the sparse success bonus.

    Distances are in metres and the gripper opening in [0, 1] (1 = open), as in
    ``info["geometry"]``. The defaults fit the tabletop suite's 4-6 cm objects.
    """

    lambda_: float = 0.3
    """Weight of the shaping term: a phase completed from start to end earns ``lambda_`` in total."""
    clip: float | None = 0.1
    """Clip each step's shaping reward to ``[-clip, clip]`` (0.1, as the method's code does: one
    jump of a distance, e.g. when the object slips, cannot outweigh a phase's progress); None keeps
    it unclipped."""
    success_bonus: float = 1.0
    """Sparse reward added on the first step the task succeeds (once per episode)."""

    window: int = 4
    """Steps over which a state must hold to count as stable (grasped, released, dropped)."""
    min_dwell: int = 4
    """Steps a phase lasts at least before it may switch again (hysteresis on top of the window)."""
    grasp_distance: float = 0.05
    """An object farther than this from the eef cannot be in the hand."""
    offset_tol: float = 0.01
    """Max deviation of the object-eef offset over the window for the grasp to be stable."""
    gripper_tol: float = 0.03
    """Max range of the gripper opening over the window for the gripper to be stable."""
    closed_below: float = 0.85
    """Gripper openings below this count as closed (on something)."""
    empty_below: float = 0.05
    """Gripper openings below this mean the fingers met each other: nothing is held."""
    open_above: float = 0.9
    """Gripper openings above this count as open (released); kept above ``closed_below`` for hysteresis."""
    still_tol: float = 0.005
    """Max deviation of the object position over the window for the object to be at rest."""
    dest_radius: float = 0.06
    """An object at rest within this distance of the destination (or satisfying success) is placed."""
    leave_on_success: bool = True
    """Enter Leave on the first successful step after a grasp, without waiting a window: the task
    predicate already requires the object released, at rest and in place, and episodes that end on
    success would otherwise never show Leave."""
    leave_distance: float = 0.10
    """Retreat (m) from the released object that earns the full Leave credit. The eef-object
    distance is ~0 when Leave starts, so it cannot normalise that phase as it does Reach and Place."""
    min_ref: float = 0.02
    """Floor of the start-of-phase distance used to normalise Reach and Place (avoids dividing by ~0)."""

    def __post_init__(self) -> None:
        if self.lambda_ < 0:
            raise ValueError(f"lambda_ must be >= 0, got {self.lambda_}")
        if self.clip is not None and self.clip <= 0:
            raise ValueError(f"clip must be positive or None, got {self.clip}")
        if self.success_bonus < 0:
            raise ValueError(f"success_bonus must be >= 0, got {self.success_bonus}")
        if self.window < 2:
            raise ValueError(f"window must be >= 2 steps (one step cannot show stability), got {self.window}")
        if self.min_dwell < 1:
            raise ValueError(f"min_dwell must be >= 1, got {self.min_dwell}")
        for name in ("grasp_distance", "offset_tol", "gripper_tol", "still_tol", "dest_radius", "leave_distance", "min_ref"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not 0 <= self.empty_below < self.closed_below <= self.open_above <= 1:
            raise ValueError(
                "gripper thresholds must satisfy 0 <= empty_below < closed_below <= open_above <= 1, got "
                f"{self.empty_below}, {self.closed_below}, {self.open_above}"
            )
