"""The spatial encoder: a small VGGT with alternating frame-wise and global attention.

Every view is cut into patches and prefixed with its own camera token and register tokens. Frame
blocks attend within one view; global blocks attend over the tokens of all views of a sample, which
is the only place information crosses views. The first view has its own camera/register tokens (as
in VGGT), so the network knows which view defines the reference frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from savla.models.spatial.config import SpatialEncoderConfig

# Per-channel statistics of ImageNet: a standard input normalisation for natural RGB images.
_RGB_MEAN = (0.485, 0.456, 0.406)
_RGB_STD = (0.229, 0.224, 0.225)


@dataclass
class SpatialTokens:
    """What the encoder gives the policy: per-patch and per-view tokens."""

    grid: torch.Tensor  # (B, V, N, D) one token per patch, N = gh * gw
    glob: torch.Tensor  # (B, V, G, D) camera + register tokens
    grid_hw: tuple[int, int]  # (gh, gw)


class Block(nn.Module):
    """Pre-norm transformer block; attends over whatever token axis it is given."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, d = x.shape
        qkv = self.qkv(self.norm1(x)).view(b, t, 3, self.heads, d // self.heads)  # (b, t, 3, h, hs)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # each (b, h, t, hs)
        a = F.scaled_dot_product_attention(q, k, v)  # (b, h, t, hs)
        x = x + self.proj(a.transpose(1, 2).reshape(b, t, d))
        return x + self.mlp(self.norm2(x))


class SpatialEncoder(nn.Module):
    """Images of V views -> :class:`SpatialTokens`; ``forward_layers`` also exposes the
    intermediate outputs of the global blocks for the dense pretraining heads."""

    def __init__(self, cfg: SpatialEncoderConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.out_dim = cfg.dim
        d, g = cfg.dim, cfg.num_global_tokens
        self.patch_embed = nn.Conv2d(3, d, kernel_size=cfg.patch, stride=cfg.patch)
        self.pos_embed = nn.Parameter(torch.randn(1, d, cfg.grid_size, cfg.grid_size) * 0.02)
        # index 0: tokens of the reference (first) view, index 1: tokens of every other view
        self.special_tokens = nn.Parameter(torch.randn(2, g, d) * 0.02)
        self.frame_blocks = nn.ModuleList(Block(d, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth))
        self.global_blocks = nn.ModuleList(Block(d, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(d)
        self.register_buffer("rgb_mean", torch.tensor(_RGB_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("rgb_std", torch.tensor(_RGB_STD).view(1, 3, 1, 1), persistent=False)
        self.apply(self._init_weights)

    @staticmethod
    def _init_weights(m: nn.Module) -> None:
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=0.02)
            nn.init.zeros_(m.bias)

    def _check(self, images: torch.Tensor) -> tuple[int, int, int, int]:
        if images.dim() != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be (B, V, 3, H, W), got {tuple(images.shape)}")
        b, v, _, h, w = images.shape
        if not 1 <= v <= self.cfg.max_views:
            raise ValueError(f"number of views must be in 1..{self.cfg.max_views}, got {v}")
        if h % self.cfg.patch or w % self.cfg.patch:
            raise ValueError(f"image size {h}x{w} must be divisible by patch {self.cfg.patch}")
        return b, v, h // self.cfg.patch, w // self.cfg.patch

    def _embed(self, images: torch.Tensor, gh: int, gw: int) -> torch.Tensor:
        b, v = images.shape[:2]
        x = images.flatten(0, 1).float()  # (B*V, 3, H, W)
        x = (x - self.rgb_mean) / self.rgb_std
        x = self.patch_embed(x)  # (B*V, D, gh, gw)
        pos = self.pos_embed
        if pos.shape[-2:] != (gh, gw):
            pos = F.interpolate(pos, size=(gh, gw), mode="bicubic", align_corners=False)
        x = (x + pos).flatten(2).transpose(1, 2)  # (B*V, N, D)
        role = torch.ones(v, dtype=torch.long, device=images.device)
        role[0] = 0
        special = self.special_tokens[role]  # (V, G, D)
        special = special.unsqueeze(0).expand(b, -1, -1, -1).flatten(0, 1)  # (B*V, G, D)
        return torch.cat([special, x], dim=1)  # (B*V, T, D), T = G + N

    def forward_layers(self, images: torch.Tensor, *, cross_view: bool = True) -> tuple[list[torch.Tensor], tuple[int, int]]:
        """Tokens after every (frame, global) pair, each (B, V, T, D) with the G global tokens first.

        ``cross_view=False`` skips the global blocks (views then never see each other); it exists
        to test that views interact only there.
        """
        b, v, gh, gw = self._check(images)
        x = self._embed(images, gh, gw)  # (B*V, T, D)
        t = x.shape[1]
        outs = []
        for frame_blk, global_blk in zip(self.frame_blocks, self.global_blocks):
            x = frame_blk(x)  # attention within each view: (B*V, T, D)
            if cross_view:
                x = global_blk(x.reshape(b, v * t, -1)).reshape(b * v, t, -1)  # attention over all views
            outs.append(x.view(b, v, t, -1))
        return outs, (gh, gw)

    def forward(self, images: torch.Tensor, *, cross_view: bool = True) -> SpatialTokens:
        """``images`` (B, V, 3, H, W) float in [0, 1] -> grid (B, V, N, D) and glob (B, V, G, D) tokens."""
        layers, hw = self.forward_layers(images, cross_view=cross_view)
        x = self.norm(layers[-1])  # (B, V, T, D)
        g = self.cfg.num_global_tokens
        return SpatialTokens(grid=x[:, :, g:], glob=x[:, :, :g], grid_hw=hw)
