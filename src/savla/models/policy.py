"""The pi0-style flow-matching VLA policy.

Prefix (computed once per observation): visual grid tokens of every view (frozen EfficientNet-Lite0
or a small ViT, projected), optionally fused with frozen spatial-encoder tokens (Spatial Token
Fusion) plus the projected global spatial tokens, frozen MiniLM token embeddings of the
instruction (projected) and one proprio token, mixed by a small transformer.

Action expert: predicts the flow velocity of noisy action chunks from the prefix. Flow matching
(pi0 convention): ``x_t = t * noise + (1 - t) * action``, target ``u = noise - action``,
``t ~ Beta(1.5, 1)`` scaled into (0.001, 1); sampling integrates from t = 1 (noise) to t = 0 with
K Euler steps ``x_{t-dt} = x_t - dt * v``.

In RL only the expert trains (:meth:`FlowMatchingPolicy.freeze_for_rl`); the prefix is frozen and
can be cached in the rollout buffer as a :class:`Prefix`.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from functools import lru_cache
from typing import TYPE_CHECKING, Any, ClassVar, Literal, NamedTuple, TypeVar

import numpy as np
import torch
from torch import Tensor, nn

from savla.config import check_choices
from savla.data.stats import NormMode, NormStats
from savla.errors import SavlaError
from savla.models.action_expert import ActionExpert, PrefixKV, PrefixRead
from savla.models.fusion import SpatialTokenFusion
from savla.models.language import MINILM_DIM, MiniLMEncoder
from savla.models.layers import SelfAttentionBlock
from savla.models.normalize import Normalizer, identity_stats
from savla.models.spatial import load_spatial_encoder
from savla.models.spatial.source import describe
from savla.models.vision import make_backbone, to_float_images

if TYPE_CHECKING:
    from savla.models.spatial.source import SpatialSource

log = logging.getLogger(__name__)

# Submodules never stored in model.safetensors: MiniLM comes from its package, the spatial encoder
# from its own folder (inside the policy checkpoint, see savla.models.spatial.source).
PRETRAINED_PREFIXES = ("language.", "spatial.")

PASS_PIXELS = 24 * 64 * 64  # image pixels per pass of the frozen encoders on a CPU (FlowMatchingPolicy._passes)


@dataclass
class PolicyConfig:
    """Architecture and flow-matching settings; saved as ``config.json`` in every checkpoint."""

    horizon: int = 8  # H: actions per predicted chunk
    n_exec: int = 5  # actions of each chunk the env executes before re-planning
    num_steps: int = 4  # K: Euler steps of the sampler (t = 1 -> 0)
    action_dim: int = 7  # A
    proprio_dim: int = 7
    image_size: int = 64  # square camera images, pixels
    views: list[str] = field(default_factory=lambda: ["agentview", "wrist"])  # observation keys, in order
    vision: Literal["efficientnet", "vit"] = "efficientnet"  # frozen pretrained CNN or trainable ViT
    vision_stride: int = 16  # EfficientNet feature stride (8 -> 8x8 grid, 16 -> 4x4 at 64 px)
    vit_patch: int = 16  # ViT patch size in pixels
    vit_width: int = 128
    vit_depth: int = 2
    width: int = 128  # D: token width of prefix transformer and expert
    heads: int = 4
    prefix_depth: int = 2  # prefix transformer blocks
    expert_depth: int = 3  # action expert blocks
    mlp_ratio: float = 4.0
    max_lang_tokens: int = 24  # instruction tokens kept (MiniLM wordpieces incl. [CLS]/[SEP])
    fusion: Literal["on", "off"] | bool = "off"  # Spatial Token Fusion (YAML `on`/`off` may arrive as bools)
    spatial_checkpoint: str | None = None  # frozen spatial encoder folder; required when fusion is on
    fusion_heads: int = 4
    flow_samples: int = 2  # S: flow times sampled per observation in the SFT loss (amortises the prefix)
    time_alpha: float = 1.5  # t ~ Beta(alpha, beta) scaled into (time_min, 1)
    time_beta: float = 1.0
    time_min: float = 0.001
    action_norm: NormMode = "quantile"  # how actions are normalised (see savla.data.stats)
    proprio_norm: NormMode = "mean_std"

    def __post_init__(self) -> None:
        if isinstance(self.fusion, bool):
            self.fusion = "on" if self.fusion else "off"
        if self.fusion not in ("on", "off"):
            raise ValueError(f"fusion must be on or off, got {self.fusion!r}")
        check_choices(self)  # vision, action_norm, proprio_norm
        if self.fusion == "on" and not self.spatial_checkpoint:
            raise ValueError("fusion on needs spatial_checkpoint (a folder written by `savla train spatial`)")
        for name in ("horizon", "n_exec", "num_steps", "action_dim", "proprio_dim", "image_size", "width", "heads",
                     "prefix_depth", "expert_depth", "max_lang_tokens", "flow_samples", "fusion_heads"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.n_exec > self.horizon:
            raise ValueError(f"n_exec ({self.n_exec}) cannot exceed horizon ({self.horizon})")
        if self.width % (2 * self.heads) or self.width % self.fusion_heads or self.width % 4:
            raise ValueError(f"width {self.width} must be divisible by 4, 2*heads and fusion_heads")
        if not self.views:
            raise ValueError("views must name at least one camera")
        if not 0.0 < self.time_min < 1.0:
            raise ValueError(f"time_min must be in (0, 1), got {self.time_min}")


class BatchRows:
    """Batch-row operations of a prefix record (a dataclass): every Tensor field has the batch axis
    first; any other field (a cache) is dropped by each operation and rebuilt on demand."""

    def _rows(self) -> dict[str, Tensor]:
        return {f.name: v for f in fields(self) if isinstance(v := getattr(self, f.name), Tensor)}  # type: ignore[arg-type]

    def __len__(self) -> int:
        return int(next(iter(self._rows().values())).shape[0])

    def detach(self: _Rows) -> _Rows:
        return type(self)(**{k: v.detach() for k, v in self._rows().items()})

    def index(self: _Rows, idx: Tensor | slice | Sequence[int] | int) -> _Rows:
        """Rows ``idx`` of the batch (an int keeps the batch axis)."""
        if isinstance(idx, int):
            idx = slice(idx, idx + 1)
        return type(self)(**{k: v[idx] for k, v in self._rows().items()})

    def to(self: _Rows, device: torch.device | str) -> _Rows:
        return type(self)(**{k: v.to(device) for k, v in self._rows().items()})

    @classmethod
    def cat(cls: type[_Rows], prefixes: Sequence[_Rows]) -> _Rows:
        """Concatenate along the batch axis (all prefixes come from one policy, so T agrees)."""
        if not prefixes:
            raise ValueError(f"{cls.__name__}.cat needs at least one prefix")
        rows = [p._rows() for p in prefixes]
        return cls(**{k: torch.cat([r[k] for r in rows]) for k in rows[0]})


_Rows = TypeVar("_Rows", bound=BatchRows)


@dataclass
class Prefix(BatchRows):
    """Prefix features of B observations: all the expert needs, cacheable in a rollout buffer."""

    tokens: Tensor  # (B, T, D) prefix transformer output
    mask: Tensor  # (B, T) bool, True = real token (language padding is False)
    pooled: Tensor  # (B, D) masked mean of tokens


class FlowDraws(NamedTuple):
    """The random part of a flow-matching loss: drawn once for a whole batch, so that a batch split
    into row shards (data-parallel SFT, :mod:`savla.train.sft_parallel`) trains on the same noise
    and flow times, in the same RNG order, as the unsplit batch."""

    noise: Tensor  # (B, S, H, A)
    t: Tensor  # (B, S) flow times

    def rows(self, rows: slice) -> FlowDraws:
        return FlowDraws(self.noise[rows], self.t[rows])


@lru_cache(maxsize=4)
def _shared_minilm(max_tokens: int) -> MiniLMEncoder:
    """One frozen MiniLM (and its per-instruction cache) per process, shared by all policies."""
    return MiniLMEncoder(max_tokens)


class FlowPolicyBase(nn.Module):
    """What every savla policy (this one, pi0.5) shares around its own prefix and expert: action
    and state normalisation, which weights are saved and trained, observation batching, ``act``.

    A subclass sets ``kind`` (the name checkpoints record, :mod:`savla.models.checkpoint`), ``cfg``
    (views, action/proprio dims and norms), ``spatial`` (or None) and implements
    ``frozen_pretrained_prefixes``, ``trainable_expert_parameters``, ``encode_prefix``, ``sample``
    and the ``device``, ``pooled_width`` and ``feature_width`` properties."""

    kind: ClassVar[str]
    bf16_prefix: ClassVar[bool] = False
    """True: ``encode_prefix`` takes ``bf16=True`` (the frozen prefix under bfloat16 autocast, for
    RL rollouts, ``rollout.prefix_precision``); False: the prefix always runs at its own precision."""
    cfg: Any
    spatial: nn.Module | None

    @property
    def pooled_width(self) -> int:
        """Width of ``Prefix.pooled``, what the value head reads (sizes it in RL, eval, resume)."""
        raise NotImplementedError

    @property
    def feature_width(self) -> int:
        """Width of the expert features ``expert_velocity`` returns, what learned noise heads read."""
        raise NotImplementedError

    def set_n_exec(self, n_exec: int) -> None:
        """Execute ``n_exec`` actions of each predicted chunk before the next decision (0: keep the
        checkpoint's ``n_exec``). How much of a chunk runs open-loop is a choice of deployment, not of
        the weights: the network predicts ``horizon`` actions either way, and fewer decisions per
        episode cost proportionally less inference (RL's ``rollout.n_exec``, evaluation's ``n_exec``)."""
        if n_exec < 0:
            raise SavlaError(f"n_exec must be >= 0 (0 = the checkpoint's {self.cfg.n_exec}), got {n_exec}")
        if n_exec > self.cfg.horizon:
            raise SavlaError(f"n_exec={n_exec} exceeds the policy's horizon of {self.cfg.horizon} actions per chunk; "
                             f"pick 1..{self.cfg.horizon} (0 = the checkpoint's {self.cfg.n_exec})")
        if n_exec:
            self.cfg.n_exec = n_exec

    def cache_instructions(self, instructions: list[str]) -> None:
        """Precompute whatever the prefix derives from instruction text alone (default: nothing)."""

    def set_norm_stats(self, stats: NormStats) -> None:
        """Use ``stats`` (saved with the checkpoint) to normalise actions and proprio."""
        stats.check_dims(self.cfg.action_dim, self.cfg.proprio_dim)
        self.norm_stats = stats
        device = self.action_normalizer.offset.device if hasattr(self, "action_normalizer") else torch.device("cpu")
        self.action_normalizer = Normalizer(stats.action, self.cfg.action_norm).to(device)
        self.proprio_normalizer = Normalizer(stats.proprio, self.cfg.proprio_norm).to(device)

    def train(self, mode: bool = True) -> FlowPolicyBase:
        super().train(mode)
        if self.spatial is not None:
            self.spatial.eval()  # frozen encoders always run in inference mode
        return self

    def frozen_pretrained_prefixes(self) -> tuple[str, ...]:
        """State-dict key prefixes of modules re-loaded from packages/checkpoints, not saved."""
        raise NotImplementedError

    def trainable_expert_parameters(self) -> list[nn.Parameter]:
        """Parameters RL fine-tunes."""
        raise NotImplementedError

    def saved_state_dict(self) -> dict[str, Tensor]:
        """What ``model.safetensors`` holds: everything except frozen pretrained modules."""
        skip = self.frozen_pretrained_prefixes()
        return {k: v for k, v in self.state_dict().items() if not k.startswith(skip)}

    def freeze_for_rl(self) -> list[nn.Parameter]:
        """Freeze everything but the expert; return the expert's parameters."""
        self.requires_grad_(False)
        params = self.trainable_expert_parameters()
        for p in params:
            p.requires_grad_(True)
        return params

    def sft_parameters(self) -> list[nn.Parameter]:
        """Parameters SFT trains: all but the frozen pretrained encoders."""
        skip = self.frozen_pretrained_prefixes()
        return [p for n, p in self.named_parameters() if not n.startswith(skip) and p.requires_grad]

    def preprocess(self, obs: dict[str, Any]) -> dict[str, Any]:
        """Env observation(s) -> batch: images (B, V, 3, H, W) uint8, proprio (B, P) raw, instruction list[str]."""
        return observation_batch(obs, self.cfg.views, self.device)  # type: ignore[attr-defined]

    def normalize_actions(self, a: Tensor) -> Tensor:
        return self.action_normalizer.normalize(a)

    def unnormalize_actions(self, a: Tensor) -> Tensor:
        return self.action_normalizer.unnormalize(a)

    def flow_draws(self, b: int, h: int, a: int) -> FlowDraws:
        """Noise (B, S, H, A) and flow times (B, S) of ``loss`` for B chunks of H x A actions,
        drawn from the global RNG in the order ``loss`` draws them itself."""
        raise NotImplementedError

    def seeded_flow_draws(self, b: int, h: int, a: int, generator: torch.Generator) -> FlowDraws:
        """``flow_draws`` seeded from ``generator``, the global RNG's state kept: a loss whose draws
        must follow a caller's own generator (RL's demo term, replayed on resume) without moving the
        global stream. Nothing else may draw from the global RNG meanwhile (the rollout uses its own)."""
        seed = int(torch.randint(2**62, (1,), generator=generator))
        with torch.random.fork_rng(devices=[self.device] if self.device.type == "cuda" else []):
            torch.manual_seed(seed)
            return self.flow_draws(b, h, a)

    @torch.no_grad()
    def act(self, obs: dict[str, Any], noise: Tensor | None = None) -> np.ndarray:
        """Env actions (B, H, A) in [-1, 1] for batched (or single) env observations."""
        prefix = self.encode_prefix(self.preprocess(obs))  # type: ignore[attr-defined]
        a = self.unnormalize_actions(self.sample(prefix, noise=noise))  # type: ignore[attr-defined]
        return a.clamp(-1.0, 1.0).cpu().numpy()


class FlowMatchingPolicy(FlowPolicyBase):
    """Flow-matching VLA: ``encode_prefix`` once per observation, ``expert_velocity`` per chunk/step."""

    kind = "small"
    bf16_prefix = True

    def __init__(
        self,
        cfg: PolicyConfig,
        norm_stats: NormStats | None = None,
        spatial_encoder: nn.Module | None = None,
        spatial_source: SpatialSource | None = None,
    ) -> None:
        """``spatial_encoder`` (fusion on): use this encoder instead of loading ``cfg.spatial_checkpoint``;
        ``spatial_source`` says which files it came from (kept so checkpoints and actors can find them)."""
        super().__init__()
        self.cfg = cfg
        self.set_norm_stats(norm_stats or identity_stats(cfg.action_dim, cfg.proprio_dim))
        d, v = cfg.width, len(cfg.views)

        self.backbone = make_backbone(
            cfg.vision, cfg.image_size, stride=cfg.vision_stride, vit_patch=cfg.vit_patch,
            vit_width=cfg.vit_width, vit_depth=cfg.vit_depth, heads=cfg.heads,
        )
        n_vis = self.backbone.grid_hw[0] * self.backbone.grid_hw[1]
        self.vis_proj = nn.Linear(self.backbone.out_dim, d)
        self.vis_pos = nn.Parameter(torch.randn(n_vis, d) * 0.02)
        self.view_embed = nn.Parameter(torch.randn(v, d) * 0.02)
        with torch.random.fork_rng(devices=[]):  # building it (first policy only) must not shift the init of the rest
            self.language = _shared_minilm(cfg.max_lang_tokens)
        self.lang_proj = nn.Linear(MINILM_DIM, d)
        self.proprio_proj = nn.Sequential(nn.Linear(cfg.proprio_dim, d), nn.SiLU(), nn.Linear(d, d))
        self.type_embed = nn.Parameter(torch.randn(4, d) * 0.02)  # visual, global spatial, language, proprio

        self.spatial: nn.Module | None = None
        self.spatial_source: SpatialSource | None = spatial_source  # the encoder's files on disk, with their hashes
        self.fusion: SpatialTokenFusion | None = None
        if cfg.fusion == "on":
            if spatial_encoder is None:
                spatial_encoder, self.spatial_source = _load_spatial(cfg.spatial_checkpoint)
            self.spatial = spatial_encoder
            self.spatial.requires_grad_(False)
            self.spatial.eval()
            where = next(self.spatial.parameters()).device
            probe = self._spatial_tokens(torch.zeros(1, v, 3, cfg.image_size, cfg.image_size, device=where))
            self.spatial_hw: tuple[int, int] = tuple(probe.grid_hw)  # type: ignore[assignment]
            self.fusion = SpatialTokenFusion(d, probe.grid.shape[-1], cfg.fusion_heads, max_views=v, mlp_ratio=cfg.mlp_ratio)

        self.prefix_blocks = nn.ModuleList(SelfAttentionBlock(d, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.prefix_depth))
        self.prefix_norm = nn.LayerNorm(d)
        self.expert = ActionExpert(d, cfg.expert_depth, cfg.heads, cfg.horizon, cfg.action_dim, cfg.mlp_ratio)

    # ------------------------------------------------------------------ bookkeeping
    @property
    def device(self) -> torch.device:
        return self.vis_proj.weight.device

    @property
    def pooled_width(self) -> int:
        """D: the prefix transformer's width (its masked mean is the value head's input)."""
        return int(self.cfg.width)

    @property
    def feature_width(self) -> int:
        """D: the action expert runs at the prefix's width."""
        return int(self.cfg.width)

    def cache_instructions(self, instructions: list[str]) -> None:
        """Embed ``instructions`` with the frozen MiniLM into its shared cache (in float32, so
        call it outside an autocast)."""
        self.language(instructions)

    def frozen_pretrained_prefixes(self) -> tuple[str, ...]:
        """State-dict key prefixes of modules re-loaded from packages/checkpoints, not saved."""
        extra = ("backbone.",) if self.cfg.vision == "efficientnet" else ()
        return PRETRAINED_PREFIXES + extra

    def trainable_expert_parameters(self) -> list[nn.Parameter]:
        """Parameters RL fine-tunes: the action expert (velocity head included)."""
        return list(self.expert.parameters())

    # ------------------------------------------------------------------ frozen encoders
    def _passes(self, batch: int) -> list[slice]:
        """Observation ranges the frozen encoders take one pass each on a CPU (one range elsewhere).

        At 64 px a pass over 96 images builds intermediate maps of ~40 MB, which stream through
        memory; in passes of ~24 images they stay in cache: EfficientNet-Lite0 and the spatial
        encoder each took 13-18% fewer CPU ms, the whole prefix of 48 observations 6-10%, on the
        2-core VM (docs/results/performance.md); the values are the same.
        """
        if self.device.type != "cpu":
            return [slice(0, batch)]
        step = max(1, PASS_PIXELS // (len(self.cfg.views) * self.cfg.image_size**2))
        return [slice(i, i + step) for i in range(0, batch, step)]

    def backbone_features(self, images: Tensor) -> Tensor:
        """Visual grid features (B, V, N, C) of images (B, V, 3, H, W); cacheable when the backbone is frozen."""
        images = images.to(self.device)
        if self.cfg.vision != "efficientnet":
            return self.backbone(images)  # the ViT trains in SFT: one pass, as it was trained
        return torch.cat([self.backbone(images[rows]) for rows in self._passes(len(images))])

    @torch.no_grad()
    def _spatial_tokens(self, images: Tensor) -> Any:
        return self.spatial(to_float_images(images))  # type: ignore[misc]

    @torch.no_grad()
    def spatial_tokens(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """Read-only spatial tokens (grid (B, V, N_s, D_s), glob (B, V, G, D_s)) of images (B, V, 3, H, W)."""
        if self.spatial is None:
            raise SavlaError("this policy has fusion off; it has no spatial encoder")
        images = images.to(self.device)
        toks = [self._spatial_tokens(images[rows]) for rows in self._passes(len(images))]  # views of a sample stay together
        return torch.cat([t.grid for t in toks]), torch.cat([t.glob for t in toks])

    # ------------------------------------------------------------------ prefix
    def encode_prefix(self, batch: dict[str, Any], *, bf16: bool = False) -> Prefix:
        """Frozen encoders + fusion + prefix transformer.

        ``batch`` holds ``images`` (B, V, 3, H, W) or cached ``vision_feats`` (B, V, N, C); with
        fusion on, ``images`` or cached ``spatial_grid``/``spatial_glob``; ``proprio`` (B, P) raw;
        ``instruction`` list of B strings.

        ``bf16`` (inference of a frozen prefix, e.g. RL rollouts): the spatial encoder, the fusion
        and the prefix transformer run under bfloat16 autocast; the vision backbone and the
        instruction embeddings stay float32 (EfficientNet-Lite0's bfloat16 features are ~8% off,
        the rest stays within ~0.3%: docs/results/performance.md), and so does the returned prefix.
        """
        feats = batch.get("vision_feats")
        if feats is None:
            feats = self.backbone_features(batch["images"])
        lang, lmask = self.language(list(batch["instruction"]))  # (B, L, 384), (B, L); float32 and cached per instruction
        low = torch.autocast(self.device.type, dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()  # never switch off an outer autocast (SFT)
        with low:
            tokens, mask = self._prefix_tokens(batch, feats.to(self.device).float(), lang.to(self.device), lmask.to(self.device))
        tokens = tokens.float()  # (B, T, D)
        w = mask.float()[..., None]  # (B, T, 1)
        pooled = (tokens * w).sum(1) / w.sum(1)  # (B, D)
        return Prefix(tokens, mask, pooled)

    def _prefix_tokens(self, batch: dict[str, Any], feats: Tensor, lang: Tensor, lmask: Tensor) -> tuple[Tensor, Tensor]:
        """Prefix transformer output (B, T, D) and its mask (B, T) from visual features (B, V, N, C)
        and instruction embeddings (B, L, 384)."""
        b, v = feats.shape[:2]
        x = self.vis_proj(feats) + self.vis_pos + self.view_embed[:v, None]  # (B, V, N, D)
        x = x.flatten(1, 2) + self.type_embed[0]  # (B, V*N, D)
        parts, masks = [x], [torch.ones(x.shape[:2], dtype=torch.bool, device=self.device)]
        if self.fusion is not None:
            grid, glob = batch.get("spatial_grid"), batch.get("spatial_glob")
            if grid is None or glob is None:
                grid, glob = self.spatial_tokens(batch["images"])
            grid, glob = grid.to(self.device).float().detach(), glob.to(self.device).float().detach()
            parts[0] = self.fusion(x, grid, self.spatial_hw)  # (B, V*N, D)
            g = self.fusion.global_tokens(glob) + self.type_embed[1]  # (B, V*G, D)
            parts.append(g)
            masks.append(torch.ones(g.shape[:2], dtype=torch.bool, device=self.device))
        parts.append(self.lang_proj(lang) + self.type_embed[2])
        masks.append(lmask)
        prop = self.proprio_normalizer.normalize(batch["proprio"].to(self.device))  # (B, P)
        parts.append(self.proprio_proj(prop)[:, None] + self.type_embed[3])  # (B, 1, D)
        masks.append(torch.ones(b, 1, dtype=torch.bool, device=self.device))
        tokens, mask = torch.cat(parts, dim=1), torch.cat(masks, dim=1)  # (B, T, D), (B, T)
        for blk in self.prefix_blocks:
            tokens = blk(tokens, key_mask=mask)
        return self.prefix_norm(tokens), mask

    # ------------------------------------------------------------------ expert
    def prefix_kv(self, prefix: Prefix) -> PrefixKV:
        """The expert's per-layer cross-attention keys/values of a prefix; reuse them across Euler steps."""
        return self.expert.prefix_kv(prefix.tokens)

    def expert_velocity(self, prefix: Prefix, x_t: Tensor, t: Tensor, kv: PrefixRead | None = None) -> tuple[Tensor, Tensor]:
        """Velocity of S chunks per observation: x_t (B, S, H, A), t (B, S) -> v (B, S, H, A), feats (B, S, H, D)."""
        if x_t.dim() != 4 or t.shape != x_t.shape[:2]:
            raise ValueError(f"expert_velocity wants x_t (B, S, H, A) and t (B, S); got {tuple(x_t.shape)}, {tuple(t.shape)}")
        if kv is None:
            # a prefix that takes no gradient (RL's frozen, cached one) and is read by few queries:
            # skip its key/value projection (same values up to rounding, fewer FLOPs: PPO's
            # re-scoring of one denoising step); SFT, whose prefix trains, keeps the projection
            direct = not prefix.tokens.requires_grad and self.expert.reads_tokens_directly(
                x_t.shape[1] * x_t.shape[2], prefix.tokens.shape[1])
            kv = prefix.tokens if direct else self.prefix_kv(prefix)
        return self.expert(x_t, t, kv, prefix.mask, prefix.pooled)

    def sample_time(self, shape: tuple[int, ...]) -> Tensor:
        """Flow times t ~ Beta(alpha, beta) scaled into (time_min, 1) (pi0)."""
        c = self.cfg
        beta = torch.distributions.Beta(torch.tensor(c.time_alpha, device=self.device), torch.tensor(c.time_beta, device=self.device))
        return c.time_min + (1.0 - c.time_min) * beta.sample(shape)

    def flow_draws(self, b: int, h: int, a: int) -> FlowDraws:
        """Noise (B, S, H, A), then flow times (B, S): ``loss``'s own draws, in its order."""
        s = self.cfg.flow_samples
        noise = torch.randn(b, s, h, a, device=self.device)  # (B, S, H, A)
        return FlowDraws(noise, self.sample_time((b, s)))

    def loss(self, batch: dict[str, Any], draws: FlowDraws | None = None) -> tuple[Tensor, dict[str, float]]:
        """Flow-matching loss over ``flow_samples`` noisy copies of each chunk; padded actions are masked.

        ``draws``: this batch's rows of noise and flow times drawn beforehand (``flow_draws``);
        None draws them here."""
        return self.flow_loss(self.encode_prefix(batch), batch["actions"], batch.get("action_mask"), draws)

    def flow_loss(self, prefix: Prefix, actions: Tensor, action_mask: Tensor | None = None,
                  draws: FlowDraws | None = None) -> tuple[Tensor, dict[str, float]]:
        """:meth:`loss` from an encoded prefix: raw ``actions`` (B, H, A), ``action_mask`` (B, H) True =
        real step. Where the prefix is frozen (RL's demo term) it is encoded once and reused."""
        a = self.normalize_actions(actions.to(self.device))  # (B, H, A)
        b, h, d = a.shape
        noise, t = draws if draws is not None else self.flow_draws(b, h, d)  # (B, S, H, A), (B, S)
        tt = t[:, :, None, None]
        x_t = tt * noise + (1.0 - tt) * a[:, None]  # (B, S, H, A)
        u = noise - a[:, None]  # (B, S, H, A) target velocity
        v, _ = self.expert_velocity(prefix, x_t, t)
        err = ((v - u) ** 2).mean(-1)  # (B, S, H)
        valid = action_mask
        if valid is None:
            loss = err.mean()
        else:
            w = valid.to(self.device).float()[:, None].expand_as(err)  # (B, S, H)
            loss = (err * w).sum() / w.sum().clamp_min(1.0)
        return loss, {"loss": float(loss.detach())}

    @torch.no_grad()
    def sample(self, prefix: Prefix, noise: Tensor | None = None, num_steps: int | None = None) -> Tensor:
        """Deterministic Euler ODE from t = 1 (``noise``, default N(0, I)) to t = 0: chunks (B, H, A), normalised."""
        k = num_steps or self.cfg.num_steps
        b = len(prefix)
        x = noise.to(self.device) if noise is not None else torch.randn(b, self.cfg.horizon, self.cfg.action_dim, device=self.device)
        kv = self.prefix_kv(prefix)  # keys/values once for all K steps
        dt = 1.0 / k
        for i in range(k):
            t = torch.full((b, 1), 1.0 - i * dt, device=self.device)  # (B, 1)
            v, _ = self.expert_velocity(prefix, x[:, None], t, kv=kv)  # (B, 1, H, A)
            x = x - dt * v[:, 0]
        return x


def observation_batch(obs: dict[str, Any], views: Sequence[str], device: torch.device) -> dict[str, Any]:
    """Env observation(s) -> batch on ``device``: images (B, V, 3, H, W) uint8 of ``views`` in order,
    proprio (B, P) raw, instruction list[str]; shared by every policy behind this interface."""
    instr = obs["instruction"]
    batched = not isinstance(instr, str)
    missing = [k for k in (*views, "proprio") if k not in obs]
    if missing:
        raise SavlaError(f"observation lacks keys {missing}; the policy expects views {list(views)} and proprio")
    imgs = np.stack([np.asarray(obs[k]) for k in views], axis=1 if batched else 0)  # (B, V, H, W, 3) or (V, H, W, 3)
    proprio = np.asarray(obs["proprio"], dtype=np.float32)
    if not batched:
        imgs, proprio, instr = imgs[None], proprio[None], [instr]
    images = torch.from_numpy(np.ascontiguousarray(imgs)).permute(0, 1, 4, 2, 3).to(device)  # (B, V, 3, H, W)
    return {"images": images, "proprio": torch.from_numpy(proprio).to(device), "instruction": [str(s) for s in instr]}


def _load_spatial(path: str | None) -> tuple[nn.Module, SpatialSource]:
    """The frozen encoder at ``path`` and its :class:`~savla.models.spatial.source.SpatialSource`."""
    if not path:
        raise SavlaError("fusion on needs policy.spatial_checkpoint=PATH (a folder written by `savla train spatial`)")
    source = describe(path)  # hashed before loading: the record names the bytes the weights came from
    return load_spatial_encoder(source.path), source
