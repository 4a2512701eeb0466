"""The tabletop suite: fast MuJoCo pick-and-place tasks in clutter.

Modules, one job each:
``scene`` (MJCF: table, low-poly robot, objects), ``robot`` (OSC_POSE-like control of the welded
hand and the finger actuators), ``tasks`` (the suite and constraint-checked layout sampling),
``predicates`` (success), ``camera`` (poses, intrinsics, extrinsics), ``env`` (the Gymnasium env),
``expert`` (scripted privileged expert), ``benchmark`` (throughput), ``rotations`` (quaternions).
"""

from savla.envs.tabletop.tasks import TASKS

__all__ = ["TASKS"]
