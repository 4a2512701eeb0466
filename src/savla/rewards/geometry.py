"""Turn ``info["geometry"]`` (one env, a batched dict, or a list of per-env dicts) into arrays.

Rewards read nothing but these keys (see :mod:`savla.envs.contract`), so a reward can never depend
on which simulator produced the step.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from savla.envs.contract import GEOMETRY_KEYS
from savla.errors import SavlaError

# The geometry keys rewards read: a subset of the contract's, checked at import so they cannot drift.
REQUIRED_KEYS = ("eef_pos", "obj_pos", "dest_pos", "gripper_opening", "success")
assert set(REQUIRED_KEYS) <= set(GEOMETRY_KEYS), "rewards read geometry keys the env contract does not define"


@dataclass
class GeometryBatch:
    """The geometry of N envs at one step."""

    eef_pos: np.ndarray  # (N, 3)
    obj_pos: np.ndarray  # (N, 3)
    dest_pos: np.ndarray  # (N, 3)
    gripper_opening: np.ndarray  # (N,) in [0, 1], 1 = fully open
    success: np.ndarray  # (N,) bool

    @property
    def num_envs(self) -> int:
        return int(self.eef_pos.shape[0])

    @property
    def d_ro(self) -> np.ndarray:
        """(N,) distance end effector -> object."""
        return np.linalg.norm(self.eef_pos - self.obj_pos, axis=-1)

    @property
    def d_od(self) -> np.ndarray:
        """(N,) distance object -> destination."""
        return np.linalg.norm(self.obj_pos - self.dest_pos, axis=-1)


def _missing(keys: Any) -> list[str]:
    return [k for k in REQUIRED_KEYS if k not in keys]


def as_batch(geometry: Mapping[str, Any] | Sequence[Mapping[str, Any]], num_envs: int) -> GeometryBatch:
    """Stack ``geometry`` for ``num_envs`` envs; a single env's dict is accepted when ``num_envs == 1``."""
    if isinstance(geometry, Mapping):
        missing = _missing(geometry)
        if missing:
            raise SavlaError(f"info['geometry'] lacks {missing}; the env does not follow savla.envs.contract")
        cols = {k: np.asarray(geometry[k]) for k in REQUIRED_KEYS}
        if cols["eef_pos"].ndim == 1:  # one env, unbatched
            cols = {k: v[None] for k, v in cols.items()}
    else:
        if len(geometry) == 0:
            raise SavlaError("empty geometry list")
        missing = _missing(geometry[0])
        if missing:
            raise SavlaError(f"info['geometry'] lacks {missing}; the env does not follow savla.envs.contract")
        cols = {k: np.stack([np.asarray(g[k]) for g in geometry]) for k in REQUIRED_KEYS}
    batch = GeometryBatch(
        eef_pos=cols["eef_pos"].astype(np.float64).reshape(-1, 3),
        obj_pos=cols["obj_pos"].astype(np.float64).reshape(-1, 3),
        dest_pos=cols["dest_pos"].astype(np.float64).reshape(-1, 3),
        gripper_opening=cols["gripper_opening"].astype(np.float64).reshape(-1),
        success=cols["success"].astype(bool).reshape(-1),
    )
    sizes = {batch.eef_pos.shape[0], batch.obj_pos.shape[0], batch.dest_pos.shape[0],
             batch.gripper_opening.shape[0], batch.success.shape[0]}
    if sizes != {num_envs}:
        raise ValueError(f"geometry holds {sorted(sizes)} envs per key, expected {num_envs}")
    return batch
