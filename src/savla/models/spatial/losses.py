"""Pretraining losses: log-depth L1 (scale-aware), point-map L1, relative-pose loss."""

from __future__ import annotations

import dataclasses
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

    def rows(self, rows: slice) -> SpatialTargets:
        """The targets of the samples ``rows`` (a shard of a split training step)."""
        return SpatialTargets(**{f.name: getattr(self, f.name)[rows] for f in dataclasses.fields(self)})


@dataclass(frozen=True)
class LossNorm:
    """What the losses of a whole batch divide by, so that a shard of it can give its part of them
    (``spatial_losses(..., norm=loss_norm(whole))`` summed over the shards is the whole batch's)."""

    valid: float  # valid pixels of the batch: depth, point map and AbsRel are means over them
    samples: int  # scenes of the batch: the pose terms are means over them


def loss_norm(tgt: SpatialTargets) -> LossNorm:
    return LossNorm(valid=max(1.0, float(tgt.valid.sum())), samples=int(tgt.depth.shape[0]))


def _masked_mean(x: torch.Tensor, mask: torch.Tensor, count: float | None = None) -> torch.Tensor:
    m = mask.to(x.dtype)
    return (x * m).sum() / (m.sum().clamp_min(1.0) if count is None else count)


def _sample_mean(x: torch.Tensor, samples: int | None) -> torch.Tensor:
    """Mean over a (B, ...) tensor, or its sum divided by ``samples`` x the per-sample count."""
    return x.mean() if samples is None else x.sum() / (samples * (x.numel() // max(1, x.shape[0])))


def spatial_losses(
    pred: SpatialPredictions, tgt: SpatialTargets, *, w_points: float = 1.0, w_pose: float = 1.0, w_world: float = 1.0,
    norm: LossNorm | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Total loss and its parts (floats, for logging).

    Depth is supervised in log space, which is scale-aware (metric) yet weighs a near wrist view
    and a far agent view alike; points are in metres; pose is translation L1 plus the L1 distance
    between rotation matrices (smooth at zero error, unlike the geodesic angle, which is logged).
    A ``world`` pose head also gets the same loss on each camera's world pose (weight ``w_world``).
    ``norm``: the whole batch's divisors when ``tgt`` is a shard of it (loss and parts are then
    that shard's share; None: ``tgt`` is the whole batch).
    """
    valid = None if norm is None else norm.valid
    samples = None if norm is None else norm.samples
    log_gt = torch.log(tgt.depth.clamp_min(1e-3))  # (B, V, H, W)
    l_depth = _masked_mean((pred.log_depth - log_gt).abs(), tgt.valid, valid)
    l_points = _masked_mean((pred.points - tgt.points).abs().sum(-1), tgt.valid, valid)
    l_trans = _sample_mean((pred.rel_trans - tgt.rel_trans).abs().sum(-1), samples)
    l_rot = _sample_mean((pred.rel_rot - tgt.rel_rot).abs().sum((-1, -2)), samples)
    total = l_depth + w_points * l_points + w_pose * (l_trans + l_rot)
    named = {"loss_depth": l_depth, "loss_points": l_points, "loss_trans": l_trans, "loss_rot": l_rot}
    if pred.cam_rot is not None and pred.cam_trans is not None:
        l_world = (_sample_mean((pred.cam_trans - tgt.cam_trans).abs().sum(-1), samples)
                   + _sample_mean((pred.cam_rot - tgt.cam_rot).abs().sum((-1, -2)), samples))
        total = total + w_world * l_world
        named["loss_world"] = l_world
    with torch.no_grad():
        depth = torch.exp(pred.log_depth)
        abs_rel = _masked_mean((depth - tgt.depth).abs() / tgt.depth.clamp_min(1e-3), tgt.valid, valid)
        rot_deg = _sample_mean(torch.rad2deg(rotation_angle(pred.rel_rot[:, 1:], tgt.rel_rot[:, 1:])), samples)  # views 2.. (view 1 is the frame)
    parts = {k: v.item() for k, v in {"loss": total, **named}.items()}
    parts.update(abs_rel=abs_rel.item(), rot_err_deg=rot_deg.item())
    return total, parts
