"""Policy checkpoints: save -> load gives identical actions (zero tolerance); bad folders fail in one line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from savla.data.stats import ArrayStats, NormStats
from savla.errors import SavlaError
from savla.models.checkpoint import load_policy, read_policy_config, save_policy
from savla.models.spatial import save_spatial
from policy_helpers import fake_obs, tiny_policy, tiny_spatial_encoder


def _stats() -> NormStats:
    rng = np.random.default_rng(0)
    return NormStats(
        action=ArrayStats.from_array(rng.uniform(-0.5, 0.7, (100, 7))),
        proprio=ArrayStats.from_array(rng.normal(0.3, 2.0, (100, 7))),
        num_samples=100,
    )


def _perturb(policy: torch.nn.Module) -> None:
    """Move every weight off its init so a silently skipped tensor would show."""
    with torch.no_grad():
        for p in policy.parameters():
            if p.requires_grad:
                p.add_(torch.randn_like(p) * 0.05)


def _same_actions(a: torch.nn.Module, b: torch.nn.Module) -> None:
    obs = fake_obs(3)
    noise = torch.randn(3, 8, 7)
    np.testing.assert_array_equal(a.act(obs, noise=noise), b.act(obs, noise=noise))


def test_save_load_identical_actions(tmp_path: Path) -> None:
    policy = tiny_policy()
    policy.set_norm_stats(_stats())
    _perturb(policy)
    policy.eval()
    save_policy(policy, tmp_path / "ckpt")
    assert {p.name for p in (tmp_path / "ckpt").iterdir()} == {"config.json", "model.safetensors", "norm_stats.json"}
    loaded = load_policy(tmp_path / "ckpt")
    assert loaded.cfg == policy.cfg
    _same_actions(policy, loaded)
    assert torch.equal(loaded.action_normalizer.scale, policy.action_normalizer.scale)


def test_save_load_with_fusion_reloads_spatial_encoder(tmp_path: Path) -> None:
    spatial_dir = save_spatial(tiny_spatial_encoder(), tmp_path / "spatial")
    policy = tiny_policy(fusion="on", spatial_checkpoint=str(spatial_dir))
    _perturb(policy)
    policy.eval()
    save_policy(policy, tmp_path / "ckpt")
    loaded = load_policy(tmp_path / "ckpt")
    _same_actions(policy, loaded)


def test_efficientnet_backbone_is_not_saved(tmp_path: Path) -> None:
    from safetensors.torch import load_file

    policy = tiny_policy(vision="efficientnet", image_size=32)
    save_policy(policy, tmp_path / "ckpt")
    keys = load_file(str(tmp_path / "ckpt" / "model.safetensors")).keys()
    assert not any(k.startswith(("backbone.", "language.")) for k in keys)
    assert any(k.startswith("vis_proj.") for k in keys)
    _same_actions(policy.eval(), load_policy(tmp_path / "ckpt"))


def test_missing_folder_and_files(tmp_path: Path) -> None:
    with pytest.raises(SavlaError, match="does not exist"):
        load_policy(tmp_path / "nope")
    save_policy(tiny_policy(), tmp_path / "ckpt")
    (tmp_path / "ckpt" / "norm_stats.json").unlink()
    with pytest.raises(SavlaError):
        load_policy(tmp_path / "ckpt")


def test_corrupt_weights_are_a_savla_error(tmp_path: Path) -> None:
    save_policy(tiny_policy(), tmp_path / "ckpt")
    (tmp_path / "ckpt" / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(SavlaError, match="corrupt"):
        load_policy(tmp_path / "ckpt")


def test_corrupt_config_is_a_savla_error(tmp_path: Path) -> None:
    save_policy(tiny_policy(), tmp_path / "ckpt")
    (tmp_path / "ckpt" / "config.json").write_text("{ broken")
    with pytest.raises(SavlaError, match="corrupt"):
        read_policy_config(tmp_path / "ckpt")


def test_mismatched_architecture_is_a_savla_error(tmp_path: Path) -> None:
    save_policy(tiny_policy(), tmp_path / "ckpt")
    meta = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    meta["policy"]["expert_depth"] = 2
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(SavlaError, match="does not match"):
        load_policy(tmp_path / "ckpt")
    meta["policy"]["expert_depth"] = 1
    meta["policy"]["width"] = 64
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(SavlaError):
        load_policy(tmp_path / "ckpt")


def test_unknown_config_key_is_a_savla_error(tmp_path: Path) -> None:
    save_policy(tiny_policy(), tmp_path / "ckpt")
    meta = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    meta["policy"]["bogus"] = 1
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(SavlaError, match="bogus"):
        load_policy(tmp_path / "ckpt")
