"""One demonstration in memory, in savla's observation keys, and a recorder that builds it step by step."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from savla.envs.contract import ACTION_DIM, PROPRIO_DIM, VIEWS


@dataclass
class Episode:
    """A recorded episode: ``T`` observations and the actions taken from them.

    Step ``t`` holds the observation the policy saw, the action it took, the reward that action
    earned and whether the episode ended after it (LIBERO's convention: ``dones[-1]`` is true).
    """

    agentview: np.ndarray  # (T, H, W, 3) uint8 third-person camera
    wrist: np.ndarray  # (T, H, W, 3) uint8 eye-in-hand camera
    proprio: np.ndarray  # (T, 7) float32 eef pos, eef axis-angle, gripper opening
    actions: np.ndarray  # (T, 7) float32 in [-1, 1]
    rewards: np.ndarray  # (T,) float32
    dones: np.ndarray  # (T,) bool
    task: str
    instruction: str
    perturb: str | None = None  # "family:level" of the episode, None when unperturbed

    def __post_init__(self) -> None:
        self.agentview = np.asarray(self.agentview)
        self.wrist = np.asarray(self.wrist)
        self.proprio = np.asarray(self.proprio, dtype=np.float32)
        self.actions = np.asarray(self.actions, dtype=np.float32)
        self.rewards = np.asarray(self.rewards, dtype=np.float32)
        self.dones = np.asarray(self.dones, dtype=bool)
        self.validate()

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) of the camera images."""
        return int(self.agentview.shape[1]), int(self.agentview.shape[2])

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first array whose shape or dtype breaks the layout."""
        t = self.actions.shape[0] if self.actions.ndim == 2 else -1
        if t <= 0:
            raise ValueError(f"actions must be (T>0, {ACTION_DIM}), got {self.actions.shape}")
        expect = {
            "actions": (t, ACTION_DIM),
            "proprio": (t, PROPRIO_DIM),
            "rewards": (t,),
            "dones": (t,),
        }
        for name, shape in expect.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(f"{name} must have shape {shape}, got {got}")
        for view in VIEWS:
            img = getattr(self, view)
            if img.dtype != np.uint8 or img.ndim != 4 or img.shape[0] != t or img.shape[3] != 3:
                raise ValueError(f"{view} must be uint8 (T={t}, H, W, 3), got {img.dtype} {img.shape}")
        if self.agentview.shape[1:] != self.wrist.shape[1:]:
            raise ValueError(f"views differ in size: agentview {self.agentview.shape}, wrist {self.wrist.shape}")


class EpisodeRecorder:
    """Accumulates ``(obs, action, reward, done)`` per step; :meth:`finish` returns an :class:`Episode`."""

    def __init__(self) -> None:
        self._steps: dict[str, list[Any]] = {}
        self.clear()

    def clear(self) -> None:
        self._steps = {k: [] for k in (*VIEWS, "proprio", "actions", "rewards", "dones")}

    def __len__(self) -> int:
        return len(self._steps["actions"])

    def add(self, obs: dict[str, Any], action: np.ndarray, reward: float, done: bool) -> None:
        """Record one step: ``obs`` is the observation ``action`` was chosen from."""
        for view in VIEWS:
            self._steps[view].append(np.asarray(obs[view], dtype=np.uint8))
        self._steps["proprio"].append(np.asarray(obs["proprio"], dtype=np.float32))
        self._steps["actions"].append(np.asarray(action, dtype=np.float32))
        self._steps["rewards"].append(float(reward))
        self._steps["dones"].append(bool(done))

    def finish(self, task: str, instruction: str, perturb: str | None = None) -> Episode:
        """Stack the recorded steps (the last one is marked done) and clear the recorder."""
        if not self._steps["actions"]:
            raise ValueError("cannot finish an episode with no recorded steps")
        dones = np.asarray(self._steps["dones"], dtype=bool)
        dones[-1] = True
        ep = Episode(
            agentview=np.stack(self._steps["agentview"]),
            wrist=np.stack(self._steps["wrist"]),
            proprio=np.stack(self._steps["proprio"]),
            actions=np.stack(self._steps["actions"]),
            rewards=np.asarray(self._steps["rewards"], dtype=np.float32),
            dones=dones,
            task=task,
            instruction=instruction,
            perturb=perturb,
        )
        self.clear()
        return ep
