"""Rollout videos and the 8-keyframe strip of an episode (the method's qualitative figure)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import imageio.v2 as imageio
import numpy as np


def write_video(frames: Sequence[np.ndarray], path: str | Path, fps: int = 20) -> Path:
    """mp4 when the path says so (ffmpeg from imageio-ffmpeg), else gif."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not frames:
        raise ValueError("no frames to write")
    if path.suffix == ".mp4":
        imageio.mimwrite(path, list(frames), fps=fps, macro_block_size=1)
    else:
        imageio.mimwrite(path, list(frames), duration=1.0 / fps, loop=0)
    return path


def keyframe_strip(frames: Sequence[np.ndarray], path: str | Path, k: int = 8) -> Path:
    """``k`` frames evenly spaced from first to last, side by side with a 2-pixel white gap."""
    if not frames:
        raise ValueError("no frames for a keyframe strip")
    idx = np.linspace(0, len(frames) - 1, num=min(k, len(frames))).round().astype(int)
    h = frames[0].shape[0]
    gap = np.full((h, 2, 3), 255, dtype=np.uint8)
    parts: list[np.ndarray] = []
    for i in idx:
        parts += [np.asarray(frames[i], dtype=np.uint8), gap]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.imwrite(path, np.concatenate(parts[:-1], axis=1))
    return path
