"""LIBERO envs in a worker process batch observations and geometry like the tabletop vector env."""

from __future__ import annotations

import numpy as np
from libero_required import require_libero

require_libero(plus=False)

from savla.envs import contract  # noqa: E402
from savla.envs.libero import list_libero_tasks, make_libero_vector_env  # noqa: E402

SUITE = "libero_spatial"


def test_async_worker_steps_and_batches_geometry() -> None:
    task = list_libero_tasks(SUITE)[2]
    envs = make_libero_vector_env([task], suite=SUITE, image_size=32)
    try:
        obs, info = envs.reset(seed=0, options={"sample": 3})
        assert obs["agentview"].shape == (1, 32, 32, 3) and obs["proprio"].shape == (1, contract.PROPRIO_DIM)
        assert tuple(obs["instruction"]) == ("pick up the black bowl from table center and place it on the plate",)
        assert info["geometry"]["obj_pos"].shape == (1, 3) and info["sample"][0] == 3
        obs, reward, terminated, truncated, info = envs.step(np.zeros((1, contract.ACTION_DIM), dtype=np.float32))
        assert reward.shape == (1,) and not terminated[0] and not truncated[0]
        assert set(info["geometry"]) >= set(contract.GEOMETRY_KEYS)
    finally:
        envs.close()
