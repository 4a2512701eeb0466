"""Save and load spatial-encoder checkpoint folders (``config.json`` + ``model.safetensors``).

Weights of the encoder are stored under ``encoder.``, pretraining heads (if saved) under ``heads.``,
so :func:`load_spatial_encoder` reads the encoder alone. Loading is strict: a missing, extra or
misshapen encoder tensor is an error, never silently ignored.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from savla.config import from_dict
from savla.errors import SavlaError
from savla.utils.weights import check_state_dict
from savla.models.spatial.config import SpatialEncoderConfig, SpatialHeadsConfig
from savla.models.spatial.encoder import SpatialEncoder
from savla.models.spatial.heads import SpatialPretrainModel
from savla.models.spatial.vggt import VGGTSpatialEncoder, is_vggt_path, load_vggt_encoder
from savla.utils.atomic import atomic_dir

FORMAT = "savla.spatial_encoder"
VERSION = 1


def write_spatial(model: SpatialEncoder | SpatialPretrainModel, folder: str | Path, extra: dict[str, Any] | None = None) -> None:
    """Write ``config.json`` + ``model.safetensors`` into an existing folder (callers make it atomic)."""
    encoder = model.encoder if isinstance(model, SpatialPretrainModel) else model
    meta: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "encoder": dataclasses.asdict(encoder.cfg),
        "heads": dataclasses.asdict(model.head_cfg) if isinstance(model, SpatialPretrainModel) else None,
        "extra": extra or {},
    }
    tensors = {f"encoder.{k}": v.detach().cpu().contiguous() for k, v in encoder.state_dict().items()}
    if isinstance(model, SpatialPretrainModel):
        tensors.update({f"heads.{k}": v.detach().cpu().contiguous() for k, v in model.heads.state_dict().items()})
    folder = Path(folder)
    (folder / "config.json").write_text(json.dumps(meta, indent=2))
    save_file(tensors, str(folder / "model.safetensors"))


def save_spatial(model: SpatialEncoder | SpatialPretrainModel, path: str | Path, extra: dict[str, Any] | None = None) -> Path:
    """Write a checkpoint folder atomically; a :class:`SpatialPretrainModel` also saves its heads."""
    path = Path(path)
    with atomic_dir(path) as tmp:
        write_spatial(model, tmp, extra)
    return path


def _read(path: str | Path) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    path = Path(path)
    cfg_path, weights_path = path / "config.json", path / "model.safetensors"
    for f in (cfg_path, weights_path):
        if not f.is_file():
            raise SavlaError(f"spatial checkpoint '{path}' lacks {f.name}; pass a folder written by 'savla train spatial'")
    try:
        meta = json.loads(cfg_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise SavlaError(f"spatial checkpoint '{path}' has a corrupt config.json; re-run 'savla train spatial'") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise SavlaError(f"'{path}' is not a spatial-encoder checkpoint (config.json format != {FORMAT})")
    if meta.get("version") != VERSION:
        raise SavlaError(f"spatial checkpoint '{path}' has version {meta.get('version')}, this savla reads {VERSION}")
    try:
        tensors = load_file(str(weights_path))
    except (SafetensorError, OSError) as exc:
        raise SavlaError(f"spatial checkpoint '{path}' has a corrupt model.safetensors ({exc}); re-run 'savla train spatial'") from None
    return meta, tensors


def _load_strict(module: torch.nn.Module, tensors: dict[str, torch.Tensor], prefix: str, path: Path) -> None:
    sub = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
    check_state_dict(module.state_dict(), sub, f"spatial checkpoint '{path}'", "re-run 'savla train spatial'")
    module.load_state_dict(sub, strict=True)


def _encoder_cfg(meta: dict[str, Any], path: Path) -> SpatialEncoderConfig:
    if not isinstance(meta.get("encoder"), dict):
        raise SavlaError(f"spatial checkpoint '{path}' has no encoder config in config.json")
    return from_dict(SpatialEncoderConfig, meta["encoder"], prefix="encoder.")


def freeze(module: torch.nn.Module) -> torch.nn.Module:
    """Eval mode and no gradients: the policy uses the encoder as a fixed feature extractor."""
    module.eval()
    for p in module.parameters():
        p.requires_grad_(False)
    return module


def load_spatial_encoder(path: str | Path) -> SpatialEncoder | VGGTSpatialEncoder:
    """The encoder of a checkpoint folder, frozen (eval mode, ``requires_grad`` False).

    A VGGT weights file (``model.pt``) or a folder holding one (+ optional ``vggt.json`` of sizes)
    gives the real VGGT aggregator instead (:mod:`savla.models.spatial.vggt`).
    """
    path = Path(path)
    if is_vggt_path(path):
        return load_vggt_encoder(path)
    meta, tensors = _read(path)
    encoder = SpatialEncoder(_encoder_cfg(meta, path))
    _load_strict(encoder, tensors, "encoder.", path)
    return freeze(encoder)  # type: ignore[return-value]


def load_spatial_pretrain_model(path: str | Path) -> SpatialPretrainModel:
    """Encoder and heads (trainable, train mode) from a checkpoint saved by pretraining."""
    path = Path(path)
    meta, tensors = _read(path)
    if not isinstance(meta.get("heads"), dict):
        raise SavlaError(f"spatial checkpoint '{path}' holds only an encoder; pretraining heads are missing")
    model = SpatialPretrainModel(_encoder_cfg(meta, path), from_dict(SpatialHeadsConfig, meta["heads"], prefix="heads."))
    _load_strict(model.encoder, tensors, "encoder.", path)
    _load_strict(model.heads, tensors, "heads.", path)
    return model


def read_extra(path: str | Path) -> dict[str, Any]:
    """The ``extra`` metadata stored with a checkpoint (e.g. training step, data statistics)."""
    meta, _ = _read(path)
    return dict(meta.get("extra") or {})
