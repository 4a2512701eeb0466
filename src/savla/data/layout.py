"""The one table that maps savla observation keys to LIBERO's HDF5 names and back.

LIBERO stores each demo as ``data/demo_N/obs/<name>``; savla's observation contract
(:mod:`savla.envs.contract`) uses ``agentview``, ``wrist`` and a 7-dim ``proprio``. Keeping the
mapping here means a real LIBERO file and a file written by :mod:`savla.data.hdf5` load through the
same reader.

LIBERO's ``gripper_states`` are the two finger joint positions (metres, left ``+``, right ``-``);
savla's proprio carries one gripper opening in [0, 1]. Files written by savla store the opening as
one column; two columns are converted with :func:`finger_qpos_to_opening`.
"""

from __future__ import annotations

from typing import Final

import numpy as np

from savla.envs.contract import PROPRIO_DIM

# savla image view -> LIBERO obs dataset name.
IMAGE_KEYS: Final[dict[str, str]] = {
    "agentview": "agentview_rgb",
    "wrist": "eye_in_hand_rgb",
}
# LIBERO obs dataset name -> the slice of savla's proprio it fills (eef pos, axis-angle, gripper).
PROPRIO_SLICES: Final[dict[str, slice]] = {
    "ee_pos": slice(0, 3),
    "ee_ori": slice(3, 6),
    "gripper_states": slice(6, 7),
}
# LIBERO also keeps eef pose as one 6-dim array; written for compatibility, not read back.
EE_STATES_KEY: Final = "ee_states"
# Panda finger joint travel: each finger moves 0..0.04 m, so the full opening is 0.08 m.
PANDA_FULL_OPENING_M: Final = 0.08

# Attribute names (LIBERO's, plus savla's per-demo additions for multi-task files).
ATTR_ENV_ARGS: Final = "env_args"
ATTR_PROBLEM_INFO: Final = "problem_info"
ATTR_TOTAL: Final = "total"
ATTR_NUM_DEMOS: Final = "num_demos"
ATTR_NUM_SAMPLES: Final = "num_samples"
ATTR_TASK: Final = "task"
ATTR_INSTRUCTION: Final = "instruction"
ATTR_PERTURB: Final = "perturb"
# Marks files written by savla; LIBERO's own files lack it (their images are stored upside down).
ATTR_WRITER: Final = "savla_writer"
WRITER_VERSION: Final = "savla-1"

assert sum(s.stop - s.start for s in PROPRIO_SLICES.values()) == PROPRIO_DIM


def split_proprio(proprio: np.ndarray) -> dict[str, np.ndarray]:
    """(T, 7) savla proprio -> ``{ee_pos: (T,3), ee_ori: (T,3), gripper_states: (T,1)}``."""
    return {name: np.asarray(proprio[:, sl], dtype=np.float32) for name, sl in PROPRIO_SLICES.items()}


def finger_qpos_to_opening(gripper_states: np.ndarray) -> np.ndarray:
    """LIBERO (T, 2) finger joint positions -> (T, 1) opening in [0, 1] (1 = fully open)."""
    width = gripper_states[:, 0] - gripper_states[:, 1]  # (T,) metres between the fingers
    return np.clip(width / PANDA_FULL_OPENING_M, 0.0, 1.0).astype(np.float32)[:, None]


def join_proprio(parts: dict[str, np.ndarray]) -> np.ndarray:
    """Inverse of :func:`split_proprio`; accepts LIBERO's 2-column ``gripper_states`` too."""
    grip = np.asarray(parts["gripper_states"])
    if grip.ndim == 1:
        grip = grip[:, None]
    if grip.shape[1] == 2:
        grip = finger_qpos_to_opening(grip)
    ee_pos = np.asarray(parts["ee_pos"], dtype=np.float32)
    ee_ori = np.asarray(parts["ee_ori"], dtype=np.float32)
    return np.concatenate([ee_pos, ee_ori, grip[:, :1].astype(np.float32)], axis=1)  # (T, 7)
