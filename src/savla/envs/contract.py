"""The observation / ``info`` contract every savla environment keeps (tabletop, LIBERO, ...).

Models, rewards and evaluation depend on this module only, never on a simulator. One place
defines the keys so that train, eval and deployment cannot drift.

Observation (a ``dict``; in vector envs every array gains a leading env axis):
    ``agentview``   uint8 (H, W, 3)  third-person camera
    ``wrist``       uint8 (H, W, 3)  eye-in-hand camera
    ``proprio``     float32 (PROPRIO_DIM,)  eef position (3), eef orientation as axis-angle (3),
                    gripper opening in [0, 1] (1)
    ``instruction`` str             the natural-language task instruction
  optional, when the env is built with ``depth=True`` / ``camera_params=True``:
    ``agentview_depth``, ``wrist_depth``   float32 (H, W) metric depth along the optical axis
    ``agentview_K``, ``wrist_K``           float32 (3, 3) intrinsics
    ``agentview_T``, ``wrist_T``           float32 (4, 4) camera-to-world extrinsics
                                           (OpenCV convention: x right, y down, z forward)

``info["geometry"]`` (every step; privileged, for dense rewards and scripted experts):
    ``eef_pos``, ``obj_pos``, ``dest_pos``  float32 (3,) world frame, metres
    ``gripper_opening``                      float in [0, 1] (1 = fully open)
    ``grasped``                              bool, object held between the fingers
    ``obj_contact``                          bool, any finger touches the object
    ``success``                              bool, the task's geometric predicate holds
``info["success"]`` repeats ``geometry["success"]`` for convenience.
"""

from __future__ import annotations

import string
from typing import Final

import gymnasium as gym
import numpy as np

VIEWS: Final = ("agentview", "wrist")
PROPRIO_DIM: Final = 7
ACTION_DIM: Final = 7  # OSC_POSE: delta position (3), delta axis-angle rotation (3), gripper (1)
GRIPPER_INDEX: Final = 6  # action[6] > 0 closes the gripper, < 0 opens it (LIBERO convention: -1 open, +1 close)
GEOMETRY_KEYS: Final = ("eef_pos", "obj_pos", "dest_pos", "gripper_opening", "grasped", "obj_contact", "success")
CONTROL_HZ: Final = 20
INSTRUCTION_CHARSET: Final = string.ascii_letters + string.digits + " ,.'-"
INSTRUCTION_MAX_LEN: Final = 256


def observation_space(image_size: int, depth: bool = False, camera_params: bool = False) -> gym.spaces.Dict:
    """The observation space every savla env declares (keys as documented above)."""
    s = image_size
    spaces: dict[str, gym.Space] = {v: gym.spaces.Box(0, 255, shape=(s, s, 3), dtype=np.uint8) for v in VIEWS}
    spaces["proprio"] = gym.spaces.Box(-np.inf, np.inf, shape=(PROPRIO_DIM,), dtype=np.float32)
    spaces["instruction"] = gym.spaces.Text(max_length=INSTRUCTION_MAX_LEN, min_length=1, charset=INSTRUCTION_CHARSET)
    if depth:
        for v in VIEWS:
            spaces[f"{v}_depth"] = gym.spaces.Box(0.0, np.inf, shape=(s, s), dtype=np.float32)
    if camera_params:
        for v in VIEWS:
            spaces[f"{v}_K"] = gym.spaces.Box(-np.inf, np.inf, shape=(3, 3), dtype=np.float32)
            spaces[f"{v}_T"] = gym.spaces.Box(-np.inf, np.inf, shape=(4, 4), dtype=np.float32)
    return gym.spaces.Dict(spaces)


def side_by_side(obs: dict) -> np.ndarray:
    """Both views of an observation next to each other (what ``env.render()`` shows)."""
    return np.concatenate([obs[v] for v in VIEWS], axis=1)
