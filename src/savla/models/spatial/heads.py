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
from savla.models.spatial.geometry import rotation_from_6d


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


@dataclass
class SpatialPredictions:
    log_depth: torch.Tensor  # (B, V, H, W) natural log of metric depth
    points: torch.Tensor  # (B, V, H, W, 3) in view 0's camera frame, metres
    rel_rot: torch.Tensor  # (B, V, 3, 3) rotation of view v's camera in view 0's frame
    rel_trans: torch.Tensor  # (B, V, 3) position of view v's camera in view 0's frame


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
                "pose": nn.Sequential(nn.LayerNorm(d), nn.Linear(d, head_cfg.pose_hidden), nn.GELU(), nn.Linear(head_cfg.pose_hidden, 9)),
            }
        )

    def forward(self, images: torch.Tensor) -> SpatialPredictions:
        """images (B, V, 3, H, W) in [0, 1] -> depth, point map and relative pose of every view."""
        b, v, _, h, w = images.shape
        layers, hw = self.encoder.forward_layers(images)
        g = self.encoder.cfg.num_global_tokens
        hooked = [layers[i][:, :, g:].flatten(0, 1) for i in self.hook_ids]  # each (B*V, N, D)
        log_depth = self.heads["depth"](hooked, hw, (h, w)).view(b, v, h, w)
        points = self.heads["points"](hooked, hw, (h, w)).view(b, v, 3, h, w).permute(0, 1, 3, 4, 2)
        cam = self.encoder.norm(layers[-1][:, :, 0])  # (B, V, D) camera tokens
        pose = self.heads["pose"](cam)  # (B, V, 9): translation (3) + 6D rotation residual (6)
        identity6 = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0], device=images.device)
        rel_rot = rotation_from_6d(pose[..., 3:] + identity6)  # (B, V, 3, 3), starts near identity
        return SpatialPredictions(log_depth=log_depth, points=points, rel_rot=rel_rot, rel_trans=pose[..., :3])
