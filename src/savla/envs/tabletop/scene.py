"""MJCF for the tabletop scene: table, a low-poly SCARA-style robot, cameras and the task's objects.

World frame: the table top is the plane ``z = 0``; the agentview camera looks from ``-y`` towards
``+y``, so in its image ``+x`` is *right* and ``-y`` is *front* (near the camera). The robot stands
at the back of the table (``y = ROBOT_BASE_Y``).

The hand is a free body welded to a mocap target (the usual low-cost operational-space control);
its two fingers are slide joints driven by position actuators, so objects are held by contact
friction only. The SCARA links and the pedestal are cosmetic (no collisions): their poses are
solved from the hand position each step so that the robot looks like one machine in the images.
"""

from __future__ import annotations

import dataclasses
from typing import Final

import numpy as np

# --- geometry constants (metres) -----------------------------------------------------------------
TABLE_HALF: Final = (0.45, 0.40)  # table top half extents in x, y
TABLE_CENTER_Y: Final = 0.05
ROBOT_BASE_Y: Final = 0.42  # pedestal position on the back of the table
SHOULDER_Z: Final = 0.40  # height of the SCARA links
LINK_LEN: Final = 0.42  # both SCARA links
FOREARM_LEN: Final = 0.75  # quill from the palm upwards
FINGER_OPEN_X: Final = 0.052  # finger body centre when fully open
FINGER_HALF: Final = (0.006, 0.012, 0.022)  # finger box half sizes (thickness, width, height)
FINGER_Z: Final = 0.01  # finger box centre above the grip point (the eef)
FINGER_TRAVEL: Final = 0.045  # slide range of each finger (0 = open)

COLORS: Final = {
    "red": (0.85, 0.15, 0.12, 1.0),
    "blue": (0.15, 0.35, 0.85, 1.0),
    "green": (0.15, 0.7, 0.25, 1.0),
    "yellow": (0.95, 0.8, 0.1, 1.0),
    "purple": (0.55, 0.25, 0.75, 1.0),
    "orange": (0.95, 0.5, 0.1, 1.0),
    "white": (0.92, 0.92, 0.88, 1.0),
    "wood": (0.62, 0.45, 0.28, 1.0),
    "teal": (0.1, 0.6, 0.6, 1.0),
    "grey": (0.55, 0.55, 0.58, 1.0),
}


@dataclasses.dataclass(frozen=True)
class Kind:
    """Shape facts of one object kind."""

    graspable: bool  # free joint and can be picked; otherwise a static body
    half_height: float  # centre height above the table when resting
    footprint: float  # radius used for overlap checks on the table
    top: float  # height of the surface an object is placed on (destinations)


KINDS: Final = {
    "cube": Kind(True, 0.02, 0.029, 0.04),
    "block": Kind(True, 0.03, 0.026, 0.06),
    "can": Kind(True, 0.03, 0.021, 0.06),
    "plate": Kind(False, 0.0, 0.078, 0.012),
    "tray": Kind(False, 0.0, 0.098, 0.006),
    "mug": Kind(False, 0.0, 0.047, 0.09),
}
PLATE_RADIUS: Final = 0.075
TRAY_INNER: Final = (0.078, 0.058)  # inner half extents of the tray floor
TRAY_WALL_H: Final = 0.035


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """One object of a task scene: a name unique in the scene, a kind and a colour."""

    name: str
    kind: str
    color: str


@dataclasses.dataclass(frozen=True)
class RenderSettings:
    """Renderer knobs that cost speed (everything off by default)."""

    shadows: bool = False  # shadow mapping from the key light (about 100x slower on CPU)
    msaa: int = 0  # multisample anti-aliasing samples for offscreen buffers (0 = off)
    max_size: int = 640  # offscreen framebuffer side; must cover the largest image

    def __post_init__(self) -> None:
        if self.msaa < 0:
            raise ValueError(f"msaa must be >= 0, got {self.msaa}")
        if self.max_size <= 0:
            raise ValueError(f"max_size must be positive, got {self.max_size}")


def _rgba(color: str) -> str:
    return " ".join(f"{c:g}" for c in COLORS[color])


def _object_xml(obj: ObjectSpec) -> str:
    """Bodies are built at the origin; the env moves them each reset."""
    rgba = _rgba(obj.color)
    k = KINDS[obj.kind]
    n = obj.name
    if obj.kind == "cube":
        geom = f'<geom name="{n}" type="box" size="0.02 0.02 0.02" rgba="{rgba}" density="400"/>'
    elif obj.kind == "block":
        geom = f'<geom name="{n}" type="box" size="0.018 0.018 0.03" rgba="{rgba}" density="400"/>'
    elif obj.kind == "can":
        geom = f'<geom name="{n}" type="cylinder" size="0.021 0.03" rgba="{rgba}" density="400"/>'
    elif obj.kind == "plate":
        return (
            f'<body name="{n}" pos="0 0 0">'
            f'<geom name="{n}" type="cylinder" size="{PLATE_RADIUS} 0.006" pos="0 0 0.006" rgba="{rgba}"/>'
            f'<geom name="{n}_rim" type="cylinder" size="0.05 0.0005" pos="0 0 0.0121" rgba="0.8 0.8 0.76 1" contype="0" conaffinity="0"/>'
            "</body>"
        )
    elif obj.kind == "tray":
        ix, iy = TRAY_INNER
        t, h = 0.006, TRAY_WALL_H / 2
        walls = [
            (0, iy + t, ix + 2 * t, t),
            (0, -iy - t, ix + 2 * t, t),
            (ix + t, 0, t, iy),
            (-ix - t, 0, t, iy),
        ]
        parts = [f'<geom name="{n}" type="box" size="{ix + 2 * t} {iy + 2 * t} 0.003" pos="0 0 0.003" rgba="{rgba}"/>']
        for i, (x, y, sx, sy) in enumerate(walls):
            parts.append(
                f'<geom name="{n}_wall{i}" type="box" size="{sx} {sy} {h}" pos="{x} {y} {h}" rgba="{rgba}"/>'
            )
        return f'<body name="{n}" pos="0 0 0">{"".join(parts)}</body>'
    elif obj.kind == "mug":
        return (
            f'<body name="{n}" pos="0 0 0">'
            f'<geom name="{n}" type="cylinder" size="0.032 0.045" pos="0 0 0.045" rgba="{rgba}"/>'
            f'<geom name="{n}_handle" type="box" size="0.012 0.005 0.025" pos="0.04 0 0.05" rgba="{rgba}"/>'
            "</body>"
        )
    else:
        raise ValueError(f"unknown object kind {obj.kind!r}")
    assert k.graspable
    return f'<body name="{n}" pos="0 0 {k.half_height}"><freejoint name="{n}_joint"/>{geom}</body>'


def _robot_xml() -> str:
    fx, fy, fz = FINGER_HALF
    grey = _rgba("grey")
    dark = "0.25 0.25 0.28 1"
    pad = "0.15 0.15 0.15 1"
    finger = (
        '<body name="finger_{side}" pos="{x} 0 {z}">'
        '<joint name="finger_{side}" type="slide" axis="{ax} 0 0" range="0 {travel}" damping="4" armature="0.01"/>'
        '<geom name="finger_{side}" type="box" size="{fx} {fy} {fz}" rgba="{pad}" friction="1.5 0.02 0.001" condim="4" density="1000"/>'
        "</body>"
    )
    fingers = "".join(
        finger.format(side=s, x=sign * FINGER_OPEN_X, z=FINGER_Z, ax=-sign, travel=FINGER_TRAVEL, fx=fx, fy=fy, fz=fz, pad=pad)
        for s, sign in (("left", -1), ("right", 1))
    )
    return f"""
    <body name="pedestal" pos="0 {ROBOT_BASE_Y} 0">
      <geom type="cylinder" size="0.07 0.01" pos="0 0 0.01" rgba="{dark}" contype="0" conaffinity="0"/>
      <geom type="cylinder" size="0.045 {SHOULDER_Z / 2}" pos="0 0 {SHOULDER_Z / 2}" rgba="{grey}" contype="0" conaffinity="0"/>
    </body>
    <body name="link1" mocap="true" pos="0 {ROBOT_BASE_Y} {SHOULDER_Z}">
      <geom type="box" size="{LINK_LEN / 2} 0.03 0.02" pos="{LINK_LEN / 2} 0 0" rgba="{grey}" contype="0" conaffinity="0"/>
      <geom type="cylinder" size="0.045 0.03" rgba="{dark}" contype="0" conaffinity="0"/>
    </body>
    <body name="link2" mocap="true" pos="0 {ROBOT_BASE_Y - LINK_LEN} {SHOULDER_Z + 0.045}">
      <geom type="box" size="{LINK_LEN / 2} 0.025 0.018" pos="{LINK_LEN / 2} 0 0" rgba="{grey}" contype="0" conaffinity="0"/>
      <geom type="cylinder" size="0.04 0.028" rgba="{dark}" contype="0" conaffinity="0"/>
      <geom type="cylinder" size="0.035 0.028" pos="{LINK_LEN} 0 0" rgba="{dark}" contype="0" conaffinity="0"/>
    </body>
    <body name="hand_target" mocap="true" pos="0 0 0.3"/>
    <body name="hand" pos="0 0 0.3" gravcomp="1">
      <freejoint name="hand_joint"/>
      <site name="eef" size="0.004" rgba="1 0 0 0" group="4"/>
      <geom name="palm" type="box" size="0.065 0.022 0.01" pos="0 0 {FINGER_Z + fz + 0.01}" rgba="{dark}" density="300"/>
      <geom name="wrist" type="cylinder" size="0.028 0.02" pos="0 0 {FINGER_Z + fz + 0.04}" rgba="{grey}" density="300"/>
      <geom name="forearm" type="capsule" fromto="0 0 {FINGER_Z + fz + 0.06} 0 0 {FOREARM_LEN}" size="0.016" rgba="{grey}" contype="0" conaffinity="0" density="100"/>
      <camera name="wrist" pos="0 -0.06 {FINGER_Z + fz + 0.012}" xyaxes="1 0 0 0 0.866 0.5" fovy="75"/>
      {fingers}
    </body>"""


def build_mjcf(objects: list[ObjectSpec], render: RenderSettings, timestep: float = 0.005) -> str:
    """The full MJCF of a task scene; objects are placed later, at reset.

    Low-poly on purpose: coarse tessellation of round shapes and a box floor (a plane is drawn as
    a grid) make a 64x64 render about 4x cheaper on a CPU rasteriser.
    """
    tx, ty = TABLE_HALF
    shadow = "true" if render.shadows else "false"
    shadowsize = 2048 if render.shadows else 0
    objs = "\n    ".join(_object_xml(o) for o in objects)
    legs = "".join(
        f'<geom type="box" size="0.025 0.025 0.37" pos="{sx * (tx - 0.04)} {TABLE_CENTER_Y + sy * (ty - 0.04)} -0.41" '
        f'rgba="0.35 0.27 0.2 1" contype="0" conaffinity="0"/>'
        for sx in (-1, 1)
        for sy in (-1, 1)
    )
    return f"""<mujoco model="savla_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" integrator="implicitfast" cone="pyramidal"/>
  <visual>
    <global offwidth="{render.max_size}" offheight="{render.max_size}"/>
    <quality numslices="8" numstacks="4" numquads="1" shadowsize="{shadowsize}" offsamples="{render.msaa}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
    <rgba haze="0.6 0.65 0.7 1"/>
    <map znear="0.003" zfar="25"/>
  </visual>
  <statistic extent="2" center="0 0 0"/>
  <default>
    <geom friction="1.0 0.01 0.0001" solref="0.01 1"/>
  </default>
  <worldbody>
    <light name="key" pos="0.3 -0.5 1.6" dir="-0.2 0.3 -1" diffuse="0.55 0.55 0.55" specular="0.1 0.1 0.1" castshadow="{shadow}"/>
    <geom name="floor" type="box" pos="0 0 -0.8" size="10 10 0.02" rgba="0.42 0.42 0.45 1" condim="6" friction="1 0.01 0.01"/>
    <geom name="table" type="box" size="{tx} {ty} 0.02" pos="0 {TABLE_CENTER_Y} -0.02" rgba="0.72 0.66 0.56 1"/>
    {legs}
    <camera name="agentview" pos="0 -0.8 0.6" xyaxes="1 0 0 0 0.6 0.8" fovy="45"/>
    {_robot_xml()}
    {objs}
  </worldbody>
  <equality>
    <weld body1="hand_target" body2="hand" solref="0.01 1"/>
  </equality>
  <contact>
    <exclude body1="finger_left" body2="finger_right"/>
  </contact>
  <actuator>
    <position name="finger_left" joint="finger_left" kp="400" ctrlrange="0 {FINGER_TRAVEL}" forcerange="-25 25"/>
    <position name="finger_right" joint="finger_right" kp="400" ctrlrange="0 {FINGER_TRAVEL}" forcerange="-25 25"/>
  </actuator>
</mujoco>
"""


def scara_poses(quill_xy: np.ndarray) -> tuple[tuple[np.ndarray, float], tuple[np.ndarray, float]]:
    """Planar two-link IK from the shoulder to the quill: ((link1 pos, yaw), (link2 pos, yaw)).

    Purely cosmetic: beyond reach the arm points straight at the quill. The elbow bends to the
    side of the quill so the links stay clear of the camera's view of the table centre.
    """
    base = np.array([0.0, ROBOT_BASE_Y])
    d = quill_xy - base
    r = float(np.clip(np.linalg.norm(d), 1e-6, 2 * LINK_LEN - 1e-6))
    heading = float(np.arctan2(d[1], d[0]))
    bend = float(np.arccos(np.clip(r / (2 * LINK_LEN), -1.0, 1.0)))
    side = 1.0 if quill_xy[0] >= 0 else -1.0
    yaw1 = heading + side * bend
    elbow = base + LINK_LEN * np.array([np.cos(yaw1), np.sin(yaw1)])
    e = quill_xy - elbow
    yaw2 = float(np.arctan2(e[1], e[0]))
    return (np.array([base[0], base[1], SHOULDER_Z]), yaw1), (np.array([elbow[0], elbow[1], SHOULDER_Z + 0.045]), yaw2)
