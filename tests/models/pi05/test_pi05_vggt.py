"""VGGT tokens through savla's VGGT loader into pi0.5's Spatial Token Fusion."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from pi05_required import require_pi05

require_pi05()

from conftest import VIEWS, fake_obs, make_policy  # noqa: E402
from lerobot.policies.pi05.modeling_pi05 import get_gemma_config  # noqa: E402

from savla.models.fusion import SpatialTokenFusion  # noqa: E402
from savla.models.checkpoint import load_policy, save_policy  # noqa: E402
from savla.models.spatial import VGGTAggregator, VGGTConfig, VGGTSpatialEncoder  # noqa: E402

SIZES = {"img_size": 32, "patch_size": 8, "embed_dim": 16, "depth": 2, "num_heads": 2, "num_register_tokens": 4,
         "dino_depth": 1, "dino_heads": 2, "resize_width": 32}


def _vggt_folder(tmp_path: Path) -> Path:
    """A VGGT-layout model.pt (aggregator.* beside heads) with vggt.json sizes, as a user's download."""
    torch.manual_seed(0)
    agg = VGGTAggregator(VGGTConfig(**SIZES))
    state = {f"aggregator.{k}": torch.randn_like(v) * 0.3 for k, v in agg.state_dict().items()}
    state["camera_head.trunk.0.norm1.weight"] = torch.ones(4)  # VGGT's other heads: ignored by the loader
    folder = tmp_path / "vggt"
    folder.mkdir()
    torch.save(state, folder / "model.pt")
    (folder / "vggt.json").write_text(json.dumps(SIZES))
    return folder


def test_vggt_last_layer_tokens_feed_the_fusion(tmp_path: Path) -> None:
    pol = make_policy(fusion="on", spatial_checkpoint=str(_vggt_folder(tmp_path)))
    assert isinstance(pol.spatial, VGGTSpatialEncoder) and pol.spatial.cfg.layer == -1
    batch = pol.preprocess(fake_obs(2))
    grid, glob = pol.spatial_tokens(batch["images"])
    assert grid.shape == (2, len(VIEWS), 16, 2 * 16)  # 4x4 patches, frame + global halves of the last layer
    assert glob.shape == (2, len(VIEWS), 1 + 4, 2 * 16)  # camera + register tokens
    embs, mask = pol.prefix_embeddings(batch)
    assert embs.shape[1] == len(VIEWS) * (16 + 5) + pol.cfg.max_lang_tokens
    with torch.no_grad():
        pol.fusion.gate.fill_(1.0)  # open the gate: the image tokens now read the VGGT grid
    base = pol.prefix_embeddings(batch)[0]
    moved = pol.prefix_embeddings({**batch, "spatial_grid": grid + 1.0, "spatial_glob": glob})[0]
    n = 16  # SigLIP tokens of the first view
    assert not torch.allclose(base[:, :n], moved[:, :n]) and torch.equal(base[:, -pol.cfg.max_lang_tokens:],
                                                                           moved[:, -pol.cfg.max_lang_tokens:])

    batch["actions"] = torch.rand(2, pol.cfg.horizon, 7) * 2 - 1
    pol.loss(batch)[0].backward()
    assert pol.fusion.grid_proj.weight.grad is not None and pol.fusion.global_proj.weight.grad is not None
    assert all(p.grad is None and not p.requires_grad for p in pol.spatial.parameters())  # frozen, read-only


def test_fused_policy_round_trips_with_its_vggt_encoder(tmp_path: Path) -> None:
    pol = make_policy(seed=3, fusion="on", spatial_checkpoint=str(_vggt_folder(tmp_path))).eval()
    save_policy(pol, tmp_path / "ckpt")
    back = load_policy(tmp_path / "ckpt")
    noise = torch.randn(2, pol.cfg.horizon, 7, generator=torch.Generator().manual_seed(0))
    obs = fake_obs(2)
    assert (back.act(obs, noise=noise) == pol.act(obs, noise=noise)).all()
    assert all(torch.equal(a, b) for a, b in zip(pol.spatial.state_dict().values(), back.spatial.state_dict().values()))


def test_vggt_1b_tokens_fit_pi05s_fusion_at_224_px() -> None:
    width = get_gemma_config("gemma_2b").width  # PaliGemma's token width (2048)
    with torch.device("meta"):  # VGGT-1B and a 2048-wide fusion, shapes only, no memory
        enc = VGGTSpatialEncoder(VGGTConfig(resize_width=224))
        tok = enc(torch.zeros(1, 2, 3, 224, 224))
        fusion = SpatialTokenFusion(width, tok.grid.shape[-1], heads=8, max_views=2)
        fused = fusion(torch.zeros(1, 2 * 256, width), tok.grid, tok.grid_hw)
        glob = fusion.global_tokens(tok.glob)
    assert tok.grid.shape == (1, 2, 256, 2048) and tok.grid_hw == (16, 16)  # 224 / 14 = 16 patches a side
    assert tok.glob.shape == (1, 2, 5, 2048)  # camera + 4 registers
    assert fused.shape == (1, 512, width) and glob.shape == (1, 10, width)
