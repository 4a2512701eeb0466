"""Cached pipeline stages: a stage whose config matches a finished earlier run is reused, not rerun.

A stage folder is ``ROOT/<stage>/<hash of its config and its inputs>``; it counts as finished when
``stage.json`` exists there (written last, atomically). So an interrupted stage is simply run again,
and a second ``savla quickstart`` or ``savla experiment`` reuses demos, encoders and checkpoints.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from savla.utils.atomic import atomic_write_text

log = logging.getLogger(__name__)


def config_hash(payload: Any) -> str:
    """A short stable hash of a JSON-able payload (key order does not matter)."""
    blob = json.dumps(payload, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:12]


def run_stage(
    root: str | Path,
    stage: str,
    payload: dict[str, Any],
    fn: Callable[[Path], dict[str, Any]],
) -> tuple[Path, dict[str, Any], bool]:
    """Run ``fn(folder) -> result`` unless a finished stage with the same payload exists.

    Returns (folder, result, reused).
    """
    folder = Path(root) / stage / config_hash(payload)
    marker = folder / "stage.json"
    if marker.is_file():
        log.info("reusing %s from %s", stage, folder)
        return folder, json.loads(marker.read_text())["result"], True
    folder.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    result = fn(folder)
    wall = round(time.time() - t0, 1)
    atomic_write_text(marker, json.dumps({"stage": stage, "payload": payload, "wall_s": wall, "result": result}, indent=1, default=str))
    return folder, result, False


@dataclass
class Stages:
    """Runs cached stages and keeps their wall times: in this run (a reused stage: its lookup) and
    when they were computed (from the stage's own record), so a rerun still reports the real cost."""

    root: Path
    timings: dict[str, float] = field(default_factory=dict)
    computed: dict[str, float] = field(default_factory=dict)
    ran: set[str] = field(default_factory=set)  # labels that computed (did not reuse) in this run

    @property
    def reused(self) -> list[str]:
        """Labels whose every call in this run found a finished stage."""
        return [k for k in self.timings if k not in self.ran]

    def __call__(self, stage: str, label: str, payload: dict[str, Any], fn: Callable[[Path], dict[str, Any]]) -> tuple[Path, dict[str, Any]]:
        t0 = time.time()
        folder, result, reused = run_stage(self.root, stage, payload, fn)
        wall = round(time.time() - t0, 1)
        self.timings[label] = round(self.timings.get(label, 0.0) + wall, 1)
        first = json.loads((folder / "stage.json").read_text()).get("wall_s", wall)
        self.computed[label] = round(self.computed.get(label, 0.0) + float(first), 1)
        if not reused:
            self.ran.add(label)
        log.info("[%s] %s in %.1fs -> %s", label, "reused" if reused else "done", wall, folder)
        return folder, result
