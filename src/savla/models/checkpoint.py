"""Policy checkpoints of every policy kind: one folder, written atomically, loaded strictly.

Layout::

    DIR/config.json          {"format": ..., "policy": PolicyConfig as a dict, "env": EnvConfig as a dict}
                             (pi0.5: "format": "savla-pi05-v1", "pi05": Pi05Config as a dict)
    DIR/model.safetensors    every weight except the frozen pretrained encoders
    DIR/norm_stats.json      action / proprio statistics (savla.data.stats)
    DIR/spatial/             fusion on: the frozen spatial encoder's own checkpoint folder
    DIR/<extra files>        e.g. the SFT trainer's resume state

Frozen pretrained backbones (EfficientNet-Lite0, MiniLM) are re-loaded from their packages. A fused
policy's spatial encoder travels in ``DIR/spatial/``, or, when its weights are too large to copy
into every checkpoint (real VGGT weights), is named by absolute path; either way ``config.json``
records the SHA-256 of its files and loading checks them (:mod:`savla.models.spatial.source`), so
a copied folder loads the same policy anywhere and a retrained encoder cannot slip in. Folders
from before this (only ``policy.spatial_checkpoint``, often relative) still load, from that path
and with a warning; saving such a policy again makes it self-contained. Anything missing, corrupt
or mismatched is a one-line :class:`SavlaError`.

``env`` is the env settings the policy was trained with (:class:`savla.envs.EnvConfig`), so RL
and evaluation play the env it expects (:func:`read_env_config`; folders from before it was
recorded: the tabletop suite at ``policy.image_size``).

The format names the policy's kind (:data:`FORMATS`): :func:`load_policy` builds the small
:class:`~savla.models.policy.FlowMatchingPolicy` or LeRobot's pi0.5
(:class:`~savla.models.pi05.policy.Pi05FlowPolicy`, which needs lerobot, a separate install) from
it; a format it does not know is a one-line error, never a guess. A pi0.5 folder holds every
weight the policy has now (``pi05.weights``, the released model it started from, is not re-read).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from savla.config import from_dict, to_dict
from savla.data.stats import NormStats
from savla.envs.config import EnvConfig
from savla.errors import SavlaError
from savla.models.pi05.config import Pi05Config
from savla.models.policy import FlowMatchingPolicy, FlowPolicyBase, PolicyConfig
from savla.models.spatial.source import SpatialSource, load_record, load_verified, save_record
from savla.utils.atomic import atomic_dir
from savla.utils.weights import check_state_dict

log = logging.getLogger(__name__)

FORMAT = "savla-policy-v1"  # the small policy
PI05_FORMAT = "savla-pi05-v1"
FORMATS = {"small": (FORMAT, "policy"), "pi05": (PI05_FORMAT, "pi05")}  # policy kind -> (format, config key)
CONFIG_FILE, WEIGHTS_FILE, STATS_FILE = "config.json", "model.safetensors", "norm_stats.json"
_WARNED: set[str] = set()  # legacy fused checkpoints already warned about (once per folder and process)


def save_policy(
    policy: FlowPolicyBase, path: str | Path, extra_files: dict[str, bytes] | None = None, env: EnvConfig | None = None
) -> Path:
    """Write the checkpoint folder ``path`` of a policy of any kind atomically (replacing an older
    version); returns ``path``.

    ``env``: the settings of the env the policy was trained in (None: not recorded; readers then
    take the tabletop suite at ``policy.image_size``)."""
    path = Path(path)
    fmt, key = FORMATS[policy.kind]
    meta: dict[str, Any] = {"format": fmt, key: to_dict(policy.cfg)}
    if env is not None:
        if env.image_size != policy.cfg.image_size:
            raise SavlaError(f"env image_size={env.image_size} but the policy takes {policy.cfg.image_size}-pixel images")
        meta["env"] = to_dict(env)
    return write_policy_dir(path, policy, meta, extra_files)


def write_policy_dir(path: Path, policy: Any, meta: dict[str, Any], extra_files: dict[str, bytes] | None = None) -> Path:
    """The checkpoint folder of any savla policy (this one or a pi0.5): ``meta`` (plus the spatial
    encoder's record) as config.json, the saved weights, the normalisation stats and ``extra_files``,
    written to a temporary folder and renamed."""
    state = {k: v.detach().cpu().contiguous() for k, v in policy.saved_state_dict().items()}
    with atomic_dir(path) as tmp:
        if policy.spatial is not None:
            meta["spatial"] = save_record(policy.spatial, policy.spatial_source, tmp)
        (tmp / CONFIG_FILE).write_text(json.dumps(meta, indent=1))
        save_file(state, str(tmp / WEIGHTS_FILE))
        policy.norm_stats.save(tmp / STATS_FILE)
        for name, data in (extra_files or {}).items():
            (tmp / name).write_bytes(data)
    return path


def read_policy_config(path: str | Path) -> PolicyConfig:
    """The :class:`PolicyConfig` stored in a checkpoint folder of the small policy."""
    kind, meta = read_policy_meta(Path(path))
    if kind != "small":
        raise SavlaError(f"policy checkpoint '{path}' is a {kind} policy; this needs the small policy ({FORMAT})")
    return from_dict(PolicyConfig, meta["policy"], prefix="policy.")


def read_env_config(path: str | Path) -> EnvConfig:
    """The env settings a checkpoint's policy (of any kind) was trained with (see :func:`save_policy`)."""
    kind, meta = read_policy_meta(Path(path))
    if "env" in meta:
        return from_dict(EnvConfig, meta["env"], prefix="env.")
    key = FORMATS[kind][1]
    cfg = from_dict(PolicyConfig if kind == "small" else Pi05Config, meta[key], prefix=f"{key}.")
    return EnvConfig(image_size=cfg.image_size)  # recorded before env settings were


def _read_config_json(path: Path) -> Any:
    if not path.is_dir():
        raise SavlaError(f"policy checkpoint '{path}' does not exist (expected a folder with {CONFIG_FILE})")
    try:
        return json.loads((path / CONFIG_FILE).read_text())
    except FileNotFoundError:
        raise SavlaError(f"policy checkpoint '{path}' has no {CONFIG_FILE}; it is not a savla policy folder") from None
    except json.JSONDecodeError:
        raise SavlaError(f"policy checkpoint '{path}' has a corrupt {CONFIG_FILE}; re-save or retrain it") from None


def read_policy_meta(path: Path) -> tuple[str, dict[str, Any]]:
    """(policy kind, config.json) of a checkpoint folder of any kind; a format this version does
    not know is a one-line error naming the ones it does."""
    meta = _read_config_json(path)
    fmt = meta.get("format") if isinstance(meta, dict) else None
    kind = next((k for k, (f, _) in FORMATS.items() if f == fmt), None)
    if kind is None:
        known = ", ".join(f"{f} ({k})" for k, (f, _) in FORMATS.items())
        raise SavlaError(f"policy checkpoint '{path}' has format {fmt!r}, which this version of savla does not know "
                         f"(known: {known}); re-save it with this version of savla")
    if not isinstance(meta.get(FORMATS[kind][1]), dict):
        raise SavlaError(f"policy checkpoint '{path}' has no {FORMATS[kind][1]} settings in its {CONFIG_FILE}; re-save or retrain it")
    return kind, meta


def read_weights(path: Path, kind: str = "policy") -> dict[str, torch.Tensor]:
    """The tensors of a checkpoint folder's model.safetensors; missing or unreadable: one line."""
    weights = path / WEIGHTS_FILE
    if not weights.is_file():
        raise SavlaError(f"{kind} checkpoint '{path}' has no {WEIGHTS_FILE}")
    try:
        return load_file(str(weights))
    except (SafetensorError, OSError, ValueError) as exc:
        raise SavlaError(f"{kind} checkpoint '{path}' has a corrupt {WEIGHTS_FILE} ({exc}); re-save or retrain it") from None


def build_policy(cfg: PolicyConfig | Pi05Config, stats: NormStats | None = None, spatial_encoder: Any = None,
                 spatial_source: SpatialSource | None = None, load_weights: bool = True) -> Any:
    """A fresh policy of the kind ``cfg`` configures (the small one, or pi0.5 when lerobot is
    installed). ``load_weights=False``: pi0.5 skips ``pi05.weights`` (the caller brings weights)."""
    if isinstance(cfg, PolicyConfig):
        return FlowMatchingPolicy(cfg, stats, spatial_encoder, spatial_source)
    return require_pi05()(cfg, stats, spatial_encoder, spatial_source, load_weights=load_weights)


def require_pi05() -> type:
    """``Pi05FlowPolicy``; without lerobot, the backbone's one-line SavlaError saying how to install it."""
    from savla.models.pi05.policy import Pi05FlowPolicy  # the pi0.5 extra (.venv-pi05)

    return Pi05FlowPolicy


def load_policy(path: str | Path, device: str | torch.device = "cpu") -> Any:
    """Re-build a policy of the kind its folder records; every saved weight must match exactly (strict)."""
    path = Path(path)
    kind, meta = read_policy_meta(path)
    if kind == "pi05":
        return _load_pi05(path, meta).to(device).eval()
    stats = NormStats.load(path / STATS_FILE)
    cfg = from_dict(PolicyConfig, meta["policy"], prefix="policy.")
    state = read_weights(path)
    policy = FlowMatchingPolicy(cfg, stats, *_spatial_of(cfg, meta, path))
    load_weights_strict(policy, state, str(path))
    return policy.to(device).eval()


def _load_pi05(path: Path, meta: dict[str, Any]) -> Any:
    require_pi05()  # without lerobot: say how to install it before reading anything else
    cfg = from_dict(Pi05Config, meta["pi05"], prefix="pi05.")
    stats = NormStats.load(path / STATS_FILE)
    state = read_weights(path, "pi0.5")
    encoder, source = None, None
    if cfg.fusion == "on":
        source = load_record(meta.get("spatial"), path)
        encoder = load_verified(source, f"pi0.5 checkpoint '{path}'")
    policy = build_policy(cfg, stats, encoder, source, load_weights=False)
    dtypes = {k: v.dtype for k, v in policy.saved_state_dict().items()}
    if any(v.dtype != dtypes.get(k, v.dtype) for k, v in state.items()):
        raise SavlaError(f"pi0.5 checkpoint '{path}' holds weights of another dtype than pi05.dtype={cfg.dtype}")
    load_weights_strict(policy, state, str(path), kind="pi0.5", hint="it was saved by another pi0.5 configuration")
    return policy


def _spatial_of(cfg: PolicyConfig, meta: dict[str, Any], path: Path) -> tuple[Any, SpatialSource | None]:
    """(encoder, source) of a fused checkpoint, hash-checked; (None, None) lets the policy load
    ``cfg.spatial_checkpoint`` itself (fusion off, or a folder saved before encoders travelled)."""
    if cfg.fusion != "on":
        return None, None
    if "spatial" not in meta:
        if not Path(str(cfg.spatial_checkpoint)).exists():
            raise SavlaError(f"policy checkpoint '{path}' predates checkpoints that carry their spatial encoder, and its "
                             f"encoder '{cfg.spatial_checkpoint}' is not there (a relative path counts from the working "
                             "directory); run from the folder it was trained in, or load and save it there once")
        if str(path.resolve()) not in _WARNED:
            _WARNED.add(str(path.resolve()))
            log.warning("policy checkpoint '%s' only names its spatial encoder (%s) and holds no hash of it: it is read "
                        "from that path as it is now; save the policy again to make the checkpoint self-contained",
                        path, cfg.spatial_checkpoint)
        return None, None
    source = load_record(meta["spatial"], path)
    return load_verified(source, f"policy checkpoint '{path}'"), source


def check_same_spatial(policy: FlowPolicyBase, path: str | Path) -> None:
    """Fail unless ``policy`` runs on the spatial encoder stored in checkpoint ``path`` (a resumed
    run must not continue on an encoder retrained in place since it started)."""
    path = Path(path)
    kind, meta = read_policy_meta(path)
    if policy.spatial is None or "spatial" not in meta:
        return
    stored = load_verified(load_record(meta["spatial"], path), f"policy checkpoint '{path}'").state_dict()
    own = policy.spatial.state_dict()
    if stored.keys() != own.keys() or not all(torch.equal(stored[k], own[k].cpu()) for k in own):
        key = FORMATS[kind][1]
        raise SavlaError(f"the spatial encoder at {key}.spatial_checkpoint={policy.cfg.spatial_checkpoint} is not the one "
                         f"checkpoint '{path}' was trained on; restore it (a copy is in {path / 'spatial'}) or start a new run")


def load_weights_strict(policy: FlowPolicyBase, state: dict[str, torch.Tensor], where: str, kind: str = "policy",
                        hint: str = "it was saved by another model") -> None:
    """Load ``state`` into every saved (non-pretrained) weight; missing, extra or mis-shaped keys fail."""
    check_state_dict(policy.saved_state_dict(), state, f"{kind} checkpoint '{where}'", hint)
    result = policy.load_state_dict(state, strict=False)
    skip = policy.frozen_pretrained_prefixes()
    left = [k for k in result.missing_keys if not k.startswith(skip)]
    if left or result.unexpected_keys:
        raise SavlaError(f"{kind} checkpoint '{where}' did not load cleanly (missing {left[:3]}, unexpected {result.unexpected_keys[:3]})")
