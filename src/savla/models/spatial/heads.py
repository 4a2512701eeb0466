"""Pretraining heads on top of the spatial encoder (VGGT's depth, point-map and camera heads, small).

Only pretraining uses them; the policy reads the encoder's tokens. They are saved in the same
``model.safetensors`` under the ``heads.`` prefix, so the encoder loads alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from savla.models.spatial.config import SpatialEncoderConfig, SpatialHeadsConfig
from savla.models.spatial.encoder import SpatialEncoder
from savla.models.spatial.geometry import compose_relative, rotation_from_6d

_IDENTITY_6D = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)


def _conv_block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1), nn.GELU(), nn.Conv2d(c_out, c_out, 3, padding=1), nn.GELU())


class DPTLiteHead(nn.Module):
    """Dense prediction from patch tokens of several blocks: project each hooked layer to a
    feature map, fuse them, then upsample 2x per stage to half resolution and bilinearly to full."""

    def __init__(self, dim: int, patch: int, hooks: int, channels: int, out_channels: int) -> None:
        super().__init__()
        self.patch = patch
        self.proj = nn.ModuleList(nn.Conv2d(dim, channels, 1) for _ in range(hooks))
        self.fuse = _conv_block(channels, channels)
        stages, c = [], channels
        up = patch
        while up > 2:  # upsample the grid to half the image resolution
            stages.append(_conv_block(c, max(c // 2, 16)))
            c, up = max(c // 2, 16), up // 2
        self.stages = nn.ModuleList(stages)
        self.out = nn.Conv2d(c, out_channels, 3, padding=1)

    def forward(self, layers: list[torch.Tensor], hw: tuple[int, int], image_hw: tuple[int, int]) -> torch.Tensor:
        """layers: each (B*V, N, D) patch tokens -> (B*V, out_channels, H, W)."""
        gh, gw = hw
        x = 0
        for proj, tok in zip(self.proj, layers):
            fmap = tok.transpose(1, 2).reshape(tok.shape[0], -1, gh, gw)  # (B*V, D, gh, gw)
            x = x + proj(fmap)  # (B*V, C, gh, gw)
        x = self.fuse(x)
        for stage in self.stages:
            x = stage(F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False))
        x = self.out(x)  # (B*V, out, H/2, W/2) when patch is a power of two
        return F.interpolate(x, size=image_hw, mode="bilinear", align_corners=False)


class WorldPoseHead(nn.Module):
    """Camera-to-world pose of each view from its camera token and its patch grid.

    The grid is kept as a flat vector of reduced tokens, so the head sees *where* the table and the
    robot are in the image (what tells a camera left of the table from one on the right), which a
    single pooled token gives it only after the attention has learned to carry it there. The first
    view and the others get their own MLP (an agent camera and a wrist camera see different things).
    """

    def __init__(self, dim: int, num_patches: int, grid_dim: int, hidden: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.reduce = nn.Linear(dim, grid_dim)
        width = dim + num_patches * grid_dim

        def mlp() -> nn.Sequential:
            return nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, 9))

        self.mlps = nn.ModuleList([mlp(), mlp()])  # reference view, other views

    def forward(self, tokens: torch.Tensor, num_global: int) -> torch.Tensor:
        """tokens (B, V, T, D) of the last block -> (B, V, 9): world translation (3) + 6D rotation residual (6)."""
        x = self.norm(tokens)
        feats = torch.cat([x[:, :, 0], self.reduce(x[:, :, num_global:]).flatten(2)], dim=-1)  # (B, V, D + N*grid_dim)
        return torch.stack([self.mlps[min(j, 1)](feats[:, j]) for j in range(x.shape[1])], dim=1)


@dataclass
class SpatialPredictions:
    log_depth: torch.Tensor  # (B, V, H, W) natural log of metric depth
    points: torch.Tensor  # (B, V, H, W, 3) in view 0's camera frame, metres
    rel_rot: torch.Tensor  # (B, V, 3, 3) rotation of view v's camera in view 0's frame
    rel_trans: torch.Tensor  # (B, V, 3) position of view v's camera in view 0's frame
    cam_rot: torch.Tensor | None = None  # (B, V, 3, 3) camera-to-world rotation (``world`` pose head only)
    cam_trans: torch.Tensor | None = None  # (B, V, 3) camera position in the world frame (``world`` only)


class SpatialPretrainModel(nn.Module):
    """Encoder + depth, point-map and relative-pose heads (the pretraining model)."""

    def __init__(self, enc_cfg: SpatialEncoderConfig, head_cfg: SpatialHeadsConfig) -> None:
        super().__init__()
        self.encoder = SpatialEncoder(enc_cfg)
        self.head_cfg = head_cfg
        hooks = min(head_cfg.hook_blocks, enc_cfg.depth)
        # evenly spaced global-block outputs, the last one always included
        self.hook_ids = sorted({enc_cfg.depth - 1 - round(i * enc_cfg.depth / hooks) for i in range(hooks)})
        d = enc_cfg.dim
        self.heads = nn.ModuleDict(
            {
                "depth": DPTLiteHead(d, enc_cfg.patch, len(self.hook_ids), head_cfg.head_dim, 1),
                "points": DPTLiteHead(d, enc_cfg.patch, len(self.hook_ids), head_cfg.head_dim, 3),
                "pose": self._pose_head(enc_cfg, head_cfg),
            }
        )

    @staticmethod
    def _pose_head(enc_cfg: SpatialEncoderConfig, head_cfg: SpatialHeadsConfig) -> nn.Module:
        if head_cfg.pose_head == "world":
            return WorldPoseHead(enc_cfg.dim, enc_cfg.grid_size**2, head_cfg.pose_grid_dim, head_cfg.pose_hidden)
        d = enc_cfg.dim
        return nn.Sequential(nn.LayerNorm(d), nn.Linear(d, head_cfg.pose_hidden), nn.GELU(), nn.Linear(head_cfg.pose_hidden, 9))

    def forward(self, images: torch.Tensor) -> SpatialPredictions:
        """images (B, V, 3, H, W) in [0, 1] -> depth, point map and relative pose of every view."""
        b, v, _, h, w = images.shape
        layers, hw = self.encoder.forward_layers(images)
        g = self.encoder.cfg.num_global_tokens
        hooked = [layers[i][:, :, g:].flatten(0, 1) for i in self.hook_ids]  # each (B*V, N, D)
        log_depth = self.heads["depth"](hooked, hw, (h, w)).view(b, v, h, w)
        points = self.heads["points"](hooked, hw, (h, w)).view(b, v, 3, h, w).permute(0, 1, 3, 4, 2)
        identity6 = torch.tensor(_IDENTITY_6D, device=images.device)
        if self.head_cfg.pose_head == "world":
            pose = self.heads["pose"](layers[-1], g)  # (B, V, 9) camera-to-world
            cam_rot = rotation_from_6d(pose[..., 3:] + identity6)  # (B, V, 3, 3)
            cam_trans = pose[..., :3]  # (B, V, 3)
            rel_rot, rel_trans = compose_relative(cam_rot, cam_trans)
            return SpatialPredictions(log_depth, points, rel_rot, rel_trans, cam_rot=cam_rot, cam_trans=cam_trans)
        cam = self.encoder.norm(layers[-1][:, :, 0])  # (B, V, D) camera tokens
        pose = self.heads["pose"](cam)  # (B, V, 9): translation (3) + 6D rotation residual (6)
        rel_rot = rotation_from_6d(pose[..., 3:] + identity6)  # (B, V, 3, 3), starts near identity
        return SpatialPredictions(log_depth=log_depth, points=points, rel_rot=rel_rot, rel_trans=pose[..., :3])
