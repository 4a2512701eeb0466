"""LeRobot's pi0.5 (``PI05Policy``) built for savla: the released layout or a tiny random one.

``variant=pi05`` is ``PI05Policy(PI05Config)`` as LeRobot builds it (PaliGemma 2B + Gemma 300M
expert). ``variant=tiny`` has the same classes at :class:`~savla.models.pi05.config.TinySizes`:
LeRobot fixes the Gemma variants and the SigLIP tower inside its constructors, so the policy is
first laid out on the meta device (no memory), then its Gemmas, vision tower and action/time
projections are replaced by the same LeRobot/transformers classes built at the small sizes. What
runs afterwards (prefix embedding, the KV-cached denoising step, the time MLP) is LeRobot's code.

Weights only ever come from a local folder (:func:`load_lerobot_weights`).
"""

from __future__ import annotations

import copy
import logging
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file
from torch import nn

from savla.errors import SavlaError
from savla.models.pi05.config import Pi05Config
from savla.utils.weights import check_state_dict

log = logging.getLogger(__name__)

try:
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import GemmaConfig, PaliGemmaWithExpertModel, PI05Policy
    from lerobot.policies.pi_gemma import PaliGemmaForConditionalGenerationWithPiGemma, PiGemmaForCausalLM
except ImportError as exc:  # the main venv has no lerobot: say how to get it
    raise SavlaError(f"the pi0.5 policy needs lerobot[pi]==0.6.1, which does not import here ({exc}); install it with "
                     "`bash scripts/install_pi05.sh` (or `make pi05`) and run savla with .venv-pi05/bin/python") from None

WEIGHTS_FILE = "model.safetensors"


def lerobot_config(cfg: Pi05Config, device: str = "cpu") -> PI05Config:
    """LeRobot's config of the policy: savla's chunk, action and image settings, no dataset features."""
    feats = {f"observation.images.{v}": PolicyFeature(FeatureType.VISUAL, (3, cfg.image_size, cfg.image_size)) for v in cfg.views}
    feats["observation.state"] = PolicyFeature(FeatureType.STATE, (cfg.proprio_dim,))
    return PI05Config(
        device=device, dtype=cfg.dtype, chunk_size=cfg.horizon, n_action_steps=cfg.n_exec,
        num_inference_steps=cfg.num_steps, max_action_dim=cfg.max_action_dim, max_state_dim=max(32, cfg.proprio_dim),
        image_resolution=(cfg.image_size, cfg.image_size), tokenizer_max_length=cfg.max_lang_tokens,
        freeze_vision_encoder=not cfg.train_vision, input_features=feats,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (cfg.action_dim,))},
    )


def build_lerobot_policy(cfg: Pi05Config, vocab_size: int) -> PI05Policy:
    """A randomly initialised ``PI05Policy`` of ``cfg.variant`` on the CPU (``vocab_size``: tiny only)."""
    lcfg = lerobot_config(cfg)
    if cfg.variant == "pi05":
        return PI05Policy(lcfg)
    lcfg.device = "meta"  # after LeRobot's device check: lay the released layout out without memory
    with torch.device("meta"):
        policy = PI05Policy(lcfg)
    policy.config.device = "cpu"
    _shrink(policy, cfg, vocab_size)
    left = [n for n, p in [*policy.named_parameters(), *policy.named_buffers()] if p.is_meta]
    if left:
        raise SavlaError(f"the tiny pi0.5 kept released-size modules ({left[:3]}); this lerobot version lays pi0.5 out "
                         "differently from 0.6.1: install lerobot[pi]==0.6.1 (scripts/install_pi05.sh)")
    return policy


def _shrink(policy: PI05Policy, cfg: Pi05Config, vocab_size: int) -> None:
    """Swap the meta-device Gemmas, SigLIP tower and projections for the same classes at tiny sizes."""
    t = cfg.tiny
    vlm = GemmaConfig(width=t.width, depth=t.depth, mlp_dim=t.mlp, num_heads=t.heads, num_kv_heads=1, head_dim=t.head_dim)
    expert = GemmaConfig(width=t.expert_width, depth=t.depth, mlp_dim=t.expert_mlp, num_heads=t.heads, num_kv_heads=1,
                         head_dim=t.head_dim)
    with torch.device("meta"):  # LeRobot's own HF configs for these sizes (text + expert), read back below
        layout = PaliGemmaWithExpertModel(vlm, expert, use_adarms=[False, True], precision=cfg.dtype, image_size=cfg.image_size,
                                          freeze_vision_encoder=not cfg.train_vision)
    vlm_hf = copy.deepcopy(layout.paligemma.config)
    vision = vlm_hf.vision_config
    vision.hidden_size, vision.intermediate_size = t.vision_width, t.vision_mlp
    vision.num_hidden_layers, vision.num_attention_heads, vision.patch_size = t.vision_depth, t.vision_heads, t.patch
    vision.projection_dim = vlm_hf.projection_dim = t.width  # the projector maps SigLIP features to the Gemma width
    vlm_hf.text_config.vocab_size = vocab_size
    expert_hf = copy.deepcopy(layout.gemma_expert.config)
    expert_hf.vocab_size = vocab_size

    pwe = layout
    pwe.paligemma = PaliGemmaForConditionalGenerationWithPiGemma(config=vlm_hf)
    pwe.gemma_expert = PiGemmaForCausalLM(config=expert_hf)
    pwe.gemma_expert.model.embed_tokens = None  # as LeRobot: the expert reads embeddings, never token ids
    pwe.to_bfloat16_for_selected_params(cfg.dtype)
    pwe._set_requires_grad()
    model = policy.model
    model.paligemma_with_expert = pwe
    model.action_in_proj = nn.Linear(cfg.max_action_dim, t.expert_width)
    model.action_out_proj = nn.Linear(t.expert_width, cfg.max_action_dim)
    model.time_mlp_in = nn.Linear(t.expert_width, t.expert_width)
    model.time_mlp_out = nn.Linear(t.expert_width, t.expert_width)


def load_lerobot_weights(policy: PI05Policy, folder: str | Path) -> None:
    """Load ``folder/model.safetensors`` (a LeRobot pi0.5 checkpoint) into ``policy``, strictly.

    LeRobot's own key fixes (openpi names, the ``model.`` prefix) are applied first; then every
    tensor must exist with the same shape and every weight of the policy must be in the file
    (a partial load is an error here, where ``PI05Policy.from_pretrained`` only prints it).
    """
    folder = Path(folder)
    path = folder / WEIGHTS_FILE
    where = f"pi0.5 weights '{path}'"
    if not path.is_file():
        raise SavlaError(f"{where} not found; download a LeRobot pi0.5 checkpoint (e.g. lerobot/pi05_base) into {folder}")
    try:
        state = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise SavlaError(f"{where} are corrupt ({exc}); download them again") from None
    fixed = policy._fix_pytorch_state_dict_keys(state, policy.config)  # LeRobot's openpi -> LeRobot renames
    fixed = {k if k.startswith("model.") else f"model.{k}": v for k, v in fixed.items()}
    own = policy.state_dict()
    check_state_dict(own, fixed, where, "set pi05.variant / horizon / max_action_dim to the checkpoint's")
    dtypes = {k: v.dtype for k, v in own.items()}
    policy.load_state_dict({k: v.to(dtypes[k]) for k, v in fixed.items()}, strict=True)


def make_tokenizer(cfg: Pi05Config) -> Any:
    """The prompt tokenizer: PaliGemma's from a local folder, or ByT5's bytes (tiny, no files)."""
    if cfg.variant == "tiny":
        from transformers import ByT5Tokenizer  # pi0.5 extra (.venv-pi05): loaded on use

        return ByT5Tokenizer()
    from transformers import AutoTokenizer  # pi0.5 extra (.venv-pi05): loaded on use

    folder = Path(str(cfg.tokenizer))
    if not folder.is_dir():
        raise SavlaError(f"pi05.tokenizer '{folder}' is not a folder; download the PaliGemma tokenizer "
                         "(google/paligemma-3b-pt-224: tokenizer.json, tokenizer_config.json) into it")
    try:
        return AutoTokenizer.from_pretrained(str(folder), local_files_only=True)
    except (OSError, ValueError) as exc:
        raise SavlaError(f"pi05.tokenizer '{folder}' holds no usable tokenizer ({exc})") from None
