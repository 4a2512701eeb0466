"""Before/after evaluations of the same episodes: their pairs, overall and per cell, and the
videos of the same starts.

An evaluation folder (``savla eval`` / :func:`savla.eval.runner.run_evaluation`) holds
``eval.json`` (episode records per seed, in episode order) and ``videos/seed<S>_<i>_*.mp4`` for
the recorded episode indices. Two folders of one evaluation set (the policy before and after RL)
pair up record by record, and video ``i`` of one shows the same start as video ``i`` of the other.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from savla.errors import SavlaError
from savla.eval.stats import PairedComparison, paired_by_group, paired_comparison

VIDEO_NAME = re.compile(r"seed(-?\d+)_(\d+)_.*\.mp4")
CELL_KEY = ("task", "family")  # the table's rows: levels pooled, so a row holds more than a handful of episodes


def episode_records(eval_dir: str | Path) -> dict[int, list[dict[str, Any]]]:
    """``eval.json``'s episode records per seed (seeds ascending, episodes in evaluation order)."""
    path = Path(eval_dir) / "eval.json"
    if not path.is_file():
        raise SavlaError(f"'{eval_dir}' holds no eval.json; pass the folder an evaluation wrote")
    episodes = json.loads(path.read_text())["episodes"]
    return {int(s): list(recs) for s, recs in sorted(episodes.items(), key=lambda kv: int(kv[0]))}


def cell_name(rec: Mapping[str, Any], key: Sequence[str] = CELL_KEY) -> str:
    """``left-cube-plate / camera``: a table row's name."""
    return " / ".join(str(rec[k]) for k in key)


@dataclass
class PairedSet:
    """One evaluation set played before and after RL."""

    name: str
    before_dir: Path
    after_dir: Path
    before_by_seed: dict[int, list[dict[str, Any]]]  # episode records per seed, in evaluation order
    after_by_seed: dict[int, list[dict[str, Any]]]
    overall: PairedComparison  # over every seed's episodes
    cells: dict[str, PairedComparison]  # per task / family

    @property
    def before(self) -> list[dict[str, Any]]:
        """Every seed's records, seed after seed."""
        return [r for recs in self.before_by_seed.values() for r in recs]

    @property
    def after(self) -> list[dict[str, Any]]:
        return [r for recs in self.after_by_seed.values() for r in recs]

    @classmethod
    def load(cls, name: str, before_dir: str | Path, after_dir: str | Path) -> PairedSet:
        b_seeds, a_seeds = episode_records(before_dir), episode_records(after_dir)
        if list(b_seeds) != list(a_seeds):
            raise SavlaError(f"{name}: before and after evaluated different seeds ({list(b_seeds)} vs {list(a_seeds)})")
        before = [r for recs in b_seeds.values() for r in recs]
        after = [r for recs in a_seeds.values() for r in recs]
        if not before:
            raise SavlaError(f"{name}: the evaluation in '{before_dir}' holds no episodes")
        try:
            overall = paired_comparison(before, after)
        except ValueError as err:
            raise SavlaError(f"{name}: {err}; evaluate both policies on the same episode list") from err
        labelled = [dict(r, cell=cell_name(r)) for r in before], [dict(r, cell=cell_name(r)) for r in after]
        cells = {str(k): v for k, v in paired_by_group(*labelled, "cell").items()}
        return cls(name, Path(before_dir), Path(after_dir), b_seeds, a_seeds, overall, cells)

    def families(self) -> list[str]:
        """Perturbation families in the order the set lists them."""
        return list(dict.fromkeys(r["family"] for r in self.before))

    def video_pairs(self) -> list[tuple[Path, Path, dict[str, Any], dict[str, Any]]]:
        """(before video, after video, before record, after record) for each episode both recorded."""
        after_videos = {_video_key(p): p for p in (self.after_dir / "videos").glob("*.mp4") if _video_key(p)}
        out = []
        for path in sorted((self.before_dir / "videos").glob("*.mp4")):
            key = _video_key(path)
            if key is None or key not in after_videos:
                continue
            seed, i = key
            out.append((path, after_videos[key], self.before_by_seed[seed][i], self.after_by_seed[seed][i]))
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"overall": self.overall.to_dict(), "cells": {k: v.to_dict() for k, v in self.cells.items()},
                "before_dir": str(self.before_dir), "after_dir": str(self.after_dir)}


def _video_key(path: Path) -> tuple[int, int] | None:
    m = VIDEO_NAME.fullmatch(path.name)
    return (int(m.group(1)), int(m.group(2))) if m else None


def perturbation_text(rec: Mapping[str, Any]) -> str:
    """``camera:3`` / ``none`` for a record."""
    return "none" if rec["family"] == "none" else f"{rec['family']}:{rec['level']}"
