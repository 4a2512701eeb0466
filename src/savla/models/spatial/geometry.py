"""Camera geometry used for pretraining targets and losses (pure torch, batched).

Conventions follow ``savla.envs.contract``: ``T`` is camera-to-world (4x4), OpenCV camera axes
(x right, y down, z forward), ``K`` the 3x3 pinhole intrinsics, depth along the optical axis.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def rotation_from_6d(x: torch.Tensor) -> torch.Tensor:
    """Continuous 6D rotation (two columns, Gram-Schmidt) -> rotation matrix. (..., 6) -> (..., 3, 3)."""
    a1, a2 = x[..., :3], x[..., 3:]
    b1 = F.normalize(a1, dim=-1)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)  # columns b1, b2, b3


def rotation_to_6d(r: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`rotation_from_6d` on proper rotations. (..., 3, 3) -> (..., 6)."""
    return torch.cat([r[..., :, 0], r[..., :, 1]], dim=-1)


def relative_pose(t_ref: torch.Tensor, t_other: torch.Tensor) -> torch.Tensor:
    """Pose of camera ``other`` in the frame of camera ``ref``: inv(T_ref) @ T_other. (..., 4, 4)."""
    return torch.linalg.inv(t_ref) @ t_other


def compose_relative(cam_rot: torch.Tensor, cam_trans: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera-to-world poses of V views -> each view's pose in view 0's frame, the same
    ``inv(T_0) @ T_v`` as :func:`relative_pose`, from rotation and translation parts.
    cam_rot (B, V, 3, 3), cam_trans (B, V, 3) -> rotation (B, V, 3, 3), translation (B, V, 3)."""
    r0_inv = cam_rot[:, :1].transpose(-1, -2)  # (B, 1, 3, 3)
    rel_rot = r0_inv @ cam_rot  # (B, V, 3, 3)
    rel_trans = (r0_inv @ (cam_trans - cam_trans[:, :1]).unsqueeze(-1)).squeeze(-1)  # (B, V, 3)
    return rel_rot, rel_trans


def unproject(depth: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """Per-pixel 3D points in the camera frame. depth (..., H, W), K (..., 3, 3) -> (..., H, W, 3)."""
    h, w = depth.shape[-2:]
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=depth.dtype, device=depth.device) + 0.5,
        torch.arange(w, dtype=depth.dtype, device=depth.device) + 0.5,
        indexing="ij",
    )  # pixel centres, (H, W)
    fx, fy = k[..., 0, 0, None, None], k[..., 1, 1, None, None]  # (..., 1, 1)
    cx, cy = k[..., 0, 2, None, None], k[..., 1, 2, None, None]
    x = (xs - cx) / fx * depth
    y = (ys - cy) / fy * depth
    return torch.stack([x, y, depth], dim=-1)  # (..., H, W, 3)


def transform_points(t: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Apply a rigid 4x4 transform to points. t (..., 4, 4), p (..., H, W, 3) -> (..., H, W, 3)."""
    r, tr = t[..., None, None, :3, :3], t[..., None, None, :3, 3]  # (..., 1, 1, 3, 3), (..., 1, 1, 3)
    return (r @ p.unsqueeze(-1)).squeeze(-1) + tr


def pointmap_in_first_view(depth: torch.Tensor, k: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Point map of every view in view 0's camera frame. depth (B, V, H, W), K (B, V, 3, 3),
    T (B, V, 4, 4) camera-to-world -> (B, V, H, W, 3)."""
    rel = relative_pose(t[:, :1], t)  # (B, V, 4, 4) view v -> view 0
    return transform_points(rel, unproject(depth, k))


def rotation_angle(r_pred: torch.Tensor, r_true: torch.Tensor) -> torch.Tensor:
    """Geodesic angle (radians) between rotations. (..., 3, 3) -> (...)."""
    m = r_pred.transpose(-1, -2) @ r_true
    cos = ((m.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0 + 1e-6, 1.0 - 1e-6)
    return torch.acos(cos)
