"""pi0.5 behind savla's policy interface: prefix -> action expert -> chain, value head input.

The same contract as :class:`savla.models.policy.FlowMatchingPolicy`, so the chain
(:mod:`savla.rl.chain`), PPO and the rollout buffer run on it unchanged:

- ``encode_prefix`` embeds every view with LeRobot's SigLIP path (``embed_image``), optionally
  fuses the image tokens with frozen spatial tokens (Spatial Token Fusion, :mod:`savla.models.fusion`;
  the projected camera/register tokens of each view follow its image tokens), appends the pi0.5
  prompt (instruction + the state discretised into 256 bins, built by LeRobot's processor step),
  and runs the frozen VLM once: its KV cache feeds the expert, the masked mean of its last hidden
  states is the value head's input (the method's "value after VLM, mean token").
- ``expert_velocity`` is LeRobot's ``denoise_step`` (Gemma expert over the VLM's cached keys and
  values, adaRMS time conditioning); the expert features the noise heads read are the input of
  ``action_out_proj``.
- Flow convention (LeRobot = savla): ``x_t = t * noise + (1 - t) * action``, ``v = noise - action``,
  Euler from t = 1 to 0. The chain lives in the env's ``action_dim`` dimensions; the model's padded
  dimensions (up to ``max_action_dim``) are held at 0.

The buffer keeps a :class:`Pi05Prefix`: the VLM's input embeddings and mask (what the KV cache is
rebuilt from), not the cache itself, which is the VLM's depth x 2 times larger.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from savla.data.stats import NormStats
from savla.errors import SavlaError
from savla.models.fusion import SpatialTokenFusion
from savla.models.normalize import identity_stats
from savla.models.pi05.backbone import build_lerobot_policy, load_lerobot_weights, make_tokenizer
from savla.models.pi05.config import Pi05Config
from savla.models.policy import BatchRows, FlowDraws, FlowPolicyBase, _load_spatial
from savla.models.vision import to_float_images

from lerobot.policies.common.flow_matching import euler_integrate  # noqa: E402  (after backbone's install hint)
from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d, resize_with_pad_torch  # noqa: E402
from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep  # noqa: E402
from lerobot.processor import TokenizerProcessorStep  # noqa: E402
from lerobot.lerobot_types import TransitionKey  # noqa: E402
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE  # noqa: E402
from transformers.cache_utils import DynamicCache  # noqa: E402

if TYPE_CHECKING:
    from savla.models.spatial.source import SpatialSource

PRETRAINED_PREFIXES = ("spatial.",)  # the frozen spatial encoder travels in its own folder


@dataclass
class Pi05Prefix(BatchRows):
    """Prefix of B observations: the VLM's input embeddings and what was computed from them."""

    embs: Tensor  # (B, T, W) image tokens (fused) [+ spatial camera/register tokens] per view, then the prompt
    mask: Tensor  # (B, T) bool, True = real token
    pooled: Tensor  # (B, W) masked mean of the VLM's last hidden states
    kv: DynamicCache | None = None  # the VLM's KV cache of ``embs``; dropped by detach/index/cat/to, rebuilt on demand


class Pi05FlowPolicy(FlowPolicyBase):
    """LeRobot's pi0.5 with savla's prefix / expert / chain interface and optional Spatial Token Fusion."""

    kind = "pi05"

    def __init__(
        self,
        cfg: Pi05Config,
        norm_stats: NormStats | None = None,
        spatial_encoder: nn.Module | None = None,
        spatial_source: SpatialSource | None = None,
        load_weights: bool = True,
    ) -> None:
        """``load_weights=False`` skips ``cfg.weights`` (a savla checkpoint brings its own)."""
        super().__init__()
        self.cfg = cfg
        self.set_norm_stats(norm_stats or identity_stats(cfg.action_dim, cfg.proprio_dim))
        self.tokenizer = make_tokenizer(cfg)
        self.lerobot = build_lerobot_policy(cfg, vocab_size=len(self.tokenizer))
        if cfg.weights and load_weights:
            load_lerobot_weights(self.lerobot, cfg.weights)
        self._prompt_steps = [
            Pi05PrepareStateTokenizerProcessorStep(max_state_dim=self.lerobot.config.max_state_dim),
            TokenizerProcessorStep(tokenizer=self.tokenizer, max_length=cfg.max_lang_tokens, padding_side="right",
                                   padding="max_length"),
        ]
        pwe = self.lerobot.model.paligemma_with_expert
        # LeRobot's sampler switches both Gemmas to eager attention for its 4D float masks; so do we, once.
        pwe.paligemma.model.language_model.config._attn_implementation = "eager"
        pwe.gemma_expert.model.config._attn_implementation = "eager"

        self.spatial: nn.Module | None = None
        self.spatial_source = spatial_source
        self.fusion: SpatialTokenFusion | None = None
        if cfg.fusion == "on":
            if spatial_encoder is None:
                spatial_encoder, self.spatial_source = _load_spatial(cfg.spatial_checkpoint)
            self.spatial = spatial_encoder.requires_grad_(False).eval()
            probe = self.spatial(torch.zeros(1, len(cfg.views), 3, cfg.image_size, cfg.image_size,
                                             device=next(self.spatial.parameters()).device))
            self.spatial_hw: tuple[int, int] = tuple(probe.grid_hw)  # type: ignore[assignment]
            self.fusion = SpatialTokenFusion(self.width, probe.grid.shape[-1], cfg.fusion_heads, max_views=len(cfg.views))

    # ------------------------------------------------------------------ bookkeeping
    @property
    def width(self) -> int:
        """W: the VLM's token width (value head input)."""
        return int(self.lerobot.model.paligemma_with_expert.paligemma.config.text_config.hidden_size)

    @property
    def pooled_width(self) -> int:
        """The VLM's width: the value head reads the masked mean of its last hidden states."""
        return self.width

    @property
    def feature_width(self) -> int:
        """The expert Gemma's width: the learned noise heads read the input of ``action_out_proj``."""
        return int(self.lerobot.model.action_out_proj.in_features)

    @property
    def device(self) -> torch.device:
        return self.lerobot.model.action_in_proj.weight.device

    def frozen_pretrained_prefixes(self) -> tuple[str, ...]:
        return PRETRAINED_PREFIXES

    def trainable_expert_parameters(self) -> list[nn.Parameter]:
        """What RL trains (the method's ``train_expert_only``): the Gemma expert, action and time projections."""
        m = self.lerobot.model
        # the expert's Gemma body only: its lm_head (vocab x width) is never used by pi0.5
        parts = (m.paligemma_with_expert.gemma_expert.model, m.action_in_proj, m.action_out_proj, m.time_mlp_in, m.time_mlp_out)
        return [p for part in parts for p in part.parameters()]

    def prompt_tokens(self, instruction: list[str], proprio: Tensor) -> tuple[Tensor, Tensor]:
        """pi0.5 prompts "Task: ..., State: <256-bin ids>;\\nAction: " tokenised: ids (B, L), mask (B, L) bool."""
        state = self.proprio_normalizer.normalize(proprio.to(self.device)).clamp(-1.0, 1.0)  # (B, P) in [-1, 1]
        transition: dict[Any, Any] = {TransitionKey.OBSERVATION: {OBS_STATE: state.cpu()},
                                      TransitionKey.COMPLEMENTARY_DATA: {"task": list(instruction)}}
        for step in self._prompt_steps:
            transition = step(transition)
        obs = transition[TransitionKey.OBSERVATION]
        return obs[OBS_LANGUAGE_TOKENS].to(self.device), obs[OBS_LANGUAGE_ATTENTION_MASK].to(self.device)

    def siglip_images(self, images: Tensor) -> list[Tensor]:
        """uint8 (B, V, 3, H, W) -> per view (B, 3, S, S) in [-1, 1], resized with padding as LeRobot does."""
        x = to_float_images(images.to(self.device))  # (B, V, 3, H, W) in [0, 1]
        s = self.cfg.image_size
        out = []
        for v in range(x.shape[1]):
            img = x[:, v]
            if img.shape[-2:] != (s, s):
                img = resize_with_pad_torch(img.permute(0, 2, 3, 1), s, s).permute(0, 3, 1, 2)
            out.append(img * 2.0 - 1.0)
        return out

    @torch.no_grad()
    def spatial_tokens(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """Frozen spatial tokens of uint8 images (B, V, 3, H, W) at the SigLIP size: grid (B, V, N_s, D_s), glob (B, V, G, D_s)."""
        if self.spatial is None:
            raise SavlaError("this pi0.5 policy has fusion off; it has no spatial encoder")
        x = to_float_images(images.to(self.device))
        s = self.cfg.image_size
        if x.shape[-2:] != (s, s):
            b, v = x.shape[:2]
            x = resize_with_pad_torch(x.flatten(0, 1).permute(0, 2, 3, 1), s, s).permute(0, 3, 1, 2).reshape(b, v, 3, s, s)
        tok = self.spatial(x.clamp(0.0, 1.0))
        return tok.grid, tok.glob

    # ------------------------------------------------------------------ prefix
    def prefix_embeddings(self, batch: dict[str, Any]) -> tuple[Tensor, Tensor]:
        """VLM input embeddings (B, T, W) and pad mask (B, T): views (fused), then the prompt.

        ``batch``: ``images`` (B, V, 3, H, W) uint8, ``proprio`` (B, P) raw, ``instruction`` list[str];
        with fusion on, cached ``spatial_grid`` / ``spatial_glob`` spare the spatial encoder.
        """
        pwe = self.lerobot.model.paligemma_with_expert
        views = [pwe.embed_image(img) for img in self.siglip_images(batch["images"])]  # V x (B, N, W)
        b, n = views[0].shape[:2]
        if self.fusion is not None:
            grid, glob = batch.get("spatial_grid"), batch.get("spatial_glob")
            if grid is None or glob is None:
                grid, glob = self.spatial_tokens(batch["images"])
            grid, glob = grid.to(self.device).float(), glob.to(self.device).float()
            dtype = views[0].dtype
            fused = self.fusion(torch.cat(views, dim=1).float(), grid, self.spatial_hw).to(dtype)  # (B, V*N, W)
            g = self.fusion.global_tokens(glob).to(dtype).view(b, len(views), -1, self.width)  # (B, V, G, W)
            views = [torch.cat([fused[:, i * n : (i + 1) * n], g[:, i]], dim=1) for i in range(len(views))]
        tokens, lmask = self.prompt_tokens(batch["instruction"], batch["proprio"])
        lang = pwe.embed_language_tokens(tokens)  # (B, L, W)
        embs = torch.cat([*views, lang], dim=1)  # (B, T, W)
        vis = torch.ones(b, embs.shape[1] - lang.shape[1], dtype=torch.bool, device=self.device)
        return embs, torch.cat([vis, lmask], dim=1)

    def _vlm(self, embs: Tensor, mask: Tensor) -> tuple[Tensor, DynamicCache]:
        """The VLM over the prefix (bidirectional, as pi0.5): last hidden states (B, T, W) and KV cache."""
        att = torch.zeros_like(mask)  # one block: every prefix token sees every other
        mask4d = prepare_attention_masks_4d(make_att_2d_masks(mask, att))
        pos = torch.cumsum(mask, dim=1) - 1
        (hidden, _), kv = self.lerobot.model.paligemma_with_expert.forward(
            attention_mask=mask4d, position_ids=pos, past_key_values=None, inputs_embeds=[embs, None], use_cache=True)
        return hidden, kv

    def encode_prefix(self, batch: dict[str, Any]) -> Pi05Prefix:
        """Prefix of a batch (see :meth:`prefix_embeddings`). No bfloat16 autocast here
        (``bf16_prefix`` is False): PPO's update rebuilds the VLM's KV cache from the stored
        embeddings, and the rollout's chain must run on that same cache for its log-probs to
        match; ``pi05.dtype=bfloat16`` is pi0.5's precision switch."""
        embs, mask = self.prefix_embeddings(batch)
        hidden, kv = self._vlm(embs, mask)
        w = mask.to(hidden.dtype)[..., None]  # (B, T, 1)
        pooled = ((hidden * w).sum(1) / w.sum(1)).float()  # (B, W)
        return Pi05Prefix(embs, mask, pooled, kv)

    # ------------------------------------------------------------------ expert
    def prefix_kv(self, prefix: Pi05Prefix) -> DynamicCache:
        """The VLM's KV cache of the prefix: the one kept from ``encode_prefix``, else rebuilt from its embeddings."""
        if prefix.kv is not None:
            return prefix.kv
        return self._vlm(prefix.embs, prefix.mask)[1]

    def expert_velocity(self, prefix: Pi05Prefix, x_t: Tensor, t: Tensor, kv: DynamicCache | None = None) -> tuple[Tensor, Tensor]:
        """Velocity of S chunks per observation: x_t (B, S, H, A), t (B, S) -> v (B, S, H, A), feats (B, S, H, D_e)."""
        if x_t.dim() != 4 or t.shape != x_t.shape[:2]:
            raise ValueError(f"expert_velocity wants x_t (B, S, H, A) and t (B, S); got {tuple(x_t.shape)}, {tuple(t.shape)}")
        b, s, h, a = x_t.shape
        kv = kv if kv is not None else self.prefix_kv(prefix)
        mask = prefix.mask
        if s > 1:  # S chunks of one observation read the same cache: repeat it per chunk
            kv = DynamicCache(tuple((k.repeat_interleave(s, 0), v.repeat_interleave(s, 0), sw) for k, v, sw in kv))
            mask = mask.repeat_interleave(s, 0)
        model = self.lerobot.model
        x = F.pad(x_t.reshape(b * s, h, a), (0, self.cfg.max_action_dim - a))  # (B*S, H, A_max), padding held at 0
        feats: list[Tensor] = []
        hook = model.action_out_proj.register_forward_pre_hook(lambda _m, args: feats.append(args[0]))
        try:
            v = model.denoise_step(prefix_pad_masks=mask, past_key_values=kv, x_t=x, timestep=t.reshape(b * s).float())
        finally:
            hook.remove()
        return v[..., :a].reshape(b, s, h, a), feats[0].reshape(b, s, h, -1)

    def flow_draws(self, b: int, h: int, a: int) -> FlowDraws:
        """Noise (B, S, H, A), then LeRobot's Beta flow times (B, S): ``loss``'s own draws, in its order."""
        s = self.cfg.flow_samples
        noise = torch.randn(b, s, h, a, device=self.device)  # (B, S, H, A)
        return FlowDraws(noise, self.lerobot.model.sample_time(b * s, self.device).view(b, s))

    def loss(self, batch: dict[str, Any], draws: FlowDraws | None = None) -> tuple[Tensor, dict[str, float]]:
        """Flow-matching loss over ``flow_samples`` noisy copies of each chunk (LeRobot's Beta flow times).

        ``draws``: this batch's rows of noise and flow times drawn beforehand (``flow_draws``);
        None draws them here."""
        prefix = self.encode_prefix(batch)
        act = self.normalize_actions(batch["actions"].to(self.device))  # (B, H, A)
        b, h, d = act.shape
        noise, t = draws if draws is not None else self.flow_draws(b, h, d)  # (B, S, H, A), (B, S)
        tt = t[:, :, None, None]
        x_t = tt * noise + (1.0 - tt) * act[:, None]  # (B, S, H, A)
        v, _ = self.expert_velocity(prefix, x_t, t)
        err = ((v.float() - (noise - act[:, None])) ** 2).mean(-1)  # (B, S, H)
        valid = batch.get("action_mask")
        if valid is None:
            loss = err.mean()
        else:
            w = valid.to(self.device).float()[:, None].expand_as(err)
            loss = (err * w).sum() / w.sum().clamp_min(1.0)
        return loss, {"loss": float(loss.detach())}

    @torch.no_grad()
    def sample(self, prefix: Pi05Prefix, noise: Tensor | None = None, num_steps: int | None = None) -> Tensor:
        """Deterministic Euler ODE (LeRobot's ``euler_integrate``) from ``noise`` at t = 1: chunks (B, H, A), normalised."""
        b = len(prefix)
        x = noise.to(self.device) if noise is not None else torch.randn(b, self.cfg.horizon, self.cfg.action_dim, device=self.device)
        kv = self.prefix_kv(prefix)

        def velocity(x_t: Tensor, t: Tensor) -> Tensor:
            return self.expert_velocity(prefix, x_t[:, None], t[:, None], kv=kv)[0][:, 0]

        return euler_integrate(velocity, x, num_steps or self.cfg.num_steps)
