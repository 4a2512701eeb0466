"""VGGT's aggregator (Wang et al., CVPR 2025), rebuilt so a real ``model.pt`` loads into it strictly.

VGGT-1B is a DINOv2 ViT-L/14 (with 4 registers) patch embedding followed by 24 pairs of frame-wise
and global attention blocks (1024 wide, 16 heads, QK-norm, 2D RoPE, LayerScale). Each view gets a
camera token and 4 register tokens, the first view its own set (index 0 of ``camera_token`` /
``register_token``), the others a shared set (index 1). The output of layer ``i`` is the frame
block's and the global block's output concatenated, ``2 * embed_dim`` channels, with the patch
tokens after ``patch_start_idx = 1 + num_register_tokens``; VGGT's heads read exactly that.

Module and parameter names follow the released checkpoint (``aggregator.*`` keys), so no key
renaming is needed; :class:`VGGTConfig` defaults are VGGT-1B's sizes. The policy uses the
aggregator through :class:`VGGTSpatialEncoder`, which returns :class:`SpatialTokens`::

    enc = load_vggt_encoder("weights/vggt")          # folder: model.pt (+ optional vggt.json)
    tok = enc(images)                                 # (B, V, 3, H, W) in [0, 1]
    tok.grid                                          # (B, V, N, 2 * embed_dim)
"""

from __future__ import annotations

import json
import math
import pickle
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
import torch.nn.functional as F
from safetensors import SafetensorError
from safetensors.torch import load_file
from torch import Tensor, nn

from savla.config import from_dict
from savla.errors import SavlaError
from savla.models.spatial.encoder import SpatialTokens
from savla.utils.weights import check_state_dict

# VGGT normalises [0, 1] images with the ImageNet statistics inside the aggregator.
_RGB_MEAN = (0.485, 0.456, 0.406)
_RGB_STD = (0.229, 0.224, 0.225)

WEIGHT_FILES = ("model.pt", "model.safetensors")  # looked for, in this order, in a VGGT folder
SIZES_FILE = "vggt.json"  # optional VGGTConfig fields beside the weights
_WEIGHT_SUFFIXES = (".pt", ".pth", ".bin", ".safetensors")


@dataclass
class VGGTConfig:
    """Sizes of the aggregator (defaults: VGGT-1B) and how the wrapper feeds and reads it."""

    img_size: int = 518
    """Training resolution; sets the DINOv2 positional table to ``(img_size / patch_size)^2 + 1``
    entries (other sizes interpolate it, as DINOv2 does)."""
    patch_size: int = 14
    """Patch side in pixels (DINOv2 ViT-L/14)."""
    embed_dim: int = 1024
    """Token width C of patch embedding and aggregator blocks; outputs have 2C channels."""
    depth: int = 24
    """Number of frame blocks (and of global blocks)."""
    num_heads: int = 16
    """Heads of the frame/global blocks; ``embed_dim / num_heads`` must be a multiple of 4 (2D RoPE)."""
    mlp_ratio: float = 4.0
    """Hidden width of every block's MLP as a multiple of ``embed_dim``."""
    num_register_tokens: int = 4
    """R: register tokens per view, in the aggregator and in the DINOv2 patch embedding."""
    patch_embed: Literal["dinov2", "conv"] = "dinov2"
    """``dinov2``: a DINOv2 ViT with registers (VGGT-1B); ``conv``: one patch convolution only."""
    dino_depth: int = 24
    """Blocks of the DINOv2 patch embedding (ViT-L: 24)."""
    dino_heads: int = 16
    """Heads of the DINOv2 patch embedding (ViT-L: 16)."""
    qk_norm: bool = True
    """LayerNorm of queries and keys per head in the aggregator blocks."""
    rope_freq: float = 100.0
    """Base frequency of the 2D rotary embedding; <= 0 disables it."""
    resize_width: int = 518
    """Wrapper: images are resized to this width (height keeps the aspect ratio, rounded to a
    multiple of ``patch_size``, centre-cropped to at most this width), as VGGT's own preprocessing."""
    layer: int = -1
    """Wrapper: which aggregator layer's output becomes the tokens (-1: the last)."""

    def __post_init__(self) -> None:
        for name in ("img_size", "patch_size", "embed_dim", "depth", "num_heads", "dino_depth", "dino_heads", "resize_width"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.img_size % self.patch_size or self.resize_width % self.patch_size:
            raise ValueError(f"img_size ({self.img_size}) and resize_width ({self.resize_width}) must be multiples of patch_size ({self.patch_size})")
        if self.embed_dim % self.num_heads or (self.embed_dim // self.num_heads) % 4:
            raise ValueError(f"embed_dim ({self.embed_dim}) / num_heads ({self.num_heads}) must be a whole multiple of 4")
        if self.patch_embed == "dinov2" and self.embed_dim % self.dino_heads:
            raise ValueError(f"embed_dim ({self.embed_dim}) must be divisible by dino_heads ({self.dino_heads})")
        if self.patch_embed not in ("dinov2", "conv"):
            raise ValueError(f"patch_embed must be dinov2 or conv, got {self.patch_embed!r}")
        if self.mlp_ratio <= 0 or self.num_register_tokens < 0:
            raise ValueError("mlp_ratio must be > 0 and num_register_tokens >= 0")
        if not -self.depth <= self.layer < self.depth:
            raise ValueError(f"layer must be in [-{self.depth}, {self.depth}), got {self.layer}")

    @property
    def patch_start_idx(self) -> int:
        """Index of the first patch token: after the camera token and the registers."""
        return 1 + self.num_register_tokens


# ---------------------------------------------------------------------------------------------
# 2D rotary position embedding
# ---------------------------------------------------------------------------------------------
def patch_positions(n: int, gh: int, gw: int, num_special: int, device: torch.device) -> Tensor:
    """(row, col) of every token, (n, num_special + gh * gw, 2): patches at 1-based grid cells,
    special tokens at (0, 0) so that they carry no position."""
    ys, xs = torch.meshgrid(torch.arange(gh, device=device), torch.arange(gw, device=device), indexing="ij")
    grid = torch.stack([ys, xs], dim=-1).view(gh * gw, 2) + 1  # row-major, like the patch order
    pos = torch.cat([torch.zeros(num_special, 2, dtype=grid.dtype, device=device), grid])
    return pos.expand(n, -1, -1)


def _rotate_half(x: Tensor) -> Tensor:
    a, b = x.chunk(2, dim=-1)
    return torch.cat([-b, a], dim=-1)


def _rope_1d(x: Tensor, pos: Tensor, freq: float) -> Tensor:
    """Rotate x (B, h, T, d) by angles ``pos * freq^(-2i/d)``; the two halves of d share a frequency."""
    d = x.shape[-1]
    inv = freq ** (-torch.arange(0, d, 2, device=x.device, dtype=torch.float32) / d)  # (d/2,)
    ang = pos.to(torch.float32)[..., None] * inv  # (B, T, d/2)
    ang = torch.cat([ang, ang], dim=-1)[:, None].to(x.dtype)  # (B, 1, T, d)
    return x * ang.cos() + _rotate_half(x) * ang.sin()


def rope_2d(x: Tensor, pos: Tensor, freq: float) -> Tensor:
    """2D RoPE: the first half of each head's channels encodes the row, the second the column.
    x (B, h, T, d), pos (B, T, 2) integer (row, col)."""
    rows, cols = x.chunk(2, dim=-1)
    return torch.cat([_rope_1d(rows, pos[..., 0], freq), _rope_1d(cols, pos[..., 1], freq)], dim=-1)


# ---------------------------------------------------------------------------------------------
# Blocks (DINOv2 layout: norm1, attn.{qkv, q_norm, k_norm, proj}, ls1, norm2, mlp.{fc1, fc2}, ls2)
# ---------------------------------------------------------------------------------------------
class LayerScale(nn.Module):
    """Per-channel residual scale ``gamma``."""

    def __init__(self, dim: int, init: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Attention(nn.Module):
    """Multi-head self-attention, optional per-head QK LayerNorm and 2D RoPE on q and k."""

    def __init__(self, dim: int, heads: int, qk_norm: bool, rope_freq: float) -> None:
        super().__init__()
        self.heads, self.head_dim, self.rope_freq = heads, dim // heads, rope_freq
        self.qkv = nn.Linear(dim, 3 * dim)
        self.q_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, pos: Tensor | None = None) -> Tensor:
        b, t, c = x.shape
        qkv = self.qkv(x).view(b, t, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)  # (3, B, h, T, d)
        q, k, v = qkv.unbind(0)
        q, k = self.q_norm(q), self.k_norm(k)
        if pos is not None and self.rope_freq > 0:
            q, k = rope_2d(q, pos, self.rope_freq), rope_2d(k, pos, self.rope_freq)
        out = F.scaled_dot_product_attention(q, k, v)  # (B, h, T, d)
        return self.proj(out.transpose(1, 2).reshape(b, t, c))


class Block(nn.Module):
    """Pre-norm transformer block with LayerScale on both residual branches."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, *, qk_norm: bool, rope_freq: float, eps: float, ls_init: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = Attention(dim, heads, qk_norm, rope_freq)
        self.ls1 = LayerScale(dim, ls_init)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, ls_init)

    def forward(self, x: Tensor, pos: Tensor | None = None) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), pos))
        return x + self.ls2(self.mlp(self.norm2(x)))


# ---------------------------------------------------------------------------------------------
# Patch embeddings
# ---------------------------------------------------------------------------------------------
class ConvPatchEmbed(nn.Module):
    """One strided convolution: images (N, 3, H, W) -> patch tokens (N, gh * gw, C)."""

    def __init__(self, patch: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoV2PatchEmbed(nn.Module):
    """DINOv2 ViT with registers; its normalised patch tokens are the aggregator's input."""

    def __init__(self, cfg: VGGTConfig) -> None:
        super().__init__()
        c, r = cfg.embed_dim, cfg.num_register_tokens
        self.patch = cfg.patch_size
        self.num_registers = r
        grid = cfg.img_size // cfg.patch_size
        self.patch_embed = ConvPatchEmbed(cfg.patch_size, c)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, c))
        self.pos_embed = nn.Parameter(nn.init.trunc_normal_(torch.empty(1, grid * grid + 1, c), std=0.02))  # cls + patch grid
        self.register_tokens = nn.Parameter(torch.zeros(1, r, c)) if r else None
        self.blocks = nn.ModuleList(
            Block(c, cfg.dino_heads, cfg.mlp_ratio, qk_norm=False, rope_freq=0.0, eps=1e-6, ls_init=1.0) for _ in range(cfg.dino_depth)
        )
        self.norm = nn.LayerNorm(c, eps=1e-6)
        self.mask_token = nn.Parameter(torch.zeros(1, c))  # used by DINOv2 training only; kept for the key layout

    def _pos(self, gh: int, gw: int) -> Tensor:
        """Positional table for a gh x gw grid: the stored square table, bicubically resized."""
        pos = self.pos_embed
        m = math.isqrt(pos.shape[1] - 1)
        if (gh, gw) == (m, m):
            return pos
        grid = pos[:, 1:].float().reshape(1, m, m, -1).permute(0, 3, 1, 2)  # (1, C, m, m)
        grid = F.interpolate(grid, size=(gh, gw), mode="bicubic", antialias=True)
        grid = grid.permute(0, 2, 3, 1).reshape(1, gh * gw, -1)
        return torch.cat([pos[:, :1], grid.to(pos.dtype)], dim=1)

    def forward(self, x: Tensor) -> Tensor:
        """Images (N, 3, H, W), normalised -> patch tokens (N, gh * gw, C) after the final norm."""
        gh, gw = x.shape[-2] // self.patch, x.shape[-1] // self.patch
        t = self.patch_embed(x)  # (N, gh*gw, C)
        t = torch.cat([self.cls_token.expand(t.shape[0], -1, -1), t], dim=1) + self._pos(gh, gw)
        if self.register_tokens is not None:
            t = torch.cat([t[:, :1], self.register_tokens.expand(t.shape[0], -1, -1), t[:, 1:]], dim=1)
        for blk in self.blocks:
            t = blk(t)
        return self.norm(t)[:, 1 + self.num_registers :]


# ---------------------------------------------------------------------------------------------
# The aggregator
# ---------------------------------------------------------------------------------------------
def _per_view(token: Tensor, b: int, v: int) -> Tensor:
    """(1, 2, n, C) first-view / other-view tokens -> (B * V, n, C), view 0 gets index 0."""
    first = token[:, :1].expand(b, 1, -1, -1)
    others = token[:, 1:].expand(b, v - 1, -1, -1)
    return torch.cat([first, others], dim=1).flatten(0, 1)


class VGGTAggregator(nn.Module):
    """Alternating frame-wise / global attention over V views; parameter names as in VGGT."""

    def __init__(self, cfg: VGGTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c = cfg.embed_dim
        self.patch_embed: nn.Module = DinoV2PatchEmbed(cfg) if cfg.patch_embed == "dinov2" else ConvPatchEmbed(cfg.patch_size, c)

        def block() -> Block:
            return Block(c, cfg.num_heads, cfg.mlp_ratio, qk_norm=cfg.qk_norm, rope_freq=cfg.rope_freq, eps=1e-5, ls_init=0.01)

        self.frame_blocks = nn.ModuleList(block() for _ in range(cfg.depth))
        self.global_blocks = nn.ModuleList(block() for _ in range(cfg.depth))
        # index 0: the first view, 1: every other view. (Initialisers avoid normal_, which is slow
        # to set up on the meta device used to inspect the full-size layout.)
        self.camera_token = nn.Parameter(nn.init.trunc_normal_(torch.empty(1, 2, 1, c), std=1e-6))
        self.register_token = nn.Parameter(nn.init.trunc_normal_(torch.empty(1, 2, cfg.num_register_tokens, c), std=1e-6))
        self.patch_start_idx = cfg.patch_start_idx
        self.register_buffer("rgb_mean", torch.tensor(_RGB_MEAN).view(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("rgb_std", torch.tensor(_RGB_STD).view(1, 1, 3, 1, 1), persistent=False)

    def forward(self, images: Tensor, layers: Sequence[int] | None = None) -> list[Tensor]:
        """images (B, V, 3, H, W) in [0, 1], H and W multiples of ``patch_size`` -> the outputs of
        ``layers`` (default all), each (B, V, P, 2C): frame and global block outputs concatenated,
        P = patch_start_idx + (H / patch) * (W / patch). Stops after the last layer asked for."""
        b, v, _, h, w = images.shape
        p = self.cfg.patch_size
        if h % p or w % p:
            raise ValueError(f"image size {h}x{w} must be a multiple of the patch size {p}")
        layers = range(self.cfg.depth) if layers is None else layers
        if not layers or any(not -self.cfg.depth <= i < self.cfg.depth for i in layers):
            raise ValueError(f"layers must be a non-empty list of indices in [-{self.cfg.depth}, {self.cfg.depth}), got {list(layers)}")
        wanted = sorted({i % self.cfg.depth for i in layers})
        x = ((images - self.rgb_mean) / self.rgb_std).flatten(0, 1)  # (B*V, 3, H, W)
        patches = self.patch_embed(x)  # (B*V, N, C)
        special = [_per_view(self.camera_token, b, v), _per_view(self.register_token, b, v)]
        tokens = torch.cat([*special, patches], dim=1)  # (B*V, P, C)
        n_tok, c = tokens.shape[1:]
        pos = patch_positions(b * v, h // p, w // p, self.patch_start_idx, images.device)  # (B*V, P, 2)
        pos_global = pos.reshape(b, v * n_tok, 2)
        outs: list[Tensor] = []
        for i in range(wanted[-1] + 1):
            tokens = self.frame_blocks[i](tokens.reshape(b * v, n_tok, c), pos)  # within each view
            frame_out = tokens.view(b, v, n_tok, c)
            tokens = self.global_blocks[i](tokens.reshape(b, v * n_tok, c), pos_global)  # across views
            if i in wanted:
                outs.append(torch.cat([frame_out, tokens.view(b, v, n_tok, c)], dim=-1))  # (B, V, P, 2C)
        return outs


class VGGTSpatialEncoder(nn.Module):
    """A frozen VGGT aggregator behind the policy's spatial-encoder interface."""

    def __init__(self, cfg: VGGTConfig, aggregator: VGGTAggregator | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.aggregator = aggregator if aggregator is not None else VGGTAggregator(cfg)
        self.out_dim = 2 * cfg.embed_dim

    def resize(self, images: Tensor) -> Tensor:
        """(B, V, 3, H, W) -> (B, V, 3, H', W'), as VGGT's "crop" preprocessing: width to
        ``resize_width``, height by the aspect ratio rounded to a multiple of the patch, bicubic with
        antialiasing (PIL's kernel), then a centre crop of the height to at most the width."""
        b, v, _, h, w = images.shape
        p, wt = self.cfg.patch_size, self.cfg.resize_width
        ht = max(p, round(h * wt / w / p) * p)
        if (ht, wt) == (h, w):
            return images
        x = F.interpolate(images.flatten(0, 1), size=(ht, wt), mode="bicubic", antialias=True).clamp(0.0, 1.0)
        if ht > wt:
            top = (ht - wt) // 2
            x = x[..., top : top + wt, :]
        return x.view(b, v, 3, *x.shape[-2:])

    def forward(self, images: Tensor) -> SpatialTokens:
        """images (B, V, 3, H, W) float in [0, 1] -> grid (B, V, N, 2C), glob (B, V, 1 + R, 2C)."""
        if images.dim() != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be (B, V, 3, H, W), got {tuple(images.shape)}")
        x = self.resize(images.float())
        (out,) = self.aggregator(x, layers=[self.cfg.layer])  # (B, V, P, 2C)
        s, p = self.aggregator.patch_start_idx, self.cfg.patch_size
        return SpatialTokens(grid=out[:, :, s:], glob=out[:, :, :s], grid_hw=(x.shape[-2] // p, x.shape[-1] // p))


# ---------------------------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------------------------
def is_vggt_path(path: str | Path) -> bool:
    """True for a weights file (``*.pt``, ``*.pth``, ``*.bin``, ``*.safetensors``) or a folder with
    ``model.pt`` or ``vggt.json``; savla's own spatial checkpoints are folders without either."""
    path = Path(path)
    if path.is_dir():
        return (path / "model.pt").is_file() or (path / SIZES_FILE).is_file()
    return path.suffix in _WEIGHT_SUFFIXES


def _freeze(module: nn.Module) -> nn.Module:
    module.eval()
    module.requires_grad_(False)
    return module


def _read_weights(path: Path) -> Mapping[str, Any]:
    if not path.is_file():
        raise SavlaError(f"VGGT weights '{path}' not found; pass the path of a local model.pt (e.g. from facebook/VGGT-1B)")
    try:
        if path.suffix == ".safetensors":
            return load_file(str(path))
        return torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, zipfile.BadZipFile, SafetensorError, RuntimeError, EOFError, OSError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0][:120] if str(exc).strip() else type(exc).__name__
        raise SavlaError(f"VGGT weights '{path}' are corrupt or not a torch state dict ({first}); download model.pt again") from None


def aggregator_state(obj: Any, where: str) -> dict[str, Tensor]:
    """The aggregator's tensors of a loaded checkpoint, without the ``aggregator.`` prefix.

    Accepts the full VGGT state dict (``aggregator.*`` beside ``camera_head.*``, ``depth_head.*``,
    ...), one nested under ``model`` or ``state_dict``, with or without a ``module.`` prefix, or
    an aggregator's own state dict.
    """
    while isinstance(obj, Mapping) and any(isinstance(obj.get(k), Mapping) for k in ("model", "state_dict")):
        obj = next(obj[k] for k in ("model", "state_dict") if isinstance(obj.get(k), Mapping))
    if not isinstance(obj, Mapping) or not obj:
        raise SavlaError(f"{where} does not hold a state dict; pass VGGT's model.pt")
    state = {str(k): val for k, val in obj.items()}
    if all(k.startswith("module.") for k in state):
        state = {k[len("module."):]: val for k, val in state.items()}
    if any(k.startswith("aggregator.") for k in state):
        state = {k[len("aggregator."):]: val for k, val in state.items() if k.startswith("aggregator.")}
    elif "camera_token" not in state:
        raise SavlaError(f"{where} holds no aggregator.* weights (first keys {sorted(state)[:3]}); pass VGGT's model.pt")
    bad = [k for k, val in state.items() if not isinstance(val, Tensor)]
    if bad:
        raise SavlaError(f"{where}: entry aggregator.{bad[0]} is not a tensor; pass VGGT's model.pt")
    return state


def _config(sizes: Mapping[str, Any]) -> VGGTConfig:
    return from_dict(VGGTConfig, dict(sizes), prefix="vggt.")


def load_vggt_aggregator(path: str | Path, **sizes: Any) -> VGGTAggregator:
    """The aggregator of a local VGGT weights file, loaded strictly and frozen (eval, no grad).

    ``sizes`` are :class:`VGGTConfig` fields (default VGGT-1B); every aggregator tensor of the file
    must exist in the model with the same shape and vice versa. Other heads are ignored.
    """
    path = Path(path)
    cfg = _config(sizes)
    where = f"VGGT weights '{path}'"
    state = aggregator_state(_read_weights(path), where)
    model = VGGTAggregator(cfg)
    check_state_dict(model.state_dict(), state, where, f"set the sizes in {SIZES_FILE} (embed_dim, depth, num_heads, ...) to the checkpoint's")
    model.load_state_dict(state, strict=True)
    return _freeze(model)  # type: ignore[return-value]


def _folder_files(folder: Path) -> tuple[Path, dict[str, Any]]:
    weights = next((folder / f for f in WEIGHT_FILES if (folder / f).is_file()), folder / WEIGHT_FILES[0])
    sizes_path = folder / SIZES_FILE
    if not sizes_path.is_file():
        return weights, {}
    try:
        sizes = json.loads(sizes_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise SavlaError(f"'{sizes_path}' is not valid JSON; write the VGGTConfig sizes as one JSON object") from None
    if not isinstance(sizes, dict):
        raise SavlaError(f"'{sizes_path}' must hold one JSON object of VGGTConfig sizes")
    return weights, sizes


def load_vggt_encoder(path: str | Path, **overrides: Any) -> VGGTSpatialEncoder:
    """A frozen :class:`VGGTSpatialEncoder` from a weights file or a folder holding ``model.pt``
    and optionally ``vggt.json`` (VGGTConfig fields); ``overrides`` win over ``vggt.json``."""
    path = Path(path)
    weights, sizes = _folder_files(path) if path.is_dir() else (path, {})
    sizes.update(overrides)
    aggregator = load_vggt_aggregator(weights, **sizes)
    return _freeze(VGGTSpatialEncoder(aggregator.cfg, aggregator))  # type: ignore[return-value]
