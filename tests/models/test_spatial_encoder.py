"""The spatial encoder: shapes, where views mix, checkpoints (zero tolerance), freezing, geometry."""

from __future__ import annotations

import json
import math

import pytest
import torch

from savla.errors import SavlaError
from savla.models.spatial import (
    SpatialEncoder,
    SpatialEncoderConfig,
    SpatialHeadsConfig,
    SpatialPretrainModel,
    load_spatial_encoder,
    load_spatial_pretrain_model,
    save_spatial,
)
from savla.models.spatial.geometry import (
    pointmap_in_first_view,
    rotation_angle,
    rotation_from_6d,
    rotation_to_6d,
    unproject,
)

TINY = dict(dim=32, depth=2, heads=2, num_registers=2)


def _encoder(**kw) -> SpatialEncoder:
    torch.manual_seed(0)
    return SpatialEncoder(SpatialEncoderConfig(**{**TINY, **kw})).eval()


@pytest.mark.parametrize("views", [1, 2, 3])
@pytest.mark.parametrize("size", [64, 128])
def test_shapes(views, size):
    enc = _encoder(image_size=size)
    tok = enc(torch.rand(2, views, 3, size, size))
    g = size // 8
    assert tok.grid_hw == (g, g)
    assert tok.grid.shape == (2, views, g * g, enc.out_dim)
    assert tok.glob.shape == (2, views, 1 + 2, enc.out_dim)
    assert torch.isfinite(tok.grid).all()


def test_other_resolution_interpolates_positions():
    enc = _encoder(image_size=64)
    tok = enc(torch.rand(1, 2, 3, 128, 128))
    assert tok.grid.shape == (1, 2, 256, 32) and tok.grid_hw == (16, 16)


def test_bad_input_rejected():
    enc = _encoder()
    with pytest.raises(ValueError):
        enc(torch.rand(1, 4, 3, 64, 64))  # more views than max_views
    with pytest.raises(ValueError):
        enc(torch.rand(1, 2, 3, 60, 60))  # not divisible by the patch
    with pytest.raises(ValueError):
        SpatialEncoderConfig(dim=30, heads=4)


def test_views_mix_only_in_global_blocks():
    enc = _encoder()
    x = torch.rand(2, 2, 3, 64, 64)
    y = x.clone()
    y[:, 1] = torch.rand(2, 3, 64, 64)  # change view 2 only
    with torch.no_grad():
        a, b = enc(x), enc(y)
        a_local, b_local = enc(x, cross_view=False), enc(y, cross_view=False)
    # with the global blocks, view 1's tokens depend on view 2
    assert (a.grid[:, 0] - b.grid[:, 0]).abs().max() > 1e-3
    assert (a.glob[:, 0] - b.glob[:, 0]).abs().max() > 1e-3
    # without them, view 1 is bit-identical and view 2 still changes
    assert torch.equal(a_local.grid[:, 0], b_local.grid[:, 0])
    assert torch.equal(a_local.glob[:, 0], b_local.glob[:, 0])
    assert (a_local.grid[:, 1] - b_local.grid[:, 1]).abs().max() > 1e-3


def test_view_order_matters_through_reference_tokens():
    """View 0 gets its own camera/register tokens, so swapping views is not a mere permutation."""
    enc = _encoder()
    x = torch.rand(1, 2, 3, 64, 64)
    with torch.no_grad():
        a = enc(x)
        b = enc(x.flip(1))
    assert (a.grid[:, 0] - b.grid[:, 1]).abs().max() > 1e-4


def test_save_load_identical_and_frozen(tmp_path):
    torch.manual_seed(1)
    model = SpatialPretrainModel(SpatialEncoderConfig(**TINY), SpatialHeadsConfig(head_dim=16, hook_blocks=2))
    x = torch.rand(3, 2, 3, 64, 64)
    save_spatial(model, tmp_path / "ck")
    enc = load_spatial_encoder(tmp_path / "ck")
    model.eval()
    with torch.no_grad():
        want = model.encoder(x)
        got = enc(x)
    assert torch.equal(want.grid, got.grid) and torch.equal(want.glob, got.glob)
    assert not enc.training
    assert all(not p.requires_grad for p in enc.parameters())
    # heads come back too, bit-identical
    full = load_spatial_pretrain_model(tmp_path / "ck").eval()
    with torch.no_grad():
        p1, p2 = model(x), full(x)
    assert torch.equal(p1.log_depth, p2.log_depth) and torch.equal(p1.rel_rot, p2.rel_rot)


def test_encoder_only_checkpoint(tmp_path):
    enc = _encoder()
    save_spatial(enc, tmp_path / "enc")
    x = torch.rand(1, 2, 3, 64, 64)
    with torch.no_grad():
        assert torch.equal(enc(x).grid, load_spatial_encoder(tmp_path / "enc")(x).grid)
    with pytest.raises(SavlaError, match="heads"):
        load_spatial_pretrain_model(tmp_path / "enc")


def test_corrupt_or_missing_checkpoint(tmp_path):
    enc = _encoder()
    ck = save_spatial(enc, tmp_path / "ck")
    with pytest.raises(SavlaError):
        load_spatial_encoder(tmp_path / "missing")
    weights = ck / "model.safetensors"
    good = weights.read_bytes()
    weights.write_bytes(good[: len(good) // 2])  # truncated file
    with pytest.raises(SavlaError, match="corrupt"):
        load_spatial_encoder(ck)
    weights.write_bytes(b"not a safetensors file at all")
    with pytest.raises(SavlaError, match="corrupt"):
        load_spatial_encoder(ck)
    weights.write_bytes(good)
    (ck / "config.json").write_text("{ not json")
    with pytest.raises(SavlaError, match="config.json"):
        load_spatial_encoder(ck)


def test_strict_loading_rejects_other_architecture(tmp_path):
    ck = save_spatial(_encoder(), tmp_path / "ck")
    meta = json.loads((ck / "config.json").read_text())
    meta["encoder"]["depth"] = 3  # config no longer matches the stored tensors
    (ck / "config.json").write_text(json.dumps(meta))
    with pytest.raises(SavlaError, match="does not match"):
        load_spatial_encoder(ck)
    meta["encoder"]["depth"] = 2
    meta["encoder"]["dim"] = 64
    (ck / "config.json").write_text(json.dumps(meta))
    with pytest.raises(SavlaError):
        load_spatial_encoder(ck)


def test_pretrain_model_outputs():
    model = SpatialPretrainModel(SpatialEncoderConfig(**TINY), SpatialHeadsConfig(head_dim=16, hook_blocks=2))
    pred = model(torch.rand(2, 2, 3, 64, 64))
    assert pred.log_depth.shape == (2, 2, 64, 64)
    assert pred.points.shape == (2, 2, 64, 64, 3)
    assert pred.rel_rot.shape == (2, 2, 3, 3) and pred.rel_trans.shape == (2, 2, 3)
    eye = torch.eye(3).expand(2, 2, 3, 3)
    assert torch.allclose(pred.rel_rot @ pred.rel_rot.transpose(-1, -2), eye, atol=1e-5)


# ------------------------------------------------------------------------------------ geometry


def _rot_z(deg: float) -> torch.Tensor:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def test_6d_round_trip_and_angle():
    r = _rot_z(30.0)
    assert torch.allclose(rotation_from_6d(rotation_to_6d(r)), r, atol=1e-12)
    assert math.isclose(float(rotation_angle(r, torch.eye(3, dtype=torch.float64))), math.radians(30.0), rel_tol=1e-6)


def test_unproject_centre_and_pointmap_frames():
    k = torch.tensor([[10.0, 0.0, 2.0], [0.0, 10.0, 2.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    depth = torch.full((4, 4), 2.0, dtype=torch.float64)
    p = unproject(depth, k)  # pixel (1, 1) has centre (1.5, 1.5): x = (1.5 - 2) / 10 * 2
    assert torch.allclose(p[1, 1], torch.tensor([-0.1, -0.1, 2.0], dtype=torch.float64))
    # view 1 is view 0 moved 1 m along world x: its points in view 0's frame shift by +1 in x
    t0 = torch.eye(4, dtype=torch.float64)
    t1 = torch.eye(4, dtype=torch.float64)
    t1[0, 3] = 1.0
    pm = pointmap_in_first_view(depth.expand(1, 2, 4, 4), k.expand(1, 2, 3, 3), torch.stack([t0, t1])[None])
    assert torch.allclose(pm[0, 1] - pm[0, 0], torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64).expand(4, 4, 3))
