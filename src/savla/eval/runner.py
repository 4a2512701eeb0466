"""``savla eval``: evaluate a checkpoint on an evaluation set, over seeds, and write the results.

Outputs in ``out_dir``: ``eval.json`` (every episode record + the summary), ``eval.md`` (tables by
family, family:level and task), and for the first episodes an mp4 and an 8-keyframe strip.
"""

from __future__ import annotations

import json
import logging
import re
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from savla.errors import SavlaError
from savla.eval.evaluate import evaluate
from savla.eval.media import keyframe_strip, write_video
from savla.eval.summary import breakdown_table, family_table, summarize
from savla.utils.atomic import atomic_write_text

log = logging.getLogger(__name__)


@dataclass
class EvalConfig:
    """What to evaluate and how much of it."""

    checkpoint: str = ""  # policy checkpoint folder (savla train sft / rl output)
    suite: str = "tabletop"  # env suite
    tasks: list[str] = field(default_factory=list)  # empty = every task of the suite
    perturb: str = "none,camera:1-5,robot_init:1-5"  # families and levels: "none", "camera:1-5", "layout:3"
    samples_per_cell: int = 2  # episodes per (task, family, level) per seed
    seeds: list[int] = field(default_factory=lambda: [0])  # evaluation seeds (mean +- std over them)
    num_envs: int = 2  # parallel env workers
    image_size: int = 64
    videos: int = 2  # episodes per seed saved as video + keyframe strip
    noise: str = "ode"  # evaluation is deterministic
    eval_offset: int = 1000  # evaluation sets are drawn from seed + eval_offset, apart from training subsets
    out_dir: str = "runs/eval"

    def __post_init__(self) -> None:
        if self.samples_per_cell < 1:
            raise ValueError("samples_per_cell must be >= 1")
        if self.num_envs < 1:
            raise ValueError("num_envs must be >= 1")
        if not self.seeds:
            raise ValueError("seeds must name at least one seed")
        parse_perturb_cells(self.perturb)


def parse_perturb_cells(text: str) -> list[tuple[str, int]]:
    """``"none,camera:1-5,robot_init:3"`` -> [("none", 0), ("camera", 1), ..., ("robot_init", 3)]."""
    from savla.envs import PERTURBATION_FAMILIES

    cells: list[tuple[str, int]] = []
    for part in [p.strip() for p in text.split(",") if p.strip()]:
        if part == "none":
            cells.append(("none", 0))
            continue
        m = re.fullmatch(r"([a-z_]+):(\d)(?:-(\d))?", part)
        if not m:
            raise SavlaError(f"perturbation '{part}' must look like 'none', 'camera:3' or 'camera:1-5'")
        fam, lo, hi = m.group(1), int(m.group(2)), int(m.group(3) or m.group(2))
        if fam not in PERTURBATION_FAMILIES:
            raise SavlaError(f"unknown perturbation family '{fam}'; choose from {', '.join(PERTURBATION_FAMILIES)}")
        if not 1 <= lo <= hi <= 5:
            raise SavlaError(f"perturbation levels in '{part}' must be within 1-5")
        cells += [(fam, lvl) for lvl in range(lo, hi + 1)]
    if not cells:
        raise SavlaError("no perturbation cells given; use e.g. 'none,camera:1-5'")
    return cells


def build_eval_specs(cfg: EvalConfig, seed: int, exclude: Iterable[Any] = ()) -> list[Any]:
    """The evaluation episodes of one seed, minus any episode of ``exclude`` (a training subset).

    Evaluation sets are drawn from ``seed + eval_offset`` so they do not coincide with training
    subsets drawn from other seeds; ``exclude`` makes that a guarantee, not a likelihood.
    """
    from savla.envs import list_tasks
    from savla.envs.eval_sets import make_eval_set

    tasks = cfg.tasks or list_tasks(cfg.suite)
    banned = {(s.task, s.family, s.level, s.sample) for s in exclude}
    specs = [
        spec
        for fam, lvl in parse_perturb_cells(cfg.perturb)
        for spec in make_eval_set(tasks, [fam], [max(lvl, 1)], cfg.samples_per_cell, seed=seed + cfg.eval_offset)
    ]
    kept = [s for s in specs if (s.task, s.family, s.level, s.sample) not in banned]
    if len(kept) < len(specs):
        log.info("dropped %d evaluation episodes that are in the training subset", len(specs) - len(kept))
    return kept


def run_evaluation(cfg: EvalConfig, policy: Any | None = None, exclude: Iterable[Any] = ()) -> dict[str, Any]:
    """Evaluate ``policy`` (or the checkpoint in ``cfg``) and write ``eval.json`` / ``eval.md``.

    ``exclude``: episode specs that must not be evaluated (e.g. the RL few-shot training subset).
    """
    exclude = list(exclude)
    if policy is None:
        from savla.models.checkpoint import load_policy

        policy = load_policy(cfg.checkpoint)
    cells = parse_perturb_cells(cfg.perturb)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    records_by_seed: dict[int, list[dict[str, Any]]] = {}
    t0 = time.time()
    for seed in cfg.seeds:
        specs = build_eval_specs(cfg, seed, exclude)
        records = evaluate(
            lambda obs: policy.act(obs),
            specs,
            n_exec=policy.cfg.n_exec,
            num_envs=cfg.num_envs,
            seed=seed * 100_003,
            record_frames=cfg.videos,
            env_kwargs={"image_size": cfg.image_size},
        )
        for i, rec in enumerate(records[: cfg.videos]):
            if rec.frames:
                stem = out / "videos" / f"seed{seed}_{i:02d}_{rec.task}_{rec.family}{rec.level}_{'ok' if rec.success else 'fail'}"
                write_video(rec.frames, stem.with_suffix(".mp4"))
                keyframe_strip(rec.frames, stem.with_suffix(".png"))
        records_by_seed[seed] = [r.to_dict() for r in records]
    summary = summarize(records_by_seed)
    summary["wall_s"] = round(time.time() - t0, 1)
    families = list(dict.fromkeys(f for f, _ in cells))
    md = (
        f"# Evaluation of `{cfg.checkpoint or 'policy'}`\n\n"
        f"{summary['episodes']} episodes over seeds {cfg.seeds}; success % mean ± std over seeds.\n\n"
        + family_table({"policy": summary}, families)
        + "\n## By family and level\n\n" + breakdown_table(summary, "levels")
        + "\n## By task\n\n" + breakdown_table(summary, "tasks")
    )
    atomic_write_text(out / "eval.md", md)
    atomic_write_text(out / "eval.json", json.dumps({"summary": summary, "episodes": records_by_seed}, indent=1, default=_json_default))
    return summary


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.integer, np.floating, np.bool_)):
        return o.item()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")
