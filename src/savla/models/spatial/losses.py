"""Pretraining losses: log-depth L1 (scale-aware), point-map L1, relative-pose loss."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from savla.models.spatial.geometry import rotation_angle
from savla.models.spatial.heads import SpatialPredictions


@dataclass
class SpatialTargets:
    """Ground truth from the simulator for one batch (see ``savla.train.spatial``)."""

    depth: torch.Tensor  # (B, V, H, W) metric depth, metres
    valid: torch.Tensor  # (B, V, H, W) bool, pixels with a usable depth
    points: torch.Tensor  # (B, V, H, W, 3) in view 0's camera frame
    rel_rot: torch.Tensor  # (B, V, 3, 3) camera v in camera 0's frame
    rel_trans: torch.Tensor  # (B, V, 3)
    cam_rot: torch.Tensor  # (B, V, 3, 3) camera-to-world rotation
    cam_trans: torch.Tensor  # (B, V, 3) camera position in the world frame


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)


def spatial_losses(
    pred: SpatialPredictions, tgt: SpatialTargets, *, w_points: float = 1.0, w_pose: float = 1.0, w_world: float = 1.0
) -> tuple[torch.Tensor, dict[str, float]]:
    """Total loss and its parts (floats, for logging).

    Depth is supervised in log space, which is scale-aware (metric) yet weighs a near wrist view
    and a far agent view alike; points are in metres; pose is translation L1 plus the L1 distance
    between rotation matrices (smooth at zero error, unlike the geodesic angle, which is logged).
    A ``world`` pose head also gets the same loss on each camera's world pose (weight ``w_world``).
    """
    log_gt = torch.log(tgt.depth.clamp_min(1e-3))  # (B, V, H, W)
    l_depth = _masked_mean((pred.log_depth - log_gt).abs(), tgt.valid)
    l_points = _masked_mean((pred.points - tgt.points).abs().sum(-1), tgt.valid)
    l_trans = (pred.rel_trans - tgt.rel_trans).abs().sum(-1).mean()
    l_rot = (pred.rel_rot - tgt.rel_rot).abs().sum((-1, -2)).mean()
    total = l_depth + w_points * l_points + w_pose * (l_trans + l_rot)
    named = {"loss_depth": l_depth, "loss_points": l_points, "loss_trans": l_trans, "loss_rot": l_rot}
    if pred.cam_rot is not None and pred.cam_trans is not None:
        l_world = (pred.cam_trans - tgt.cam_trans).abs().sum(-1).mean() + (pred.cam_rot - tgt.cam_rot).abs().sum((-1, -2)).mean()
        total = total + w_world * l_world
        named["loss_world"] = l_world
    with torch.no_grad():
        depth = torch.exp(pred.log_depth)
        abs_rel = _masked_mean((depth - tgt.depth).abs() / tgt.depth.clamp_min(1e-3), tgt.valid)
        rot_deg = torch.rad2deg(rotation_angle(pred.rel_rot[:, 1:], tgt.rel_rot[:, 1:])).mean()  # views 2.. (view 1 is the frame)
    parts = {k: v.item() for k, v in {"loss": total, **named}.items()}
    parts.update(abs_rel=abs_rel.item(), rot_err_deg=rot_deg.item())
    return total, parts
