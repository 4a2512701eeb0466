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


def fingerprint(root: Path) -> str:
    """sha256 (first 12 hex digits) over the relative path and bytes of every ``*.py`` file under
    ``root`` (bytecode caches excluded), in sorted order."""
    h = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*.py") if "__pycache__" not in p.parts):
        h.update(path.relative_to(root).as_posix().encode() + b"\0")
        h.update(path.read_bytes() + b"\0")
    return h.hexdigest()[:12]


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """This installation's fingerprint (computed once per process: the files do not change under a run)."""
    return fingerprint(PACKAGE_ROOT)
