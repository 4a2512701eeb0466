"""Normalisation statistics for actions and proprio, saved as JSON beside every checkpoint.

Train, eval and deployment must normalise identically, so the statistics travel with the weights
(``NormStats.save`` / ``NormStats.load``) instead of being recomputed from whatever data is at hand.
Three modes: ``mean_std`` (z-score), ``min_max`` and ``quantile`` (q01/q99 -> [-1, 1], robust to
the odd outlier action, as pi0-style policies use).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from savla.data.episode import Episode
from savla.envs.contract import ACTION_DIM, PROPRIO_DIM
from savla.errors import SavlaError
from savla.utils.atomic import atomic_write_text

NormMode = Literal["mean_std", "min_max", "quantile"]
_FIELDS = ("mean", "std", "min", "max", "q01", "q99")
_EPS = 1e-6  # a dimension whose spread is below this is constant: it normalises to 0
STATS_VERSION = 1


@dataclass
class ArrayStats:
    """Per-dimension statistics of one (N, D) array."""

    mean: np.ndarray  # (D,)
    std: np.ndarray  # (D,)
    min: np.ndarray  # (D,)
    max: np.ndarray  # (D,)
    q01: np.ndarray  # (D,) 1st percentile
    q99: np.ndarray  # (D,) 99th percentile

    def __post_init__(self) -> None:
        for name in _FIELDS:
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float64).reshape(-1))
        dims = {name: getattr(self, name).shape[0] for name in _FIELDS}
        if len(set(dims.values())) != 1:
            raise ValueError(f"statistics fields disagree in length: {dims}")

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    @classmethod
    def from_array(cls, x: np.ndarray) -> ArrayStats:
        x = np.asarray(x, dtype=np.float64)  # (N, D)
        if x.ndim != 2 or x.shape[0] == 0:
            raise ValueError(f"statistics need a non-empty (N, D) array, got shape {x.shape}")
        q01, q99 = np.quantile(x, [0.01, 0.99], axis=0)
        return cls(mean=x.mean(0), std=x.std(0), min=x.min(0), max=x.max(0), q01=q01, q99=q99)

    def _offset_scale(self, mode: NormMode) -> tuple[np.ndarray, np.ndarray]:
        """x_norm = (x - offset) / scale; constant dimensions get scale 1 so they map to 0."""
        if mode == "mean_std":
            offset, scale = self.mean, self.std
        elif mode == "min_max":
            offset, scale = (self.max + self.min) / 2, (self.max - self.min) / 2
        elif mode == "quantile":
            offset, scale = (self.q99 + self.q01) / 2, (self.q99 - self.q01) / 2
        else:
            raise SavlaError(f"normalisation mode must be mean_std, min_max or quantile, got '{mode}'")
        return offset, np.where(scale < _EPS, 1.0, scale)

    def _check(self, x: np.ndarray, what: str) -> None:
        if x.shape[-1] != self.dim:
            raise SavlaError(
                f"{what} has {x.shape[-1]} dims but the normalisation stats have {self.dim}; recompute the stats for this data"
            )

    def normalize(self, x: np.ndarray, mode: NormMode = "quantile", what: str = "array") -> np.ndarray:
        """``(..., D)`` raw -> normalised, same dtype as ``x`` for float inputs."""
        x = np.asarray(x)
        self._check(x, what)
        offset, scale = self._offset_scale(mode)
        return ((x - offset) / scale).astype(x.dtype if np.issubdtype(x.dtype, np.floating) else np.float32)

    def unnormalize(self, x: np.ndarray, mode: NormMode = "quantile", what: str = "array") -> np.ndarray:
        """Inverse of :meth:`normalize`."""
        x = np.asarray(x)
        self._check(x, what)
        offset, scale = self._offset_scale(mode)
        return (x * scale + offset).astype(x.dtype if np.issubdtype(x.dtype, np.floating) else np.float32)

    def to_dict(self) -> dict[str, list[float]]:
        return {name: getattr(self, name).tolist() for name in _FIELDS}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ArrayStats:
        return cls(**{name: data[name] for name in _FIELDS})


@dataclass
class NormStats:
    """Statistics of actions and proprio over a dataset."""

    action: ArrayStats
    proprio: ArrayStats
    num_samples: int

    def check_dims(self, action_dim: int = ACTION_DIM, proprio_dim: int = PROPRIO_DIM) -> None:
        """Fail with one line when these stats were computed for other dimensions."""
        if self.action.dim != action_dim or self.proprio.dim != proprio_dim:
            raise SavlaError(
                f"normalisation stats are for action dim {self.action.dim} / proprio dim {self.proprio.dim}, "
                f"but the policy uses {action_dim} / {proprio_dim}; recompute them from matching data"
            )

    def to_dict(self) -> dict[str, Any]:
        return {
            "version": STATS_VERSION,
            "num_samples": self.num_samples,
            "action": self.action.to_dict(),
            "proprio": self.proprio.to_dict(),
        }

    def save(self, path: str | Path) -> None:
        """Atomically write the statistics as JSON."""
        atomic_write_text(path, json.dumps(self.to_dict(), indent=1))

    @classmethod
    def load(cls, path: str | Path) -> NormStats:
        path = Path(path)
        if not path.is_file():
            raise SavlaError(f"normalisation stats file '{path}' does not exist")
        try:
            data = json.loads(path.read_text())
            return cls(
                action=ArrayStats.from_dict(data["action"]),
                proprio=ArrayStats.from_dict(data["proprio"]),
                num_samples=int(data["num_samples"]),
            )
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise SavlaError(f"normalisation stats file '{path}' is malformed ({type(exc).__name__}: {exc})") from None


def compute_stats(episodes: Iterable[Episode]) -> NormStats:
    """Statistics of every step's action and proprio over ``episodes``."""
    eps = list(episodes)
    if not eps:
        raise SavlaError("cannot compute normalisation stats from zero episodes")
    actions = np.concatenate([ep.actions for ep in eps])  # (N, 7)
    proprio = np.concatenate([ep.proprio for ep in eps])  # (N, 7)
    return stats_from_arrays(actions, proprio)


def stats_from_arrays(actions: np.ndarray, proprio: np.ndarray) -> NormStats:
    """Statistics of stacked steps: ``actions`` (N, A), ``proprio`` (N, P)."""
    return NormStats(action=ArrayStats.from_array(actions), proprio=ArrayStats.from_array(proprio), num_samples=len(actions))
