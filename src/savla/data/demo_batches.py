"""Demo batches for training on demonstrations, with the frozen encoders' outputs cached once.

SFT and RL's demo loss both train a policy's trainable part on demo chunks; the frozen vision
backbone and spatial encoder would give the same features for a frame every time, so their outputs
for every demo frame are computed once (optionally kept on disk) and batches carry them instead of
images.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tqdm import tqdm

from savla.data.dataset import ChunkDataset, collate
from savla.errors import SavlaError
from savla.utils.atomic import atomic_write_bytes
from savla.utils.code_version import code_version

if TYPE_CHECKING:  # the policy is handed in; data sits below models
    from savla.models.policy import FlowPolicyBase

log = logging.getLogger(__name__)


def _mtime(path: Path) -> int:
    return int(path.stat().st_mtime_ns) if path.exists() else 0


def _spatial_identity(policy: FlowPolicyBase) -> dict[str, Any]:
    """What keys the cached spatial tokens: the encoder's files where its recorded path exists, else
    (an encoder that travels inside a policy checkpoint, its training path long gone) its weights."""
    ckpt = Path(str(policy.cfg.spatial_checkpoint)).resolve()
    if (ckpt / "model.safetensors").is_file():  # a savla spatial checkpoint
        return {"spatial": str(ckpt), "mtime": _mtime(ckpt / "model.safetensors")}
    if ckpt.exists():  # real VGGT weights: a model.pt (+ vggt.json) folder or the file itself
        files = sorted(ckpt.iterdir()) if ckpt.is_dir() else [ckpt]
        return {"spatial": str(ckpt), "mtime": [(f.name, _mtime(f)) for f in files if f.is_file()]}
    digest = hashlib.sha1()
    for name, tensor in sorted(policy.spatial.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().view(torch.uint8).numpy().tobytes())
    return {"spatial_weights_sha1": digest.hexdigest()}


FEATURE_CODE = ("data", "models/policy.py", "models/vision.py", "models/spatial")
"""The code between a demo file and its cached features (reading the frames, the frozen encoders and the
policy's calls of them): its fingerprint keys the feature cache, so an edit there computes them again."""


class DemoBatches:
    """Training / validation batches from a :class:`ChunkDataset`, with frozen features cached once."""

    def __init__(self, dataset: ChunkDataset, policy: FlowPolicyBase, data_paths: list[str], *, val_fraction: float = 0.0,
                 seed: int = 0, tasks: list[str] | None = None, cache_features: bool = True,
                 feature_cache_dir: str | None = None) -> None:
        """``val_fraction`` of the demos (drawn with ``seed``) are held out as ``val_idx``; with
        ``cache_features`` the frozen encoders' outputs are computed once (and kept in
        ``feature_cache_dir`` when set, keyed by the demo files, ``tasks``, the encoders and :data:`FEATURE_CODE`)."""
        self.ds = dataset
        self.views = policy.cfg.views
        n_ep = dataset.num_episodes
        n_val = int(round(val_fraction * n_ep)) if n_ep > 1 else 0
        perm = np.random.default_rng(seed).permutation(n_ep)
        val_eps = set(perm[:n_val].tolist())
        episode_of = np.array([dataset[i]["episode"] for i in range(len(dataset))])  # (N,)
        is_val = np.isin(episode_of, sorted(val_eps))
        self.train_idx = np.flatnonzero(~is_val)
        self.val_idx = np.flatnonzero(is_val)
        self.cache: dict[str, torch.Tensor] = {}
        if cache_features:
            self._load_or_build_cache(policy, data_paths, sorted(tasks or []), feature_cache_dir)
        vision_cached = "vision_feats" in self.cache
        spatial_cached = policy.fusion is None or "spatial_grid" in self.cache
        self.need_images = not (vision_cached and spatial_cached)

    def _load_or_build_cache(self, policy: FlowPolicyBase, data_paths: list[str], tasks: list[str], cache_dir: str | None) -> None:
        """One cache entry per frozen encoder, keyed by the demo files and the encoder's identity."""
        groups: dict[str, dict[str, Any]] = {}
        if policy.kind == "small" and policy.cfg.vision == "efficientnet":  # pi0.5's SigLIP tower runs on images
            groups["vision"] = {"backbone": "efficientnet-lite0", "stride": policy.cfg.vision_stride}
        if policy.fusion is not None:
            groups["spatial"] = _spatial_identity(policy)
        files = [{"path": str(Path(p).resolve()), "size": Path(p).stat().st_size, "mtime": _mtime(Path(p))} for p in data_paths]
        for group, ident in groups.items():
            key = {**ident, "files": files, "tasks": tasks, "views": policy.cfg.views, "image_size": policy.cfg.image_size,
                   "code": code_version(*FEATURE_CODE)}
            digest = hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
            path = Path(cache_dir) / f"{group}-{digest}.pt" if cache_dir else None
            if path is not None and path.is_file():
                tables = torch.load(path, map_location="cpu", weights_only=True)
                log.info("loaded cached %s features from %s", group, path)
            else:
                tables = self._compute(policy, group)
                if path is not None:
                    buf = io.BytesIO()
                    torch.save(tables, buf)
                    atomic_write_bytes(path, buf.getvalue())
            if any(len(v) != len(self.ds) for v in tables.values()):
                raise SavlaError(f"feature cache {path} does not match the demo files; delete it and rerun")
            self.cache.update(tables)

    @torch.no_grad()
    def _compute(self, policy: FlowPolicyBase, group: str, chunk: int = 256) -> dict[str, torch.Tensor]:
        t0 = time.perf_counter()
        parts: dict[str, list[torch.Tensor]] = {}
        for start in tqdm(range(0, len(self.ds), chunk), desc=f"caching {group} features", mininterval=30):
            images = self._images(range(start, min(start + chunk, len(self.ds))))  # (b, V, 3, H, W)
            if group == "vision":
                parts.setdefault("vision_feats", []).append(policy.backbone_features(images).half().cpu())
            else:  # the tables stay in host memory; batches go to the device pinned
                grid, glob = policy.spatial_tokens(images)
                parts.setdefault("spatial_grid", []).append(grid.half().cpu())
                parts.setdefault("spatial_glob", []).append(glob.half().cpu())
        tables = {k: torch.cat(v) for k, v in parts.items()}
        mb = sum(v.numel() * v.element_size() for v in tables.values()) / 2**20
        log.info("computed %s features of %d frames (%.0f MiB) in %.0f s", group, len(self.ds), mb, time.perf_counter() - t0)
        return tables

    def _images(self, indices: Any) -> torch.Tensor:
        items = [self.ds[int(i)] for i in indices]
        return torch.stack([torch.stack([it[v] for v in self.views]) for it in items])  # (b, V, 3, H, W)

    def batch(self, indices: np.ndarray) -> dict[str, Any]:
        items = collate([self.ds[int(i)] for i in indices]) if self.need_images else self.ds.batch_without_images(indices)
        out: dict[str, Any] = {
            "proprio": items["proprio"],
            "instruction": items["instruction"],
            "actions": items["actions"],
            "action_mask": ~items["action_is_pad"],
        }
        if self.need_images:
            out["images"] = torch.stack([items[v] for v in self.views], dim=1)  # (B, V, 3, H, W)
        idx = torch.as_tensor(indices, dtype=torch.long)
        for key, table in self.cache.items():
            out[key] = table[idx]
        return out

    def sample(self, batch_size: int, gen: torch.Generator) -> dict[str, Any]:
        pick = torch.randint(len(self.train_idx), (batch_size,), generator=gen).numpy()
        return self.batch(self.train_idx[pick])
