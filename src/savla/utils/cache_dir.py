"""Where derived data is cached: rendered spatial-pretraining scenes and frozen SFT features.

Both caches are keyed by what they were computed from, so reusing one is always correct; they
only live outside a run folder so that later runs skip the work. ``SAVLA_CACHE_DIR`` moves every
cache under one other folder (the test suite points it at a temporary one, so ``make test``
leaves the working copy's ``runs/`` alone); ``make clean`` removes the default locations.
"""

from __future__ import annotations

import os
from pathlib import Path

CACHE_ENV = "SAVLA_CACHE_DIR"


def cache_location(name: str, default: str) -> str:
    """``$SAVLA_CACHE_DIR/name`` when that variable is set, else ``default`` (relative to the cwd).

    The defaults stay where earlier versions put them, so configs saved with them (and stage
    caches keyed by those configs) keep matching.
    """
    root = os.environ.get(CACHE_ENV)
    return str(Path(root) / name) if root else default
