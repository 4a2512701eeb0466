"""The VGGT aggregator loader, on small randomly initialised files in VGGT's checkpoint layout."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from savla.errors import SavlaError
from savla.models.policy import FlowMatchingPolicy
from savla.models.spatial import (
    VGGTAggregator,
    VGGTConfig,
    VGGTSpatialEncoder,
    load_spatial_encoder,
    load_vggt_aggregator,
)
from savla.models.spatial.vggt import patch_positions, rope_2d
from tests.models.policy_helpers import IMG, fake_obs, tiny_config

SIZES: dict[str, object] = {
    "img_size": IMG, "patch_size": 8, "embed_dim": 32, "depth": 2, "num_heads": 2,
    "num_register_tokens": 2, "dino_depth": 1, "dino_heads": 2, "resize_width": IMG,
}
HEAD_KEYS = ("camera_head.trunk.0.norm1.weight", "depth_head.norm.weight", "track_head.feature_extractor.x")


def random_aggregator(seed: int = 0, **overrides: object) -> VGGTAggregator:
    """An aggregator whose every tensor is random (LayerScale and tokens included), so any
    misplaced weight changes the output."""
    torch.manual_seed(seed)
    agg = VGGTAggregator(VGGTConfig(**{**SIZES, **overrides}))  # type: ignore[arg-type]
    with torch.no_grad():
        for p in agg.parameters():
            p.copy_(torch.randn_like(p) * 0.3)
    return agg.eval()


def full_checkpoint(agg: VGGTAggregator) -> dict[str, torch.Tensor]:
    """The layout of VGGT's model.pt: ``aggregator.*`` beside the heads."""
    state = {f"aggregator.{k}": v.clone() for k, v in agg.state_dict().items()}
    state.update({k: torch.randn(4) for k in HEAD_KEYS})
    return state


def write_folder(folder: Path, state: dict[str, torch.Tensor], sizes: dict[str, object] = SIZES) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    torch.save(state, folder / "model.pt")
    (folder / "vggt.json").write_text(json.dumps(sizes))
    return folder


@pytest.fixture
def source() -> VGGTAggregator:
    return random_aggregator()


@pytest.fixture
def folder(tmp_path: Path, source: VGGTAggregator) -> Path:
    return write_folder(tmp_path / "vggt", full_checkpoint(source))


# ------------------------------------------------------------------ layout of the real model
def test_default_config_has_vggt_1b_aggregator_layout() -> None:
    with torch.device("meta"):  # 0.9B parameters, no memory
        sd = VGGTAggregator(VGGTConfig()).state_dict()
    assert len(sd) == 1210  # 2 tokens + DINOv2 ViT-L (6 + 24 * 14 + 2) + 48 blocks * 18
    assert sum(v.numel() for v in sd.values()) == pytest.approx(909.1e6, rel=1e-3)
    shapes = {
        "camera_token": (1, 2, 1, 1024),
        "register_token": (1, 2, 4, 1024),
        "patch_embed.patch_embed.proj.weight": (1024, 3, 14, 14),
        "patch_embed.pos_embed": (1, 1370, 1024),
        "patch_embed.cls_token": (1, 1, 1024),
        "patch_embed.register_tokens": (1, 4, 1024),
        "patch_embed.mask_token": (1, 1024),
        "patch_embed.blocks.23.ls2.gamma": (1024,),
        "patch_embed.norm.bias": (1024,),
        "frame_blocks.23.attn.q_norm.weight": (64,),
        "global_blocks.0.attn.k_norm.bias": (64,),
        "global_blocks.23.attn.qkv.weight": (3072, 1024),
        "frame_blocks.0.mlp.fc1.weight": (4096, 1024),
        "frame_blocks.0.ls1.gamma": (1024,),
    }
    assert {k: tuple(sd[k].shape) for k in shapes} == shapes
    assert not any(k.startswith("patch_embed.blocks.0.attn.q_norm") for k in sd)  # DINOv2 has no QK-norm


def test_conv_patch_embed_variant_is_one_convolution() -> None:
    agg = VGGTAggregator(VGGTConfig(**{**SIZES, "patch_embed": "conv"}))  # type: ignore[arg-type]
    assert sorted(k for k in agg.state_dict() if k.startswith("patch_embed.")) == ["patch_embed.proj.bias", "patch_embed.proj.weight"]


# ------------------------------------------------------------------ loading
@pytest.mark.parametrize("views", [1, 2, 3])
def test_load_is_weight_exact_for_1_to_3_views(folder: Path, source: VGGTAggregator, views: int) -> None:
    enc = load_spatial_encoder(folder)
    assert isinstance(enc, VGGTSpatialEncoder)
    assert not enc.training and not any(p.requires_grad for p in enc.parameters())
    images = torch.rand(2, views, 3, IMG, IMG, generator=torch.Generator().manual_seed(views))
    tok = enc(images)
    n, g, c2 = (IMG // 8) ** 2, 1 + 2, 2 * 32
    assert tok.grid.shape == (2, views, n, c2) and tok.glob.shape == (2, views, g, c2)
    assert tok.grid_hw == (IMG // 8, IMG // 8)
    with torch.no_grad():
        ref = source(images)[-1]  # (B, V, P, 2C)
    torch.testing.assert_close(tok.grid, ref[:, :, g:], rtol=0, atol=0)
    torch.testing.assert_close(tok.glob, ref[:, :, :g], rtol=0, atol=0)


def test_output_concatenates_frame_and_global_layers(source: VGGTAggregator) -> None:
    images = torch.rand(1, 2, 3, IMG, IMG)
    with torch.no_grad():
        outs = source(images)
        last = source(images, layers=[-1])
    assert len(outs) == 2 and outs[0].shape == (1, 2, 3 + 16, 64)
    torch.testing.assert_close(last[0], outs[1], rtol=0, atol=0)
    with pytest.raises(ValueError, match="layers must be"):
        source(images, layers=[2])  # depth is 2
    # the frame half of layer 0 never sees the other view; the global half does
    with torch.no_grad():
        changed = source(torch.cat([images[:, :1], torch.rand(1, 1, 3, IMG, IMG)], dim=1), layers=[0])[0]
    assert torch.equal(changed[:, 0, :, :32], outs[0][:, 0, :, :32])
    assert not torch.allclose(changed[:, 0, :, 32:], outs[0][:, 0, :, 32:])


def test_first_view_has_its_own_camera_and_register_tokens(source: VGGTAggregator) -> None:
    img = torch.rand(1, 1, 3, IMG, IMG).expand(1, 3, -1, -1, -1)  # three identical views
    with torch.no_grad():
        out = source(img, layers=[0])[0]
    torch.testing.assert_close(out[:, 1], out[:, 2])  # views 1 and 2 share the "other" tokens
    assert not torch.allclose(out[:, 0], out[:, 1])  # view 0 gets token index 0


def test_nested_and_bare_state_dicts_load(tmp_path: Path, source: VGGTAggregator) -> None:
    bare = {k: v.clone() for k, v in source.state_dict().items()}
    for name, obj in (("nested.pt", {"model": full_checkpoint(source), "epoch": 3}), ("bare.pt", bare)):
        torch.save(obj, tmp_path / name)
        agg = load_vggt_aggregator(tmp_path / name, **SIZES)
        for k, v in source.state_dict().items():
            assert torch.equal(agg.state_dict()[k], v), k


def test_images_are_resized_to_a_multiple_of_the_patch(tmp_path: Path, source: VGGTAggregator) -> None:
    folder = write_folder(tmp_path / "wide", full_checkpoint(source), {**SIZES, "resize_width": 48})
    enc = load_spatial_encoder(folder)
    tok = enc(torch.rand(1, 2, 3, 40, 56))  # 56 -> 48 wide, 40 -> round(34.3 / 8) * 8 = 32 high
    assert tok.grid_hw == (4, 6) and tok.grid.shape == (1, 2, 24, 64)
    assert torch.isfinite(tok.grid).all()


# ------------------------------------------------------------------ errors
def test_missing_key_is_a_clear_error(tmp_path: Path, source: VGGTAggregator) -> None:
    state = full_checkpoint(source)
    del state["aggregator.global_blocks.1.attn.q_norm.weight"]
    with pytest.raises(SavlaError, match=r"missing \['global_blocks.1.attn.q_norm.weight'\].*vggt.json"):
        load_spatial_encoder(write_folder(tmp_path / "m", state))


def test_wrong_shape_is_a_clear_error(tmp_path: Path, source: VGGTAggregator) -> None:
    state = full_checkpoint(source)
    state["aggregator.camera_token"] = torch.zeros(1, 2, 1, 48)
    with pytest.raises(SavlaError, match=r"camera_token has shape \(1, 2, 1, 48\), config gives \(1, 2, 1, 32\)"):
        load_spatial_encoder(write_folder(tmp_path / "s", state))


def test_sizes_that_do_not_match_the_file_are_an_error(folder: Path) -> None:
    (folder / "vggt.json").write_text(json.dumps({**SIZES, "depth": 3}))
    with pytest.raises(SavlaError, match=r"missing \['frame_blocks.2"):
        load_spatial_encoder(folder)


@pytest.mark.parametrize("damage", ["garbage", "truncated"])
def test_corrupt_file_is_a_clear_error(folder: Path, damage: str) -> None:
    weights = folder / "model.pt"
    data = weights.read_bytes()
    weights.write_bytes(b"not a checkpoint at all" * 10 if damage == "garbage" else data[: len(data) // 2])
    with pytest.raises(SavlaError, match=r"model.pt' are corrupt") as err:
        load_spatial_encoder(folder)
    assert "\n" not in str(err.value)


def test_missing_file_and_foreign_file_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(SavlaError, match="not found"):
        load_spatial_encoder(tmp_path / "nowhere" / "model.pt")
    torch.save({"depth_head.norm.weight": torch.zeros(3)}, tmp_path / "heads.pt")
    with pytest.raises(SavlaError, match=r"holds no aggregator\.\* weights"):
        load_spatial_encoder(tmp_path / "heads.pt")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "vggt.json").write_text(json.dumps({"depth": 2, "widht": 3}))
    with pytest.raises(SavlaError, match="unknown config key 'vggt.widht'"):
        load_spatial_encoder(tmp_path / "bad")


# ------------------------------------------------------------------ RoPE
def test_rope_scores_depend_only_on_relative_position() -> None:
    g = torch.Generator().manual_seed(0)
    q, k = torch.randn(1, 1, 2, 16, generator=g), torch.randn(1, 1, 2, 16, generator=g)
    pos = torch.tensor([[[2, 5], [7, 1]]])  # (B, T, 2) rows and columns
    shifted = pos + torch.tensor([3, 4])

    def score(p: torch.Tensor) -> torch.Tensor:
        return (rope_2d(q, p, 100.0)[..., 0, :] * rope_2d(k, p, 100.0)[..., 1, :]).sum()

    torch.testing.assert_close(score(pos), score(shifted), rtol=1e-5, atol=1e-5)
    assert not torch.allclose(score(pos), score(torch.tensor([[[2, 5], [7, 2]]])))
    torch.testing.assert_close(rope_2d(q, torch.zeros(1, 2, 2, dtype=torch.long), 100.0), q)  # position 0: identity


def test_special_tokens_sit_at_position_zero() -> None:
    pos = patch_positions(2, 2, 3, num_special=3, device=torch.device("cpu"))
    assert pos.shape == (2, 3 + 6, 2)
    assert pos[0, :3].eq(0).all() and pos[0, 3].tolist() == [1, 1] and pos[0, -1].tolist() == [2, 3]


# ------------------------------------------------------------------ policy
def test_policy_with_fusion_runs_on_vggt_tokens(folder: Path) -> None:
    torch.manual_seed(0)
    policy = FlowMatchingPolicy(tiny_config(fusion="on", spatial_checkpoint=str(folder)))
    assert isinstance(policy.spatial, VGGTSpatialEncoder)
    assert policy.spatial_hw == (IMG // 8, IMG // 8)
    batch = policy.preprocess(fake_obs(2))
    prefix = policy.encode_prefix(batch)
    n_vis = policy.backbone.grid_hw[0] * policy.backbone.grid_hw[1]
    n_lang = prefix.tokens.shape[1] - 2 * n_vis - 2 * 3 - 1
    assert prefix.tokens.shape[0] == 2 and 0 < n_lang <= policy.cfg.max_lang_tokens
    assert torch.isfinite(prefix.tokens).all()
    assert not any(k.startswith("spatial.") for k in policy.saved_state_dict())
    grid, glob = policy.spatial_tokens(batch["images"])
    assert grid.shape == (2, 2, 16, 64) and glob.shape == (2, 2, 3, 64)


def test_fused_vggt_policy_checkpoint_carries_small_weights_and_references_large_ones(
        tmp_path: Path, folder: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from savla.models.checkpoint import load_policy, save_policy
    from savla.models.spatial import source

    torch.manual_seed(0)
    policy = FlowMatchingPolicy(tiny_config(fusion="on", spatial_checkpoint=str(folder))).eval()
    obs, noise = fake_obs(2), torch.randn(2, 8, 7)
    expected = policy.act(obs, noise=noise)
    save_policy(policy, tmp_path / "small")
    assert sorted(p.name for p in (tmp_path / "small" / "spatial").iterdir()) == ["model.safetensors", "vggt.json"]
    monkeypatch.setattr(source, "EMBED_MAX_BYTES", 0)
    save_policy(policy, tmp_path / "large")
    assert not (tmp_path / "large" / "spatial").exists()

    small = load_policy(tmp_path / "small")
    assert isinstance(small.spatial, VGGTSpatialEncoder)
    torch.testing.assert_close(torch.from_numpy(small.act(obs, noise=noise)), torch.from_numpy(expected), rtol=0, atol=0)
    torch.testing.assert_close(torch.from_numpy(load_policy(tmp_path / "large").act(obs, noise=noise)),
                               torch.from_numpy(expected), rtol=0, atol=0)
    write_folder(folder, full_checkpoint(random_aggregator(seed=1)))  # other weights under the same path
    torch.testing.assert_close(torch.from_numpy(load_policy(tmp_path / "small").act(obs, noise=noise)),
                               torch.from_numpy(expected), rtol=0, atol=0)
    with pytest.raises(SavlaError, match=r"model\.pt' does not match the hash"):
        load_policy(tmp_path / "large")
