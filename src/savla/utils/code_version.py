"""A fingerprint of the code that computes a result: the content of every module of the package.

Cached pipeline stages (``savla.experiments.cache``) record it, so a stage computed by other code is
not silently taken for this code's result: a changed reward, env or model would otherwise leave a
rerun reporting what the old code produced. Content, not a git revision: it works the same for a
clone, an editable install and a wheel, and comments-only edits count as changes (the safe side).
"""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

PACKAGE_ROOT = Path(__file__).resolve().parents[1]
"""The ``savla`` package folder whose modules the fingerprint covers."""


def fingerprint(root: Path, parts: tuple[str, ...] = ()) -> str:
    """sha256 (first 12 hex digits) over the relative path and bytes of every ``*.py`` file under
    ``root`` (bytecode caches excluded), in sorted order; with ``parts`` (sub-packages or modules
    relative to ``root``, e.g. ``"envs"``, ``"train/spatial.py"``) only those."""
    paths: set[Path] = set()
    for part in parts or (".",):
        where = root / part
        if where.is_file():
            paths.add(where)
        elif where.is_dir():
            paths.update(q for q in where.rglob("*.py") if "__pycache__" not in q.parts)
        else:
            raise FileNotFoundError(f"no module or package '{part}' under {root}")
    h = hashlib.sha256()
    for path in sorted(paths):
        h.update(path.relative_to(root).as_posix().encode() + b"\0")
        h.update(path.read_bytes() + b"\0")
    return h.hexdigest()[:12]


@functools.lru_cache(maxsize=None)
def code_version(*parts: str) -> str:
    """This installation's fingerprint, of the whole package or of ``parts`` (see :func:`fingerprint`);
    computed once per process and scope, when first asked (a run asks when it starts)."""
    return fingerprint(PACKAGE_ROOT, tuple(parts))
