"""Linear probes: how much of the camera pose and of the scene's layout a policy's tokens hold.

Behind ``savla probe``. Spatial Token Fusion is meant to hand the policy what the spatial encoder
knows about the cameras and the 3D scene; whether it does is a question of what the tokens encode,
not only of success rates. The policy encodes the first observation of every episode of an
evaluation set (default: ``camera:1-5`` on the four quickstart tasks) and hooks read its tokens at
four stages of the prefix:

- ``visual``: the projected visual tokens as they enter fusion: the plain policy's vision path
  (their constant position and view embeddings change no linear probe and are left out);
- ``fused``: the same tokens after fusion, beside the projected global spatial tokens;
- ``spatial``: the frozen spatial encoder's grid and global tokens;
- ``prefix``: the prefix transformer's output at the image (and global) token positions: what the
  action expert reads.

A ridge regression (scikit-learn's ``RidgeCV`` on standardised features, its strength chosen per
target by leave-one-out inside each training fold) predicts each target from each stage; R^2 is
measured on held-out folds of a 5-fold cross-validation over episodes, so 0 is the mean-prediction
baseline and 1 a perfect read-out. Targets: the agentview camera's change (azimuth and elevation in
degrees, distance ratio; its roll is a jitter of a few degrees and left out) and the table positions
(x, y in m) of the target object and of the destination. A plain policy has only ``visual`` and
``prefix``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from sklearn.linear_model import RidgeCV
from sklearn.metrics import r2_score
from sklearn.model_selection import KFold, cross_val_predict
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from tqdm import tqdm

from savla import envs
from savla.data.collect import resolve_tasks
from savla.errors import SavlaError
from savla.eval.runner import parse_perturb_cells
from savla.models.checkpoint import load_policy
from savla.models.policy import FlowMatchingPolicy

STAGES = ("visual", "fused", "spatial", "prefix")
TARGETS = ("camera_azimuth_deg", "camera_elevation_deg", "camera_distance_ratio",
           "object_x_m", "object_y_m", "dest_x_m", "dest_y_m")
ALPHAS = np.logspace(-1, 6, 15)  # ridge strengths RidgeCV chooses from (features are standardised)


@dataclass
class ProbeData:
    """Per episode: the tokens of each stage, flattened (N, F_stage), and the targets (N, len(TARGETS))."""

    features: dict[str, np.ndarray]
    targets: np.ndarray
    cells: list[str]  # the episode's perturbation cell, e.g. "camera:3"


def episode_targets(env: Any, info: dict[str, Any]) -> list[float]:
    """The probe's targets of a freshly reset tabletop env, in :data:`TARGETS` order."""
    cam = env.unwrapped.camera_offset
    geo = info["geometry"]
    return [cam.azimuth, cam.elevation, cam.distance_scale,
            float(geo["obj_pos"][0]), float(geo["obj_pos"][1]), float(geo["dest_pos"][0]), float(geo["dest_pos"][1])]


@torch.no_grad()
def stage_tokens(policy: FlowMatchingPolicy, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
    """The tokens of each stage for a batch of observations, each flattened to (B, F)."""
    captured: dict[str, torch.Tensor] = {}
    hooks = [policy.vis_proj.register_forward_hook(lambda _m, _a, out: captured.__setitem__("visual", out))]
    if policy.fusion is not None:  # the spatial tokens as the prefix receives them: no second encoder pass
        hooks.append(policy.fusion.register_forward_hook(
            lambda _m, args, out: captured.update(fused_grid=out, spatial_grid=args[1])))
        hooks.append(policy.fusion.global_proj.register_forward_hook(
            lambda _m, args, out: captured.update(fused_glob=out, spatial_glob=args[0])))
    try:
        prefix = policy.encode_prefix(batch)
    finally:
        for h in hooks:
            h.remove()
    b = len(batch["instruction"])
    out = {"visual": captured["visual"].reshape(b, -1)}
    n_image = captured["visual"][0].numel() // captured["visual"].shape[-1]  # V*N visual tokens
    if policy.fusion is not None:
        out["fused"] = torch.cat([captured["fused_grid"].reshape(b, -1), captured["fused_glob"].reshape(b, -1)], dim=1)
        out["spatial"] = torch.cat([captured["spatial_grid"].reshape(b, -1), captured["spatial_glob"].reshape(b, -1)], dim=1)
        n_image += captured["fused_glob"][0].numel() // captured["fused_glob"].shape[-1]  # + V*G global tokens
    out["prefix"] = prefix.tokens[:, :n_image].reshape(b, -1)  # the image and global positions (language varies in length)
    return {k: v.float().cpu() for k, v in out.items()}


def collect_probe_data(
    policy: FlowMatchingPolicy, tasks: list[str], perturb: str, samples_per_cell: int, seed: int = 0,
    batch_size: int = 32, progress: bool = True,
) -> ProbeData:
    """Reset one env per episode spec of the evaluation set and read the tokens of its first frame."""
    cells = parse_perturb_cells(perturb)
    specs = envs.episode_specs("tabletop", tasks, cells, samples_per_cell, seed)
    envs_by_task = {t: envs.make_env(t, image_size=policy.cfg.image_size) for t in tasks}
    feats: dict[str, list[torch.Tensor]] = {}
    targets: list[list[float]] = []
    names: list[str] = []
    try:
        pending: list[dict[str, Any]] = []
        for i, spec in enumerate(tqdm(specs, desc="probe", unit="ep", disable=not progress)):
            env = envs_by_task[spec.task]
            obs, info = env.reset(**spec.reset_kwargs())
            pending.append(obs)
            targets.append(episode_targets(env, info))
            names.append(spec.perturb or "none")
            if len(pending) == batch_size or i == len(specs) - 1:
                stacked = {k: (np.stack([o[k] for o in pending]) if k != "instruction" else [o[k] for o in pending])
                           for k in pending[0]}
                for stage, tokens in stage_tokens(policy, policy.preprocess(stacked)).items():
                    feats.setdefault(stage, []).append(tokens)
                pending = []
    finally:
        for env in envs_by_task.values():
            env.close()
    return ProbeData({k: torch.cat(v).numpy() for k, v in feats.items()}, np.asarray(targets, dtype=np.float64), names)


def probe_r2(features: np.ndarray, targets: np.ndarray, folds: int = 5, seed: int = 0) -> np.ndarray:
    """Held-out R^2 per target of a standardised ridge read-out of ``features`` (N, F), (N, T) -> (T,).
    A target that does not vary has no R^2 (NaN)."""
    if len(features) < 2 * folds:
        raise SavlaError(f"a {folds}-fold probe needs at least {2 * folds} episodes, got {len(features)}; raise --samples")
    model = make_pipeline(StandardScaler(), RidgeCV(alphas=ALPHAS, alpha_per_target=True))
    pred = cross_val_predict(model, features, targets, cv=KFold(folds, shuffle=True, random_state=seed))
    varies = targets.std(axis=0) > 1e-9
    r2 = np.full(targets.shape[1], math.nan)
    r2[varies] = r2_score(targets[:, varies], pred[:, varies], multioutput="raw_values")
    return r2


def probe_policy(
    checkpoint: str | Path, *, tasks: list[str] | None = None, perturb: str = "camera:1-5", samples_per_cell: int = 20,
    seed: int = 0, folds: int = 5, device: str = "cpu", progress: bool = True,
) -> dict[str, Any]:
    """``savla probe``: R^2 of every (stage, target) for a policy checkpoint; a JSON-ready dict."""
    policy = load_policy(checkpoint, device=device)
    if not isinstance(policy, FlowMatchingPolicy):
        raise SavlaError(f"probes read the tokens of savla's own flow policy; '{checkpoint}' holds a {policy.kind} policy")
    policy.eval()
    names = resolve_tasks(tasks)
    data = collect_probe_data(policy, names, perturb, samples_per_cell, seed, progress=progress)
    r2 = {stage: probe_r2(data.features[stage], data.targets, folds, seed) for stage in STAGES if stage in data.features}
    return {
        "checkpoint": str(checkpoint), "fusion": policy.fusion is not None, "tasks": names, "perturb": perturb,
        "episodes": len(data.targets), "folds": folds,
        "features": {stage: int(data.features[stage].shape[1]) for stage in r2},
        "target_std": {t: float(s) for t, s in zip(TARGETS, data.targets.std(axis=0))},
        "r2": {stage: {t: (None if math.isnan(v) else round(float(v), 4)) for t, v in zip(TARGETS, vals)} for stage, vals in r2.items()},
    }


def format_table(result: dict[str, Any]) -> str:
    """The R^2 table as text: one row per stage, one column per target."""
    short = [t.replace("camera_", "cam_").replace("_deg", "").replace("_m", "").replace("_ratio", "") for t in TARGETS]
    lines = ["stage      " + " ".join(f"{s:>13}" for s in short)]
    for stage, row in result["r2"].items():
        cells = [("-" if row[t] is None else f"{row[t]:.3f}") for t in TARGETS]
        lines.append(f"{stage:<10} " + " ".join(f"{c:>13}" for c in cells))
    return "\n".join(lines)
