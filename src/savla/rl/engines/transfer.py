"""Ship a policy (and heads) to Ray actors as config + numpy weights, and rebuild it there.

Pickling an ``nn.Module`` sends every tensor through ``torch.load`` on the receiving side and
all pretrained encoder weights with it (minutes on a loaded 2-core machine). A package holds
only the config, the normalisation statistics and the weights a checkpoint saves, as numpy
arrays that Ray's object store hands over without copying; the actor builds a policy of the
config's kind (small or pi0.5; pretrained encoders come from the installed packages, as in
``load_policy``; a fused policy's spatial encoder from the files it was loaded from, checked
against their hashes) and loads them strictly.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from savla.models.checkpoint import build_policy, load_weights_strict
from savla.models.spatial.source import load_verified


def _numpy(state: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    return {k: v.detach().cpu().numpy() for k, v in state.items()}


def _torch(state: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.array(v)) for k, v in state.items()}  # np.array: a writable copy


def pack_policy(policy: Any) -> dict[str, Any]:
    """Everything needed to rebuild ``policy`` elsewhere."""
    return {"cfg": policy.cfg, "stats": policy.norm_stats, "weights": _numpy(policy.saved_state_dict()),
            "spatial": getattr(policy, "spatial_source", None)}


def unpack_policy(pack: dict[str, Any], device: str = "cpu") -> Any:
    source = pack.get("spatial")
    encoder = load_verified(source, "policy sent by the learner") if source is not None else None
    policy = build_policy(pack["cfg"], pack["stats"], encoder, source, load_weights=False)  # its kind: the config's type
    load_weights_strict(policy, _torch(pack["weights"]), "sent by the learner")
    return policy.to(device).eval()


def pack_heads(noise: Any, value: Any) -> dict[str, dict[str, np.ndarray]]:
    return {"noise": _numpy(noise.state_dict()), "value": _numpy(value.state_dict())}


def load_heads(noise: Any, value: Any, pack: dict[str, dict[str, np.ndarray]]) -> None:
    noise.load_state_dict(_torch(pack["noise"]))
    value.load_state_dict(_torch(pack["value"]))


def trainable_weights(policy: Any) -> dict[str, np.ndarray]:
    """The policy weights one PPO update can change (frozen encoders never travel)."""
    return {n: p.detach().cpu().numpy() for n, p in policy.named_parameters() if p.requires_grad}


@torch.no_grad()
def load_trainable(policy: Any, weights: dict[str, np.ndarray]) -> None:
    params = dict(policy.named_parameters())
    for name, w in weights.items():
        params[name].copy_(torch.from_numpy(np.asarray(w)))
