"""Geometric success predicates, checked every step from simulator state.

Success means the target rests on (plate) or inside (tray) the destination region, has settled,
and is released: no finger touches it. Pure functions of positions so tests can set states directly.
"""

from __future__ import annotations

from typing import Final

import numpy as np

from savla.envs.tabletop.scene import KINDS, PLATE_RADIUS, TRAY_INNER

PLATE_MARGIN: Final = 0.012  # object centre must be this far inside the plate rim (m)
TRAY_MARGIN: Final = 0.008  # ... inside the tray walls
REST_SPEED: Final = 0.05  # m/s; above this the object is still moving
HEIGHT_TOL: Final = 0.015  # how far the object bottom may float above the support surface


def on_plate(obj_pos: np.ndarray, obj_half_height: float, plate_pos: np.ndarray) -> bool:
    """Centre over the plate and bottom on the plate's top surface."""
    planar = float(np.linalg.norm(obj_pos[:2] - plate_pos[:2]))
    bottom = float(obj_pos[2]) - obj_half_height
    top = float(plate_pos[2]) + KINDS["plate"].top
    return planar < PLATE_RADIUS - PLATE_MARGIN and top - 0.01 < bottom < top + HEIGHT_TOL


def in_tray(obj_pos: np.ndarray, obj_half_height: float, tray_pos: np.ndarray, tray_yaw: float) -> bool:
    """Centre within the tray walls (in the tray frame) and bottom near the tray floor."""
    d = obj_pos[:2] - tray_pos[:2]
    c, s = np.cos(tray_yaw), np.sin(tray_yaw)
    local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
    inside = abs(local[0]) < TRAY_INNER[0] - TRAY_MARGIN and abs(local[1]) < TRAY_INNER[1] - TRAY_MARGIN
    bottom = float(obj_pos[2]) - obj_half_height
    top = float(tray_pos[2]) + KINDS["tray"].top
    return bool(inside) and top - 0.01 < bottom < top + HEIGHT_TOL


def placed(
    dest_kind: str,
    obj_pos: np.ndarray,
    obj_half_height: float,
    obj_speed: float,
    dest_pos: np.ndarray,
    dest_yaw: float,
    touching: bool,
) -> bool:
    """The task predicate: in/on the destination, at rest, released."""
    if touching or obj_speed > REST_SPEED:
        return False
    if dest_kind == "plate":
        return on_plate(obj_pos, obj_half_height, dest_pos)
    if dest_kind == "tray":
        return in_tray(obj_pos, obj_half_height, dest_pos, dest_yaw)
    raise ValueError(f"unknown destination kind {dest_kind!r}")
