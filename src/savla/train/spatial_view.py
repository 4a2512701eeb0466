"""What the pretrained spatial encoder's heads predict on one observation, drawn beside the truth.

Behind ``savla plot spatial``; it lives beside the pretraining (which owns the data layout and the
heads) and draws with ``savla.eval.plots``. One tabletop observation (depth and camera parameters on) goes
through a pretraining checkpoint (encoder + heads, ``savla train spatial``'s ``checkpoint``); the
figure shows, per view, the image, the true and predicted depth, and, in the first camera's frame
seen from above, the true and predicted point maps and camera poses. A wrong relative pose shows
as a misplaced wrist camera and a wrist point cloud that does not sit on the agentview one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from savla import envs
from savla.eval.plots import plt, save_figure  # pyplot with the Agg backend that plots.py sets
from savla.models.spatial import SpatialPretrainModel, load_spatial_pretrain_model
from savla.models.spatial.geometry import rotation_angle
from savla.train.spatial import VIEW_KEYS, SpatialDataConfig, SpatialDataset, make_batch, resolve_tasks

_FRUSTUM_M = 0.08  # length of the drawn camera axes, metres


@dataclass
class SpatialView:
    """Predictions and truth for one observation (numpy, batch of one removed)."""

    images: np.ndarray  # (V, H, W, 3) uint8
    depth: np.ndarray  # (V, H, W) true metric depth
    depth_pred: np.ndarray  # (V, H, W)
    valid: np.ndarray  # (V, H, W) bool
    points: np.ndarray  # (V, H, W, 3) true points in view 1's camera frame
    points_pred: np.ndarray  # (V, H, W, 3)
    pose: np.ndarray  # (V, 4, 4) true pose of each camera in view 1's frame
    pose_pred: np.ndarray  # (V, 4, 4)

    def summary(self) -> dict[str, float]:
        """Errors on this observation: depth AbsRel, point-map error, view 2's rotation and translation error."""
        m = self.valid
        abs_rel = float((np.abs(self.depth_pred - self.depth) / self.depth)[m].mean())
        point_err = float(np.linalg.norm(self.points_pred - self.points, axis=-1)[m].mean())
        rot = torch.from_numpy(self.pose_pred[1:, :3, :3]).double()
        rot_true = torch.from_numpy(self.pose[1:, :3, :3]).double()
        rot_err = float(torch.rad2deg(rotation_angle(rot, rot_true)).mean())
        trans_err = float(np.linalg.norm(self.pose_pred[1:, :3, 3] - self.pose[1:, :3, 3], axis=-1).mean())
        return {"abs_rel": abs_rel, "pointmap_err_m": point_err, "rot_err_deg": rot_err, "trans_err_m": trans_err}


def predict_view(model: SpatialPretrainModel, data: SpatialDataset, index: int = 0, max_depth: float = 10.0) -> SpatialView:
    """Run the pretraining model on sample ``index`` of ``data`` and gather predictions and truth."""
    device = next(model.parameters()).device
    images, tgt = make_batch(data, np.array([index]), max_depth, device)
    model.eval()
    with torch.no_grad():
        pred = model(images)
    v = images.shape[1]
    pose, pose_pred = np.tile(np.eye(4), (v, 1, 1)), np.tile(np.eye(4), (v, 1, 1))  # (V, 4, 4) each
    pose[:, :3, :3], pose[:, :3, 3] = tgt.rel_rot[0].cpu().numpy(), tgt.rel_trans[0].cpu().numpy()
    pose_pred[:, :3, :3], pose_pred[:, :3, 3] = pred.rel_rot[0].cpu().numpy(), pred.rel_trans[0].cpu().numpy()
    return SpatialView(
        images=data.images[index], depth=tgt.depth[0].cpu().numpy(), depth_pred=torch.exp(pred.log_depth)[0].cpu().numpy(),
        valid=tgt.valid[0].cpu().numpy(), points=tgt.points[0].cpu().numpy(), points_pred=pred.points[0].cpu().numpy(),
        pose=pose, pose_pred=pose_pred,
    )


def _view_box(view: SpatialView) -> tuple[float, float, float, float]:
    """x / z limits holding the cameras and the bulk (2-98 %) of the true points, shared by both panels."""
    p = view.points[view.valid]  # (n, 3)
    xs = np.concatenate([np.percentile(p[:, 0], [2, 98]) if len(p) else [], view.pose[:, 0, 3]])
    zs = np.concatenate([np.percentile(p[:, 2], [2, 98]) if len(p) else [], view.pose[:, 2, 3]])
    pad = 0.1
    return float(xs.min() - pad), float(xs.max() + pad), float(zs.min() - pad), float(zs.max() + pad)


def _top_down(ax: plt.Axes, view: SpatialView, points: np.ndarray, pose: np.ndarray, title: str) -> None:
    """Points and cameras in view 1's frame seen from above: x (right) across, z (forward) up."""
    colors = ("tab:blue", "tab:orange")
    for i in range(points.shape[0]):
        p = points[i][view.valid[i]][::3]  # (n, 3), every third valid pixel
        ax.scatter(p[:, 0], p[:, 2], s=1, c=colors[i % 2], alpha=0.35, linewidths=0)
        centre, rot = pose[i, :3, 3], pose[i, :3, :3]
        ax.plot(centre[0], centre[2], "o", color=colors[i % 2], ms=6, mec="k")
        for axis, style in ((0, "r-"), (2, "k-")):  # camera x (right) and z (forward) axes
            tip = centre + _FRUSTUM_M * rot[:, axis]
            ax.plot([centre[0], tip[0]], [centre[2], tip[2]], style, lw=1.5)
    x0, x1, z0, z1 = _view_box(view)
    ax.set_xlim(x0, x1)
    ax.set_ylim(z0, z1)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x in view 1 (m)")
    ax.set_ylabel("z in view 1 (m)")
    ax.set_title(title, fontsize=8)


def plot_spatial_view(view: SpatialView, out: str | Path, title: str) -> Path:
    """Draw ``view``: per camera the image and true / predicted depth; then the top-down point maps and
    camera poses, true and predicted (blue: view 1, orange: view 2; red: camera x, black: its optical axis)."""
    v = view.images.shape[0]
    fig = plt.figure(figsize=(10, 3.0 * v + 4.2))
    grid = fig.add_gridspec(v + 1, 3, height_ratios=[1] * v + [1.5])
    for i in range(v):
        name = VIEW_KEYS[i] if i < len(VIEW_KEYS) else f"view {i + 1}"
        lo, hi = np.percentile(view.depth[i][view.valid[i]], [1, 99]) if view.valid[i].any() else (0.0, 1.0)
        ax = fig.add_subplot(grid[i, 0])
        ax.imshow(view.images[i])
        ax.set_title(f"{name}: image", fontsize=8)
        ax.set_axis_off()
        for col, (d, label) in enumerate(((view.depth[i], "true depth"), (view.depth_pred[i], "predicted depth")), start=1):
            ax = fig.add_subplot(grid[i, col])
            shown = ax.imshow(np.where(view.valid[i], d, np.nan), cmap="viridis", vmin=lo, vmax=hi)
            fig.colorbar(shown, ax=ax, fraction=0.046, pad=0.02, format="%.2f")
            ax.set_title(f"{name}: {label} (m)", fontsize=8)
            ax.set_axis_off()
    s = view.summary()
    _top_down(fig.add_subplot(grid[v, 0]), view, view.points, view.pose, "truth: point maps and cameras (top-down)")
    _top_down(fig.add_subplot(grid[v, 1]), view, view.points_pred, view.pose_pred,
              f"predicted: point head, pose head\npoint err {s['pointmap_err_m']:.3f} m")
    ax = fig.add_subplot(grid[v, 2])
    ax.set_axis_off()
    lines = [f"depth AbsRel {s['abs_rel']:.3f}", f"point-map error {s['pointmap_err_m']:.3f} m",
             f"view 2 rotation error {s['rot_err_deg']:.1f} deg", f"view 2 translation error {s['trans_err_m']:.3f} m"]
    ax.text(0.0, 0.9, "\n".join(lines), va="top", fontsize=9, family="monospace")
    fig.suptitle(title, fontsize=10)
    return save_figure(fig, out)


def render_observation(task: str, image_size: int, camera: dict[str, float] | None, seed: int, sample: int) -> SpatialDataset:
    """One tabletop observation with depth and camera parameters, as a one-sample dataset."""
    env = envs.make_env(task, image_size=image_size, depth=True, camera_params=True)
    try:
        options: dict[str, Any] = {"sample": sample}
        if camera:
            options["camera"] = camera
        obs, _ = env.reset(seed=seed, options=options)
    finally:
        env.close()

    def stack(suffix: str) -> np.ndarray:
        return np.stack([obs[f"{k}{suffix}"] for k in VIEW_KEYS])[None]  # (1, V, ...)

    return SpatialDataset(
        images=stack(""), depth=stack("_depth").astype(np.float32), K=stack("_K").astype(np.float32),
        T=stack("_T").astype(np.float32), camera=np.zeros((1, 6), np.float32), task=np.zeros(1, np.int16), tasks=[task],
    )


def plot_spatial(
    checkpoint: str | Path, task: str | None, out: str | Path, *, azimuth: float = 0.0, elevation: float = 0.0,
    seed: int = 0, sample: int = 0, device: str = "cpu",
) -> dict[str, Any]:
    """``savla plot spatial``: load a pretraining checkpoint, render ``task`` from the agentview camera
    moved by ``azimuth`` / ``elevation`` degrees, draw predictions against truth to ``out`` and
    return this observation's errors."""
    model = load_spatial_pretrain_model(checkpoint).to(device)
    tasks = resolve_tasks(SpatialDataConfig(tasks=[task] if task else []))
    camera = {"azimuth": float(azimuth), "elevation": float(elevation)} if (azimuth or elevation) else None
    data = render_observation(tasks[0], model.encoder.cfg.image_size, camera, seed, sample)
    view = predict_view(model, data)
    title = f"{tasks[0]}  azimuth {azimuth:+.0f} deg, elevation {elevation:+.0f} deg  seed {seed}  {Path(checkpoint).name}"
    path = plot_spatial_view(view, out, title)
    return {"out": str(path), "task": tasks[0], "azimuth": azimuth, "elevation": elevation, "seed": seed, **view.summary()}
