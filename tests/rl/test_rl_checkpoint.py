"""RL checkpoints of a fused policy carry its spatial encoder: a copied folder resumes anywhere."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import torch

from savla.models.noise import ExplorationNoise, NoiseConfig
from savla.models.policy import FlowMatchingPolicy
from savla.models.spatial import save_spatial
from savla.models.value import ValueHead, ValueHeadConfig
from savla.rl.checkpoint import latest_checkpoint, load_rl_checkpoint, save_rl_checkpoint
from tests.models.policy_helpers import fake_obs, tiny_config, tiny_spatial_encoder


def test_copied_rl_checkpoint_of_a_fused_policy_loads_without_the_encoder_folder(tmp_path: Path) -> None:
    save_spatial(tiny_spatial_encoder(), tmp_path / "enc")
    torch.manual_seed(0)
    policy = FlowMatchingPolicy(tiny_config(fusion="on", spatial_checkpoint=str(tmp_path / "enc"))).eval()
    with torch.no_grad():
        for p in policy.parameters():
            if p.requires_grad:
                p.add_(torch.randn_like(p) * 0.05)
    heads = {"noise": ExplorationNoise(NoiseConfig(mode="flow_noise"), 32, 7), "value": ValueHead(32, ValueHeadConfig())}
    root = tmp_path / "run" / "checkpoints"
    for it in (1, 2):
        save_rl_checkpoint(root, it, policy, heads, {"step": it}, {"rollout/success_rate": 0.0}, keep=1)
    assert (root / "iter_000002" / "spatial" / "model.safetensors").is_file() and not (root / "iter_000001").exists()

    shutil.copytree(tmp_path / "run", tmp_path / "moved" / "run")
    shutil.rmtree(tmp_path / "enc")
    shutil.rmtree(tmp_path / "run")
    ckpt = latest_checkpoint(tmp_path / "moved" / "run" / "checkpoints")
    loaded, tensors, state, iteration = load_rl_checkpoint(ckpt)
    assert iteration == 2 and state["step"] == 2 and any(k.startswith("value.") for k in tensors)
    obs, noise = fake_obs(3), torch.randn(3, 8, 7)
    np.testing.assert_array_equal(policy.act(obs, noise=noise), loaded.act(obs, noise=noise))
