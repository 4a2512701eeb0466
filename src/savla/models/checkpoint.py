"""Policy checkpoints: one folder, written atomically, loaded strictly.

Layout::

    DIR/config.json          {"format": ..., "policy": PolicyConfig as a dict}
    DIR/model.safetensors    every weight except the frozen pretrained encoders
    DIR/norm_stats.json      action / proprio statistics (savla.data.stats)
    DIR/<extra files>        e.g. the SFT trainer's resume state

Frozen pretrained backbones (EfficientNet-Lite0, MiniLM) are re-loaded from their packages, and the
spatial encoder from the ``spatial_checkpoint`` path recorded in the config. Anything missing,
corrupt or mismatched is a one-line :class:`SavlaError`.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from savla.config import from_dict, to_dict
from savla.data.stats import NormStats
from savla.errors import SavlaError
from savla.models.policy import FlowMatchingPolicy, PolicyConfig
from savla.utils.atomic import atomic_dir
from savla.utils.weights import check_state_dict

log = logging.getLogger(__name__)

FORMAT = "savla-policy-v1"
CONFIG_FILE, WEIGHTS_FILE, STATS_FILE = "config.json", "model.safetensors", "norm_stats.json"


def save_policy(policy: FlowMatchingPolicy, path: str | Path, extra_files: dict[str, bytes] | None = None) -> Path:
    """Write the checkpoint folder ``path`` atomically (replacing an older version); returns ``path``."""
    path = Path(path)
    state = {k: v.detach().cpu().contiguous() for k, v in policy.saved_state_dict().items()}
    with atomic_dir(path) as tmp:
        (tmp / CONFIG_FILE).write_text(json.dumps({"format": FORMAT, "policy": to_dict(policy.cfg)}, indent=1))
        save_file(state, str(tmp / WEIGHTS_FILE))
        policy.norm_stats.save(tmp / STATS_FILE)
        for name, data in (extra_files or {}).items():
            (tmp / name).write_bytes(data)
    return path


def read_policy_config(path: str | Path) -> PolicyConfig:
    """The :class:`PolicyConfig` stored in a checkpoint folder."""
    path = Path(path)
    if not path.is_dir():
        raise SavlaError(f"policy checkpoint '{path}' does not exist (expected a folder with {CONFIG_FILE})")
    cfg_file = path / CONFIG_FILE
    try:
        meta = json.loads(cfg_file.read_text())
    except FileNotFoundError:
        raise SavlaError(f"policy checkpoint '{path}' has no {CONFIG_FILE}; it is not a savla policy folder") from None
    except json.JSONDecodeError:
        raise SavlaError(f"policy checkpoint '{path}' has a corrupt {CONFIG_FILE}; re-save or retrain it") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or not isinstance(meta.get("policy"), dict):
        raise SavlaError(f"policy checkpoint '{path}' is not in format {FORMAT}; re-save it with this version of savla")
    return from_dict(PolicyConfig, meta["policy"], prefix="policy.")


def load_policy(path: str | Path, device: str | torch.device = "cpu") -> FlowMatchingPolicy:
    """Re-build a policy from its folder; every saved weight must match exactly (strict)."""
    path = Path(path)
    cfg = read_policy_config(path)
    stats = NormStats.load(path / STATS_FILE)
    weights = path / WEIGHTS_FILE
    if not weights.is_file():
        raise SavlaError(f"policy checkpoint '{path}' has no {WEIGHTS_FILE}")
    try:
        state = load_file(str(weights))
    except (SafetensorError, OSError, ValueError) as exc:
        raise SavlaError(f"policy checkpoint '{path}' has a corrupt {WEIGHTS_FILE} ({exc}); re-save or retrain it") from None
    policy = FlowMatchingPolicy(cfg, stats)
    load_weights_strict(policy, state, str(path))
    return policy.to(device).eval()


def load_weights_strict(policy: FlowMatchingPolicy, state: dict[str, torch.Tensor], where: str) -> None:
    """Load ``state`` into every saved (non-pretrained) weight; missing, extra or mis-shaped keys fail."""
    check_state_dict(policy.saved_state_dict(), state, f"policy checkpoint '{where}'", "it was saved by another model")
    result = policy.load_state_dict(state, strict=False)
    skip = policy.frozen_pretrained_prefixes()
    left = [k for k in result.missing_keys if not k.startswith(skip)]
    if left or result.unexpected_keys:
        raise SavlaError(f"policy checkpoint '{where}' did not load cleanly (missing {left[:3]}, unexpected {result.unexpected_keys[:3]})")
