"""Perturbation families (camera, robot_init, layout) with five levels each, after LIBERO-PLUS.

A perturbed episode is named by ``(task, family, level, sample)``; everything random about the
perturbation is drawn from :func:`perturbation_rng` of that tuple, so the same name always gives the
same camera pose / robot start / object offsets, on any machine and in any worker. The per-seed
randomisation of unperturbed episodes (small layout jitter so demos differ) is separate and comes
from the episode's own ``np_random``.

Level tables (level ``l`` draws a magnitude uniformly between entry ``l-1`` and entry ``l``):

==========  =========================================================================
camera      azimuth |deg| 0-15-30-45-60-75, elevation |deg| 0-4-8-12-16-20,
            distance scale 1.0-1.2-1.4-1.6-1.8-2.0, roll/pitch/yaw jitter up to 1..5 deg.
            Moves the agentview camera only (the image, not the scene).
robot_init  eef position offset |m| 0-0.03-0.06-0.09-0.12-0.15 (random direction, z kept
            above the clutter), eef rotation offset |deg| 0-6-12-18-24-30 (mostly yaw).
layout      per-object position offset |m| 0-0.015-0.03-0.045-0.06-0.075 (random direction),
            destination included; referring expressions ("the left cube") stay true.
==========  =========================================================================
"""

from __future__ import annotations

import dataclasses
import zlib
from typing import Final

import numpy as np

from savla.errors import SavlaError

PERTURBATION_FAMILIES: Final = ("camera", "robot_init", "layout")
LEVELS: Final = (1, 2, 3, 4, 5)

# Magnitude ladders: level l draws between entry l-1 and entry l (index 0 = unperturbed).
CAMERA_AZIMUTH_DEG: Final = (0.0, 15.0, 30.0, 45.0, 60.0, 75.0)
CAMERA_ELEVATION_DEG: Final = (0.0, 4.0, 8.0, 12.0, 16.0, 20.0)
CAMERA_DISTANCE_SCALE: Final = (1.0, 1.2, 1.4, 1.6, 1.8, 2.0)
CAMERA_JITTER_DEG: Final = (0.0, 1.0, 2.0, 3.0, 4.0, 5.0)
ROBOT_POS_M: Final = (0.0, 0.03, 0.06, 0.09, 0.12, 0.15)
ROBOT_ROT_DEG: Final = (0.0, 6.0, 12.0, 18.0, 24.0, 30.0)
LAYOUT_POS_M: Final = (0.0, 0.015, 0.03, 0.045, 0.06, 0.075)


def parse_perturb(spec: str | None) -> tuple[str, int] | None:
    """``"camera:3"`` -> ``("camera", 3)``; ``None`` / ``""`` / ``"none"`` -> ``None`` (unperturbed)."""
    if spec is None or spec == "" or spec == "none":
        return None
    if not isinstance(spec, str) or ":" not in spec:
        raise SavlaError(
            f"perturbation '{spec}' must look like family:level, e.g. camera:3 "
            f"(families: {', '.join(PERTURBATION_FAMILIES)}; levels 1-5)"
        )
    family, _, raw_level = spec.partition(":")
    if family not in PERTURBATION_FAMILIES:
        raise SavlaError(f"unknown perturbation family '{family}'; choose one of {', '.join(PERTURBATION_FAMILIES)}")
    try:
        level = int(raw_level)
    except ValueError:
        raise SavlaError(f"perturbation level '{raw_level}' is not an integer; use 1-5") from None
    if level not in LEVELS:
        raise SavlaError(f"perturbation level {level} is out of range; use 1-5")
    return family, level


def perturbation_rng(task: str, family: str, level: int, sample: int) -> np.random.Generator:
    """A generator that depends only on ``(task, family, level, sample)`` (stable across processes)."""
    key = zlib.crc32(f"{task}|{family}|{level}".encode())
    return np.random.default_rng([key, int(sample) & 0xFFFFFFFF, int(sample) >> 32])


def _between(rng: np.random.Generator, ladder: tuple[float, ...], level: int) -> float:
    return float(rng.uniform(ladder[level - 1], ladder[level]))


def _signed(rng: np.random.Generator, value: float) -> float:
    return value if rng.random() < 0.5 else -value


@dataclasses.dataclass(frozen=True)
class CameraOffset:
    """A change of the agentview camera relative to its nominal pose (degrees, ratio)."""

    azimuth: float = 0.0  # rotation about the vertical axis through the look-at point
    elevation: float = 0.0  # added to the nominal elevation
    distance_scale: float = 1.0  # multiplies the distance to the look-at point
    roll: float = 0.0  # rotation about the optical axis
    pitch: float = 0.0  # small orientation jitter of the look direction
    yaw: float = 0.0  # small orientation jitter of the look direction


def camera_offset(task: str, level: int, sample: int) -> CameraOffset:
    """The deterministic camera change of ``(task, "camera", level, sample)``."""
    rng = perturbation_rng(task, "camera", level, sample)
    jitter = CAMERA_JITTER_DEG[level]
    return CameraOffset(
        azimuth=_signed(rng, _between(rng, CAMERA_AZIMUTH_DEG, level)),
        elevation=_signed(rng, _between(rng, CAMERA_ELEVATION_DEG, level)),
        distance_scale=_between(rng, CAMERA_DISTANCE_SCALE, level),
        roll=float(rng.uniform(-jitter, jitter)),
        pitch=float(rng.uniform(-jitter, jitter)),
        yaw=float(rng.uniform(-jitter, jitter)),
    )


def random_unit(rng: np.random.Generator, dim: int) -> np.ndarray:
    v = rng.normal(size=dim)
    return v / max(float(np.linalg.norm(v)), 1e-9)


@dataclasses.dataclass(frozen=True)
class RobotInitOffset:
    """A change of the initial end-effector pose: position (m) and axis-angle rotation (rad)."""

    dpos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    drot: tuple[float, float, float] = (0.0, 0.0, 0.0)


def scaled_camera_offset(off: CameraOffset, scale: float) -> CameraOffset:
    """``off`` with every change from the nominal pose times ``scale`` (0 = nominal, 1 = ``off``):
    the way from the unperturbed view to a perturbed one, for a training curriculum."""
    return CameraOffset(
        azimuth=off.azimuth * scale, elevation=off.elevation * scale,
        distance_scale=1.0 + (off.distance_scale - 1.0) * scale,
        roll=off.roll * scale, pitch=off.pitch * scale, yaw=off.yaw * scale,
    )


def scaled_robot_init_offset(off: RobotInitOffset, scale: float) -> RobotInitOffset:
    """``off`` with its position offset and rotation angle times ``scale`` (same direction and axis)."""
    px, py, pz = (float(x) * scale for x in off.dpos)
    rx, ry, rz = (float(x) * scale for x in off.drot)
    return RobotInitOffset(dpos=(px, py, pz), drot=(rx, ry, rz))


SCALABLE_FAMILIES: Final = ("camera", "robot_init")  # families whose offset a reset can scale (``perturb_scale``)


def robot_init_offset(task: str, level: int, sample: int) -> RobotInitOffset:
    """The deterministic robot start change of ``(task, "robot_init", level, sample)``.

    The direction is uniform on the sphere but flattened in z (x0.5) so that big offsets move the
    hand across the table rather than into it; the rotation is mostly about the vertical axis,
    with a tilt of at most a third of the angle.
    """
    rng = perturbation_rng(task, "robot_init", level, sample)
    direction = random_unit(rng, 3) * np.array([1.0, 1.0, 0.5])
    direction /= max(float(np.linalg.norm(direction)), 1e-9)
    dpos = direction * _between(rng, ROBOT_POS_M, level)
    angle = np.deg2rad(_between(rng, ROBOT_ROT_DEG, level))
    tilt_axis = random_unit(rng, 2)
    axis = np.array([tilt_axis[0] / 3.0, tilt_axis[1] / 3.0, _signed(rng, 1.0)])
    axis /= float(np.linalg.norm(axis))
    drot = axis * angle
    return RobotInitOffset(dpos=tuple(float(x) for x in dpos), drot=tuple(float(x) for x in drot))


def layout_offsets(rng: np.random.Generator, level: int, n: int) -> np.ndarray:
    """Per-object planar offsets ``(n, 2)`` in metres with norms in the level's band.

    Takes the generator so the task can redraw (deterministically) when an offset would break its
    referring expression or make objects overlap.
    """
    norms = rng.uniform(LAYOUT_POS_M[level - 1], LAYOUT_POS_M[level], size=n)  # (n,)
    angles = rng.uniform(0.0, 2.0 * np.pi, size=n)  # (n,)
    return np.stack([np.cos(angles), np.sin(angles)], axis=1) * norms[:, None]  # (n, 2)


def describe_levels() -> dict[str, list[str]]:
    """A short human description of every family's levels (for ``savla envs list``)."""
    out: dict[str, list[str]] = {}
    out["camera"] = [
        f"L{l}: azimuth {CAMERA_AZIMUTH_DEG[l-1]:.0f}-{CAMERA_AZIMUTH_DEG[l]:.0f} deg, "
        f"elevation +-{CAMERA_ELEVATION_DEG[l-1]:.0f}-{CAMERA_ELEVATION_DEG[l]:.0f} deg, "
        f"distance x{CAMERA_DISTANCE_SCALE[l-1]:.1f}-{CAMERA_DISTANCE_SCALE[l]:.1f}, jitter <={CAMERA_JITTER_DEG[l]:.0f} deg"
        for l in LEVELS
    ]
    out["robot_init"] = [
        f"L{l}: eef offset {ROBOT_POS_M[l-1]*100:.0f}-{ROBOT_POS_M[l]*100:.0f} cm, "
        f"rotation {ROBOT_ROT_DEG[l-1]:.0f}-{ROBOT_ROT_DEG[l]:.0f} deg"
        for l in LEVELS
    ]
    out["layout"] = [
        f"L{l}: object offsets {LAYOUT_POS_M[l-1]*100:.1f}-{LAYOUT_POS_M[l]*100:.1f} cm each" for l in LEVELS
    ]
    return out
