"""Configuration of the spatial encoder and of its pretraining heads.

Saved as ``config.json`` beside the weights, so a checkpoint rebuilds the exact architecture.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from savla.config import check_choices


@dataclass
class SpatialEncoderConfig:
    """A small VGGT: patch embedding + alternating frame-wise / global attention over V views."""

    image_size: int = 64
    """Side of the (square) training images; other sizes divisible by ``patch`` work by
    interpolating the learned positional embedding."""
    patch: int = 8
    """Patch side in pixels: 64x64 -> 8x8 grid, 128x128 -> 16x16 grid."""
    dim: int = 128
    """Token width D (``out_dim``)."""
    depth: int = 4
    """Number of (frame block, global block) pairs, i.e. 2 * depth transformer blocks."""
    heads: int = 4
    """Attention heads per block; must divide ``dim``."""
    mlp_ratio: float = 4.0
    """Hidden width of each block's MLP as a multiple of ``dim``."""
    num_registers: int = 4
    """Register tokens per view (beside the one camera token)."""
    max_views: int = 3
    """Largest number of views accepted in one sample."""

    def __post_init__(self) -> None:
        if self.image_size <= 0 or self.patch <= 0 or self.image_size % self.patch:
            raise ValueError(f"image_size ({self.image_size}) must be a positive multiple of patch ({self.patch})")
        if self.dim <= 0 or self.heads <= 0 or self.dim % self.heads:
            raise ValueError(f"dim ({self.dim}) must be a positive multiple of heads ({self.heads})")
        if (self.dim // self.heads) % 2:
            raise ValueError("dim / heads must be even")
        if self.depth < 1:
            raise ValueError("depth must be >= 1")
        if self.mlp_ratio <= 0:
            raise ValueError("mlp_ratio must be > 0")
        if self.num_registers < 0:
            raise ValueError("num_registers must be >= 0")
        if not 1 <= self.max_views <= 8:
            raise ValueError("max_views must be in 1..8")

    @property
    def grid_size(self) -> int:
        """Patches per side at ``image_size``."""
        return self.image_size // self.patch

    @property
    def num_global_tokens(self) -> int:
        """G: the camera token plus the registers."""
        return 1 + self.num_registers


@dataclass
class SpatialHeadsConfig:
    """Pretraining heads: dense depth, point map in view 1's camera frame, relative camera pose."""

    head_dim: int = 64
    """Channels of the DPT-lite feature pyramid at the patch grid resolution (halved per 2x upsample)."""
    hook_blocks: int = 4
    """How many global-block outputs (evenly spaced, last included) the dense heads read."""
    pose_hidden: int = 128
    """Hidden width of the pose MLP."""
    pose_head: Literal["token", "world"] = "token"
    """``token``: an MLP on each view's camera token predicts its pose in view 1's frame directly
    (VGGT's layout; it learns rotation very slowly at this scale, see docs/results/spatial_encoder.md).
    ``world``: an MLP on each view's camera token *and* its patch grid (reduced to ``pose_grid_dim``
    channels, so where things are in the image is kept) predicts that camera's pose in the
    simulator's world (table) frame; the relative pose is composed from the two, so it is a
    function of two single-view problems. Checkpoints written before this field read as ``token``."""
    pose_grid_dim: int = 8
    """Channels per patch token fed to the ``world`` pose head."""

    def __post_init__(self) -> None:
        if self.head_dim < 8 or self.head_dim % 4:
            raise ValueError("head_dim must be a multiple of 4 and >= 8")
        if self.hook_blocks < 1:
            raise ValueError("hook_blocks must be >= 1")
        if self.pose_hidden < 1 or self.pose_grid_dim < 1:
            raise ValueError("pose_hidden and pose_grid_dim must be >= 1")
        check_choices(self)
