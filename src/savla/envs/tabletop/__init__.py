"""The tabletop suite: fast MuJoCo pick-and-place tasks in clutter (scene, robot, tasks, expert)."""

from savla.envs.tabletop.tasks import TASKS

__all__ = ["TASKS"]
