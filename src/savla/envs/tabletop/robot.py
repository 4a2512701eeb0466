"""OSC_POSE-like control of the welded hand, the finger actuators and the cosmetic arm.

An action ``a`` in [-1, 1]^7 moves the hand's *target* pose by ``a[:3] * max_dpos`` metres and
``a[3:6] * max_drot`` radians (axis-angle, world frame), like LIBERO's OSC_POSE delta controller;
``a[6]`` sets the finger targets (+1 closed, -1 open). The target is clamped to the workspace and
to ``max_lead`` from the actual hand so that pushing against the table cannot wind it up. Within
a 20 Hz control step the mocap target moves linearly over the physics substeps, which keeps the
grasp gentle.

Scale: ``|a_i| = 1`` is 5 cm (position) or 0.5 rad (rotation) per control step, i.e. at most
1 m/s and 10 rad/s at 20 Hz.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from savla.envs.tabletop import rotations as rot
from savla.envs.tabletop.scene import FINGER_TRAVEL, scara_poses


@dataclasses.dataclass(frozen=True)
class ControlConfig:
    """Controller scales and limits."""

    max_dpos: float = 0.05  # metres of target motion per control step at |action| = 1
    max_drot: float = 0.5  # radians of target rotation per control step at |action| = 1
    substeps: int = 10  # physics steps per control step (10 x 5 ms = 50 ms = 20 Hz)
    max_lead: float = 0.04  # the target may run at most this far ahead of the hand (m)
    workspace_low: tuple[float, float, float] = (-0.42, -0.34, 0.013)  # eef target box (m); fingertips stay above the table
    workspace_high: tuple[float, float, float] = (0.42, 0.36, 0.45)

    def __post_init__(self) -> None:
        if self.max_dpos <= 0 or self.max_drot <= 0 or self.substeps <= 0 or self.max_lead <= 0:
            raise ValueError("max_dpos, max_drot, substeps and max_lead must be positive")
        if any(lo >= hi for lo, hi in zip(self.workspace_low, self.workspace_high)):
            raise ValueError("workspace_low must be below workspace_high on every axis")


class Robot:
    """The hand, its fingers and the cosmetic SCARA links of one MuJoCo model."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, cfg: ControlConfig) -> None:
        self.model, self.data, self.cfg = model, data, cfg
        name2id = lambda kind, name: mujoco.mj_name2id(model, kind, name)  # noqa: E731
        self.hand_body = name2id(mujoco.mjtObj.mjOBJ_BODY, "hand")
        self.eef_site = name2id(mujoco.mjtObj.mjOBJ_SITE, "eef")
        joint = name2id(mujoco.mjtObj.mjOBJ_JOINT, "hand_joint")
        self.hand_qpos = int(model.jnt_qposadr[joint])
        self.hand_qvel = int(model.jnt_dofadr[joint])
        self.finger_qpos = [int(model.jnt_qposadr[name2id(mujoco.mjtObj.mjOBJ_JOINT, f"finger_{s}")]) for s in ("left", "right")]
        self.finger_qvel = [int(model.jnt_dofadr[name2id(mujoco.mjtObj.mjOBJ_JOINT, f"finger_{s}")]) for s in ("left", "right")]
        self.finger_geoms = [name2id(mujoco.mjtObj.mjOBJ_GEOM, f"finger_{s}") for s in ("left", "right")]
        mocap = lambda name: int(model.body_mocapid[name2id(mujoco.mjtObj.mjOBJ_BODY, name)])  # noqa: E731
        self.target_mocap = mocap("hand_target")
        self.link_mocaps = (mocap("link1"), mocap("link2"))
        self.low = np.array(cfg.workspace_low)
        self.high = np.array(cfg.workspace_high)
        self.target_pos = np.zeros(3)
        self.target_quat = np.array([1.0, 0.0, 0.0, 0.0])

    # --- state -----------------------------------------------------------------------------------
    def reset(self, pos: np.ndarray, quat: np.ndarray) -> None:
        """Put the hand (and its target) at a pose with the fingers open and everything at rest."""
        d = self.data
        d.qpos[self.hand_qpos : self.hand_qpos + 3] = pos
        d.qpos[self.hand_qpos + 3 : self.hand_qpos + 7] = quat
        d.qvel[self.hand_qvel : self.hand_qvel + 6] = 0.0
        for q, v in zip(self.finger_qpos, self.finger_qvel):
            d.qpos[q] = 0.0
            d.qvel[v] = 0.0
        d.ctrl[:] = 0.0
        self.target_pos = np.array(pos, dtype=np.float64)
        self.target_quat = np.array(quat, dtype=np.float64)
        d.mocap_pos[self.target_mocap] = self.target_pos
        d.mocap_quat[self.target_mocap] = self.target_quat
        self.update_cosmetics()

    @property
    def eef_pos(self) -> np.ndarray:
        return self.data.qpos[self.hand_qpos : self.hand_qpos + 3].copy()

    @property
    def eef_quat(self) -> np.ndarray:
        return self.data.qpos[self.hand_qpos + 3 : self.hand_qpos + 7].copy()

    @property
    def gripper_opening(self) -> float:
        """1 = fully open, 0 = fingers closed completely."""
        q = 0.5 * (self.data.qpos[self.finger_qpos[0]] + self.data.qpos[self.finger_qpos[1]])
        return float(np.clip(1.0 - q / FINGER_TRAVEL, 0.0, 1.0))

    def proprio(self) -> np.ndarray:
        """eef position (3), orientation axis-angle (3), gripper opening (1)."""
        return np.concatenate([self.eef_pos, rot.quat_to_axis_angle(self.eef_quat), [self.gripper_opening]]).astype(np.float32)

    # --- control ---------------------------------------------------------------------------------
    def step(self, action: np.ndarray) -> None:
        """Apply one control action and integrate the physics for one control period."""
        m, d, cfg = self.model, self.data, self.cfg
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        hand = self.eef_pos
        start_pos = d.mocap_pos[self.target_mocap].copy()
        goal = np.clip(self.target_pos + a[:3] * cfg.max_dpos, self.low, self.high)
        lead = goal - hand
        dist = float(np.linalg.norm(lead))
        if dist > cfg.max_lead + cfg.max_dpos:
            goal = hand + lead * ((cfg.max_lead + cfg.max_dpos) / dist)
        self.target_pos = goal
        dq = rot.axis_angle_to_quat(a[3:6] * cfg.max_drot)
        self.target_quat = rot.quat_mul(dq, self.target_quat)
        self.target_quat /= np.linalg.norm(self.target_quat)
        start_quat = d.mocap_quat[self.target_mocap].copy()
        if np.dot(start_quat, self.target_quat) < 0:
            start_quat = -start_quat
        d.ctrl[:2] = (a[6] + 1.0) * 0.5 * FINGER_TRAVEL
        s = np.arange(1, cfg.substeps + 1)[:, None] / cfg.substeps  # (n, 1)
        pos_path = (1 - s) * start_pos + s * self.target_pos  # (n, 3)
        quat_path = (1 - s) * start_quat + s * self.target_quat  # (n, 4)
        quat_path /= np.linalg.norm(quat_path, axis=1, keepdims=True)
        for p, q in zip(pos_path, quat_path):
            d.mocap_pos[self.target_mocap] = p
            d.mocap_quat[self.target_mocap] = q
            mujoco.mj_step(m, d)

    def update_cosmetics(self) -> None:
        """Pose the SCARA links over the hand's quill (visual only)."""
        (p1, yaw1), (p2, yaw2) = scara_poses(self.eef_pos[:2])
        d = self.data
        d.mocap_pos[self.link_mocaps[0]] = p1
        d.mocap_quat[self.link_mocaps[0]] = rot.yaw_quat(yaw1)
        d.mocap_pos[self.link_mocaps[1]] = p2
        d.mocap_quat[self.link_mocaps[1]] = rot.yaw_quat(yaw2)

    def finger_contacts(self, geom_ids: np.ndarray) -> tuple[bool, bool]:
        """Whether the left / right finger touches any geom in ``geom_ids`` (current contacts)."""
        d = self.data
        n = d.ncon
        if n == 0:
            return False, False
        g1 = d.contact.geom1[:n]
        g2 = d.contact.geom2[:n]
        hits = []
        for f in self.finger_geoms:
            pair = ((g1 == f) & np.isin(g2, geom_ids)) | ((g2 == f) & np.isin(g1, geom_ids))
            hits.append(bool(pair.any()))
        return hits[0], hits[1]
