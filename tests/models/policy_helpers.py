"""Tiny policies and synthetic observations shared by the model tests (fast on one CPU thread)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from savla.models.policy import FlowMatchingPolicy, PolicyConfig
from savla.models.spatial import SpatialEncoder, SpatialEncoderConfig, save_spatial

IMG = 32


def tiny_config(**overrides: object) -> PolicyConfig:
    base = dict(
        image_size=IMG, vision="vit", vit_patch=16, vit_width=32, vit_depth=1, width=32, heads=2,
        prefix_depth=1, expert_depth=1, max_lang_tokens=12, fusion_heads=2,
    )
    base.update(overrides)
    return PolicyConfig(**base)  # type: ignore[arg-type]


def tiny_spatial_encoder(seed: int = 0) -> SpatialEncoder:
    torch.manual_seed(seed)
    enc = SpatialEncoder(SpatialEncoderConfig(image_size=IMG, patch=8, dim=16, depth=1, heads=2, num_registers=1))
    enc.requires_grad_(False)
    return enc.eval()


def tiny_policy(seed: int = 0, **overrides: object) -> FlowMatchingPolicy:
    cfg = tiny_config(**overrides)
    spatial = tiny_spatial_encoder(seed) if cfg.fusion == "on" else None
    torch.manual_seed(seed)
    return FlowMatchingPolicy(cfg, spatial_encoder=spatial)


def tiny_fused_policy(folder: Path, gate: float) -> FlowMatchingPolicy:
    """A tiny fused policy in eval mode whose gate is ``gate`` on every channel; its encoder is saved in ``folder/enc``."""
    save_spatial(tiny_spatial_encoder(seed=0), folder / "enc")
    torch.manual_seed(0)
    policy = FlowMatchingPolicy(tiny_config(fusion="on", spatial_checkpoint=str(folder / "enc")))
    with torch.no_grad():
        policy.fusion.gate.fill_(gate)
    return policy.eval()


def fake_obs(batch: int, seed: int = 0, size: int = IMG) -> dict[str, object]:
    rng = np.random.default_rng(seed)
    instr = ("pick up the red cube", "put the bowl on the plate", "open the drawer")
    return {
        "agentview": rng.integers(0, 256, (batch, size, size, 3), dtype=np.uint8),
        "wrist": rng.integers(0, 256, (batch, size, size, 3), dtype=np.uint8),
        "proprio": rng.standard_normal((batch, 7)).astype(np.float32),
        "instruction": tuple(instr[i % len(instr)] for i in range(batch)),
    }
