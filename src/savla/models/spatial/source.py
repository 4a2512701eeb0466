"""Which spatial-encoder weights a fused policy runs on, pinned by content hash.

A fused policy checkpoint must give the same policy wherever its folder is copied, and must not
change when the encoder it was trained on is retrained in place. So a checkpoint either carries
its encoder (``DIR/spatial/``: ``config.json`` + ``model.safetensors`` for savla's encoder,
``vggt.json`` + ``model.safetensors`` for a VGGT aggregator) or, for weights too large to copy
into every checkpoint (VGGT-1B is about 4.7 GB), names them by absolute path. Either way the
SHA-256 of every file is recorded and checked before the weights are used; a missing or changed
file is a one-line :class:`SavlaError`.

A :class:`SpatialSource` says where a loaded encoder's files are and what their hashes were when
it was loaded; the policy keeps one (``FlowMatchingPolicy.spatial_source``), so saving a policy
never has to trust the files' current state.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from safetensors.torch import save_file
from torch import nn

from savla.errors import SavlaError
from savla.models.spatial.checkpoint import load_spatial_encoder, write_spatial
from savla.models.spatial.encoder import SpatialEncoder
from savla.models.spatial.vggt import SIZES_FILE, WEIGHT_FILES, VGGTSpatialEncoder, is_vggt_path

EMBED_DIR = "spatial"  # inside a policy checkpoint folder
EMBED_MAX_BYTES = 512 * 2**20
"""Encoders up to this many bytes of weights travel inside every checkpoint; larger ones (real
VGGT weights) are referenced by absolute path + hash, since RL writes a checkpoint every few
iterations and a copy per checkpoint would cost gigabytes each time."""

_HASH_CACHE: dict[tuple[str, int, int], str] = {}


@dataclass(frozen=True)
class SpatialSource:
    """The files a spatial encoder was read from: ``path`` (absolute) and ``sha256`` of each file
    by its name inside ``path`` (``""`` when ``path`` is a weights file itself)."""

    path: str
    sha256: dict[str, str]

    def files(self) -> dict[str, Path]:
        root = Path(self.path)
        return {name: (root / name if name else root) for name in self.sha256}


def file_sha256(path: Path) -> str:
    """Hex SHA-256 of a file, remembered per (path, size, mtime) so a process hashes a large
    weights file once, however many policies it loads."""
    st = path.stat()
    key = (str(path), st.st_size, st.st_mtime_ns)
    if key not in _HASH_CACHE:
        h = hashlib.sha256()
        with path.open("rb") as f:
            for block in iter(lambda: f.read(1 << 22), b""):
                h.update(block)
        _HASH_CACHE[key] = h.hexdigest()
    return _HASH_CACHE[key]


def _encoder_files(path: Path) -> list[str]:
    """Names (inside ``path``) of the files that define the encoder at ``path``."""
    if not path.is_dir():
        return [""]
    if is_vggt_path(path):
        weights = next((f for f in WEIGHT_FILES if (path / f).is_file()), WEIGHT_FILES[0])
        return [weights] + ([SIZES_FILE] if (path / SIZES_FILE).is_file() else [])
    return ["config.json", "model.safetensors"]


def describe(path: str | Path) -> SpatialSource:
    """The :class:`SpatialSource` of the encoder files at ``path`` as they are now."""
    root = Path(path).resolve()
    hashes: dict[str, str] = {}
    for name in _encoder_files(root):
        f = root / name if name else root
        if not f.is_file():
            raise SavlaError(f"spatial encoder '{path}' lacks {f.name}; pass a folder written by `savla train spatial` "
                             "or a VGGT model.pt")
        hashes[name] = file_sha256(f)
    return SpatialSource(str(root), hashes)


def verify(source: SpatialSource, where: str) -> None:
    """Fail in one line unless every file of ``source`` exists with its recorded hash."""
    for name, f in source.files().items():
        if not f.is_file():
            raise SavlaError(f"{where}: spatial encoder file '{f}' is missing; restore it or re-save the policy "
                             "from a run that still has its encoder")
        if file_sha256(f) != source.sha256[name]:
            raise SavlaError(f"{where}: spatial encoder file '{f}' does not match the hash recorded with the policy "
                             "(changed or corrupt); restore the original file or retrain the policy on the new encoder")


def load_verified(source: SpatialSource, where: str) -> nn.Module:
    """The frozen encoder of ``source`` after its files pass :func:`verify`."""
    verify(source, where)
    return load_spatial_encoder(source.path)


def weight_bytes(module: nn.Module) -> int:
    return sum(t.numel() * t.element_size() for t in module.state_dict().values())


def embed(encoder: nn.Module, folder: Path) -> dict[str, str]:
    """Write ``encoder`` into the new folder ``folder``; returns the hashes of the files written."""
    folder.mkdir()
    if isinstance(encoder, SpatialEncoder):
        write_spatial(encoder, folder)
    elif isinstance(encoder, VGGTSpatialEncoder):
        (folder / SIZES_FILE).write_text(json.dumps(dataclasses.asdict(encoder.cfg), indent=1))
        state = {k: v.detach().cpu().contiguous() for k, v in encoder.aggregator.state_dict().items()}
        save_file(state, str(folder / "model.safetensors"))
    else:
        raise SavlaError(f"cannot store a spatial encoder of type {type(encoder).__name__} in a policy checkpoint")
    return {f.name: file_sha256(f) for f in sorted(folder.iterdir())}


def save_record(encoder: nn.Module, source: SpatialSource | None, checkpoint_tmp: Path) -> dict[str, Any]:
    """Store the encoder with a policy checkpoint being written in ``checkpoint_tmp``; returns the
    record for the checkpoint's ``config.json`` (see :func:`load_record`)."""
    if weight_bytes(encoder) <= EMBED_MAX_BYTES:
        return {"embedded": EMBED_DIR, "sha256": embed(encoder, checkpoint_tmp / EMBED_DIR)}
    if source is None:
        raise SavlaError("the policy's spatial encoder is too large to copy into its checkpoint and was not loaded "
                         "from a file; build the policy from policy.spatial_checkpoint=PATH")
    return {"path": source.path, "sha256": dict(source.sha256)}


def load_record(record: Any, checkpoint: Path) -> SpatialSource:
    """The :class:`SpatialSource` a checkpoint's ``spatial`` record names (its own ``spatial/``
    folder, or an absolute path); a malformed record is a one-line error."""
    ok = isinstance(record, dict) and isinstance(record.get("sha256"), dict) and (
        isinstance(record.get("embedded"), str) or isinstance(record.get("path"), str))
    if not ok:
        raise SavlaError(f"policy checkpoint '{checkpoint}' has a malformed 'spatial' entry in config.json; re-save it")
    if "embedded" in record:
        return SpatialSource(str((checkpoint / record["embedded"]).resolve()), dict(record["sha256"]))
    return SpatialSource(str(record["path"]), dict(record["sha256"]))

