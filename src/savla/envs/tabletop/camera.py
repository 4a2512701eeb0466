"""Camera poses (look-at on a sphere around the table), intrinsics and OpenCV extrinsics."""

from __future__ import annotations

from typing import Final

import mujoco
import numpy as np

from savla.envs.perturbations import CameraOffset
from savla.envs.tabletop import rotations as rot

LOOKAT: Final = np.array([0.0, 0.08, 0.07])  # agentview aims here (table centre, slightly up)
NOMINAL_DISTANCE: Final = 1.05  # m from LOOKAT
NOMINAL_ELEVATION: Final = 35.0  # deg above the table plane
NOMINAL_AZIMUTH: Final = 0.0  # deg; 0 = in front of the table (on -y), looking towards the robot
_CV_FROM_MJ: Final = np.diag([1.0, -1.0, -1.0])  # MuJoCo camera (x right, y up, -z fwd) -> OpenCV


def _rotate(v: np.ndarray, axis: np.ndarray, deg: float) -> np.ndarray:
    return rot.quat_to_mat(rot.axis_angle_to_quat(axis / np.linalg.norm(axis) * np.deg2rad(deg))) @ v


def agentview_pose(offset: CameraOffset) -> tuple[np.ndarray, np.ndarray]:
    """World position and MuJoCo quaternion of the agentview camera after ``offset``."""
    az = np.deg2rad(NOMINAL_AZIMUTH + offset.azimuth)
    el = np.deg2rad(NOMINAL_ELEVATION + offset.elevation)
    dist = NOMINAL_DISTANCE * offset.distance_scale
    pos = LOOKAT + dist * np.array([np.sin(az) * np.cos(el), -np.cos(az) * np.cos(el), np.sin(el)])
    fwd = (LOOKAT - pos) / dist
    up_world = np.array([0.0, 0.0, 1.0])
    right = np.cross(fwd, up_world)
    right /= np.linalg.norm(right)
    # small orientation jitter: yaw about world up, pitch about the camera's right axis
    fwd = _rotate(fwd, up_world, offset.yaw)
    fwd = _rotate(fwd, right, offset.pitch)
    right = np.cross(fwd, up_world)
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    right, up = _rotate(right, fwd, -offset.roll), _rotate(up, fwd, -offset.roll)
    mat = np.stack([right, up, -fwd], axis=1)  # columns: camera x, y, z in world
    return pos, rot.mat_to_quat(mat)


def intrinsics(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """Pinhole K (3, 3) of a MuJoCo camera (square pixels, principal point at the image centre)."""
    f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2)
    return np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]], dtype=np.float32)


def extrinsics(data: mujoco.MjData, cam_id: int) -> np.ndarray:
    """Camera-to-world T (4, 4), OpenCV axes (x right, y down, z forward)."""
    T = np.eye(4, dtype=np.float32)
    T[:3, :3] = data.cam_xmat[cam_id].reshape(3, 3) @ _CV_FROM_MJ
    T[:3, 3] = data.cam_xpos[cam_id]
    return T
