"""The spatial encoder: a small multi-view VGGT-like transformer, frozen inside the policy.

Public API::

    enc = load_spatial_encoder("runs/spatial/default/checkpoint")   # frozen
    tok = enc(images)          # images (B, V, 3, H, W) in [0, 1]
    tok.grid                   # (B, V, N, D) one token per patch
    tok.glob                   # (B, V, G, D) camera + register tokens

    vggt = load_spatial_encoder("weights/vggt")    # a real VGGT model.pt (+ vggt.json), see vggt.py
"""

from savla.models.spatial.checkpoint import (
    freeze,
    load_spatial_encoder,
    load_spatial_pretrain_model,
    read_extra,
    save_spatial,
    write_spatial,
)
from savla.models.spatial.config import SpatialEncoderConfig, SpatialHeadsConfig
from savla.models.spatial.encoder import SpatialEncoder, SpatialTokens
from savla.models.spatial.heads import SpatialPredictions, SpatialPretrainModel
from savla.models.spatial.losses import SpatialTargets, spatial_losses
from savla.models.spatial.vggt import (
    VGGTAggregator,
    VGGTConfig,
    VGGTSpatialEncoder,
    load_vggt_aggregator,
    load_vggt_encoder,
)

__all__ = [
    "SpatialEncoder",
    "SpatialEncoderConfig",
    "SpatialHeadsConfig",
    "SpatialPredictions",
    "SpatialPretrainModel",
    "SpatialTargets",
    "SpatialTokens",
    "VGGTAggregator",
    "VGGTConfig",
    "VGGTSpatialEncoder",
    "freeze",
    "load_spatial_encoder",
    "load_spatial_pretrain_model",
    "load_vggt_aggregator",
    "load_vggt_encoder",
    "read_extra",
    "save_spatial",
    "spatial_losses",
    "write_spatial",
]
