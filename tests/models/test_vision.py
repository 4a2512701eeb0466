"""Visual backbones: the frozen pretrained EfficientNet-Lite0 and the tiny ViT."""

from __future__ import annotations

import pytest
import torch

from savla.errors import SavlaError
from savla.models.vision import EfficientNetLite0Features, TinyViT
from policy_helpers import fake_obs, tiny_policy


@pytest.mark.parametrize(("stride", "grid", "channels"), [(8, 8, 40), (16, 4, 112)])
def test_efficientnet_grid_at_64px(stride: int, grid: int, channels: int) -> None:
    net = EfficientNetLite0Features(64, stride)
    images = torch.randint(0, 256, (2, 2, 3, 64, 64), dtype=torch.uint8)
    out = net(images)
    assert out.shape == (2, 2, grid * grid, channels)
    assert net.grid_hw == (grid, grid) and net.out_dim == channels
    # ImageNet weights are loaded: the stem is not at its random init, and uint8 == float input
    torch.testing.assert_close(out, net(images.float() / 255.0))
    assert out.abs().mean() > 0


def test_efficientnet_is_frozen_even_in_train_mode() -> None:
    net = EfficientNetLite0Features(32, 16)
    net.train()
    assert not net.training and not any(p.requires_grad for p in net.parameters())
    x = torch.rand(1, 1, 3, 32, 32)
    torch.testing.assert_close(net(x), net(x))  # BatchNorm running stats untouched


def test_policy_with_efficientnet_trains_only_projections() -> None:
    policy = tiny_policy(vision="efficientnet")
    batch = policy.preprocess(fake_obs(2))
    batch["actions"] = torch.randn(2, 8, 7)
    loss, _ = policy.loss(batch)
    loss.backward()
    assert all(p.grad is None for p in policy.backbone.parameters())
    assert all(p.grad is None for p in policy.language.parameters())
    assert policy.vis_proj.weight.grad is not None
    sft_ids = {id(p) for p in policy.sft_parameters()}
    assert all(id(p) not in sft_ids for p in policy.backbone.parameters())
    assert id(policy.vis_proj.weight) in sft_ids


def test_cached_features_give_the_same_prefix() -> None:
    policy = tiny_policy(vision="efficientnet").eval()
    batch = policy.preprocess(fake_obs(2))
    with torch.no_grad():
        direct = policy.encode_prefix(batch)
        cached = policy.encode_prefix({**batch, "vision_feats": policy.backbone_features(batch["images"]), "images": None})
    assert torch.equal(direct.tokens, cached.tokens)


def test_vit_shapes_and_bad_patch() -> None:
    vit = TinyViT(32, patch=8, width=16, depth=1, heads=2)
    assert vit(torch.rand(3, 2, 3, 32, 32)).shape == (3, 2, 16, 16)
    with pytest.raises(SavlaError):
        TinyViT(30, patch=8, width=16, depth=1, heads=2)
