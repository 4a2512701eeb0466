"""A torch ``Dataset`` of (observation, action chunk) pairs for supervised fine-tuning.

Every timestep of every demo is one item; its target is the chunk of the next ``horizon`` actions
the flow-matching policy learns to predict. Near an episode's end the chunk is padded by repeating
the last action and ``action_is_pad`` marks the padded rows, so the loss can ignore them. Demo
files are small, so they are loaded into memory once and items are slices of contiguous arrays.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from savla.data.hdf5 import read_demos
from savla.data.stats import NormMode, NormStats, stats_from_arrays
from savla.envs.contract import VIEWS
from savla.errors import SavlaError

log = logging.getLogger(__name__)


class ChunkDataset(Dataset):
    """All timesteps of the demos in ``paths``; item ``i`` is one step and its action chunk.

    Item keys::

        agentview, wrist   uint8 (3, H, W)
        proprio            float32 (7,)
        actions            float32 (horizon, 7)   actions t .. t+horizon-1, last action repeated
        action_is_pad      bool (horizon,)        True where the row is padding
        instruction, task  str
        episode, step      int                    index of the demo in this dataset, step within it

    ``stats`` (optional) normalises ``proprio`` and ``actions`` with ``norm_mode``; without it
    they are returned raw, and :meth:`compute_stats` gives the statistics of the loaded data.
    """

    def __init__(
        self,
        paths: str | Path | Sequence[str | Path],
        horizon: int = 8,
        *,
        image_size: int | tuple[int, int] | None = None,
        tasks: Sequence[str] | None = None,
        stats: NormStats | None = None,
        norm_mode: NormMode = "quantile",
        flip_images: bool | None = None,
    ) -> None:
        if horizon < 1:
            raise SavlaError(f"action chunk horizon must be >= 1, got {horizon}")
        paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
        if not paths:
            raise SavlaError("ChunkDataset needs at least one demo file")
        self.horizon = horizon
        self.stats = stats
        self.norm_mode = norm_mode
        episodes = []
        for path in paths:
            eps = read_demos(path, tasks=list(tasks) if tasks is not None else None, flip_images=flip_images)
            if eps:
                self._check_image_size(path, eps[0].image_size, image_size)
            episodes.extend(eps)
        if not episodes:
            where = f" for tasks {list(tasks)}" if tasks is not None else ""
            raise SavlaError(f"no demos found{where} in {', '.join(map(str, paths))}")
        sizes = {ep.image_size for ep in episodes}
        if len(sizes) > 1:
            raise SavlaError(f"demo files mix image sizes {sorted(sizes)}; collect them with one --image-size")
        self.image_hw: tuple[int, int] = sizes.pop()

        lengths = np.array([len(ep) for ep in episodes], dtype=np.int64)
        self._starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])  # (E,) first global step of each demo
        self._lengths = lengths  # (E,)
        self._images = {v: np.concatenate([getattr(ep, v) for ep in episodes]) for v in VIEWS}  # (N, H, W, 3)
        self._proprio = np.concatenate([ep.proprio for ep in episodes])  # (N, 7)
        self._actions = np.concatenate([ep.actions for ep in episodes])  # (N, 7)
        self._episode_of = np.repeat(np.arange(len(episodes)), lengths)  # (N,)
        self.instructions = [ep.instruction for ep in episodes]
        self.tasks = [ep.task for ep in episodes]
        if stats is not None:
            stats.check_dims(self._actions.shape[1], self._proprio.shape[1])
        log.info("loaded %d demos, %d steps, images %s", len(episodes), len(self), self.image_hw)

    @staticmethod
    def _check_image_size(path: str | Path, got: tuple[int, int], want: int | tuple[int, int] | None) -> None:
        if want is None:
            return
        want_hw = (want, want) if isinstance(want, int) else tuple(want)
        if got != want_hw:
            raise SavlaError(
                f"demo file '{path}' has {got[0]}x{got[1]} images but {want_hw[0]}x{want_hw[1]} are expected; "
                "collect demos with the matching --image-size"
            )

    @property
    def num_episodes(self) -> int:
        return int(self._lengths.shape[0])

    def __len__(self) -> int:
        return int(self._actions.shape[0])

    def compute_stats(self) -> NormStats:
        """Normalisation statistics of every loaded step (raw actions and proprio)."""
        return stats_from_arrays(self._actions, self._proprio)

    def chunk_indices(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Global step indices of item ``index``'s action chunk (H,) and its pad mask (H,)."""
        ep = int(self._episode_of[index])
        start, length = int(self._starts[ep]), int(self._lengths[ep])
        t = index - start
        steps = t + np.arange(self.horizon)  # (H,)
        pad = steps >= length  # (H,)
        return start + np.minimum(steps, length - 1), pad

    def batch_without_images(self, indices: Sequence[int] | np.ndarray) -> dict[str, Any]:
        """``collate([self[i] for i in indices])`` less the camera images, in one vectorised gather:
        what training on cached image features needs, without building B image tensors per step."""
        idx = np.asarray(indices, dtype=np.int64)  # (B,)
        if idx.size == 0:
            raise ValueError("cannot collate an empty batch")
        if idx.min() < 0 or idx.max() >= len(self):
            raise IndexError(f"indices out of range for {len(self)} steps")
        ep = self._episode_of[idx]  # (B,)
        start, length = self._starts[ep], self._lengths[ep]  # (B,), (B,)
        steps = (idx - start)[:, None] + np.arange(self.horizon)  # (B, H)
        pad = steps >= length[:, None]  # (B, H)
        proprio = self._proprio[idx]  # (B, 7)
        actions = self._actions[start[:, None] + np.minimum(steps, length[:, None] - 1)]  # (B, H, 7)
        if self.stats is not None:
            proprio = self.stats.proprio.normalize(proprio, self.norm_mode, "proprio")
            actions = self.stats.action.normalize(actions, self.norm_mode, "actions")
        return {
            "proprio": torch.from_numpy(np.array(proprio, dtype=np.float32)),
            "actions": torch.from_numpy(np.array(actions, dtype=np.float32)),
            "action_is_pad": torch.from_numpy(pad),
            "instruction": [self.instructions[e] for e in ep],
            "task": [self.tasks[e] for e in ep],
            "episode": torch.from_numpy(ep.astype(np.int64)),
            "step": torch.from_numpy(idx - start),
        }

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} steps")
        rows, pad = self.chunk_indices(index)
        ep = int(self._episode_of[index])
        proprio = self._proprio[index]  # (7,)
        actions = self._actions[rows]  # (H, 7)
        if self.stats is not None:
            proprio = self.stats.proprio.normalize(proprio, self.norm_mode, "proprio")
            actions = self.stats.action.normalize(actions, self.norm_mode, "actions")
        item: dict[str, Any] = {
            v: torch.from_numpy(self._images[v][index]).permute(2, 0, 1).contiguous() for v in VIEWS  # (3, H, W)
        }
        item.update(
            proprio=torch.from_numpy(np.array(proprio, dtype=np.float32)),
            actions=torch.from_numpy(np.array(actions, dtype=np.float32)),
            action_is_pad=torch.from_numpy(pad),
            instruction=self.instructions[ep],
            task=self.tasks[ep],
            episode=ep,
            step=int(index - self._starts[ep]),
        )
        return item


def collate(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack tensors along a new batch axis; strings stay lists, ints become a LongTensor."""
    if not items:
        raise ValueError("cannot collate an empty batch")
    batch: dict[str, Any] = {}
    for key, first in items[0].items():
        values = [it[key] for it in items]
        if isinstance(first, torch.Tensor):
            batch[key] = torch.stack(values)  # (B, ...)
        elif isinstance(first, str):
            batch[key] = values
        elif isinstance(first, (int, np.integer)):
            batch[key] = torch.tensor(values, dtype=torch.long)  # (B,)
        else:
            batch[key] = values
    return batch
