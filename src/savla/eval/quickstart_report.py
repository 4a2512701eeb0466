"""The sections of the quickstart report, each as markdown lines plus the figures it links.

Everything is rebuilt from run folders: the paired evaluation sets (:mod:`savla.eval.paired`),
the RL run's ``metrics.jsonl``, ``config.yaml`` and checkpoints, and the recorded videos.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from savla import config as config_lib
from savla.eval.media import before_after_strip, before_after_video, outcome_text, read_video
from savla.eval.paired import PairedSet, perturbation_text
from savla.eval.phases import plot_expert_phases
from savla.eval.plots import plot_rl_curve
from savla.eval.summary import family_table, paired_table, plural, summarize
from savla.rewards import DenseRewardConfig
from savla.utils.run_dir import read_metrics

MIN_FRAME_PX = 128  # frames in the report are at least this high
STRIP_FRAMES = 6
MAX_PAIRS = 3  # recorded starts shown per evaluation set (see :func:`shown_pairs`)


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-") or "set"


def final_iteration(rl_run: Path) -> int:
    """Policy updates behind the run's final checkpoint (``checkpoints/iter_N``), else its logged iterations."""
    iters = [int(p.name.split("_")[1]) for p in (rl_run / "checkpoints").glob("iter_*") if p.name.split("_")[1].isdigit()]
    if iters:
        return max(iters)
    rows = read_metrics(rl_run)
    return rows[-1]["step"] + 1 if rows else 0


def rl_text(rl_run: Path) -> str:
    """``4 PPO iterations, noise scan, reward dense`` from the run's saved config."""
    cfg = _run_config(rl_run)
    parts = [plural(final_iteration(rl_run), "PPO iteration")]
    if cfg:
        parts += [f"noise {cfg.get('noise', {}).get('mode', '?')}", f"reward {cfg.get('reward', {}).get('kind', '?')}"]
    return ", ".join(parts) + f" (run folder `{rl_run}`)"


def _run_config(rl_run: Path) -> dict[str, Any]:
    path = rl_run / "config.yaml"
    return config_lib.load_yaml(path) if path.is_file() else {}


def provenance_lines(provenance: Mapping[str, Any]) -> list[str]:
    """One bullet per entry of where the policy RL started from came from."""
    if not provenance:
        return ["(not recorded)"]
    fmt = lambda v: json.dumps(v, default=str) if isinstance(v, (dict, list)) else str(v)  # noqa: E731
    return [f"- {k}: {fmt(v)}" for k, v in provenance.items()]


# --- success tables ------------------------------------------------------------------------------
def tables_section(sets: Mapping[str, PairedSet]) -> list[str]:
    """Per set: the method's table (success per family) and the per-cell paired table."""
    lines = ["## Success before and after RL (%), on the same episodes", "",
             "Per family: mean ± std over evaluation seeds where there are several; per cell: episodes pooled.", ""]
    for name, s in sets.items():
        rows = {"before RL (SFT)": s.before_by_seed, "after RL (SA-VLA RL)": s.after_by_seed}
        lines += [
            f"### {name}", "",
            family_table({k: summarize(v) for k, v in rows.items()}, s.families()),
            paired_table({**s.cells, "all": s.overall}, label="Task / perturbation"),
        ]
    lines += [
        "n: episodes behind a row (all levels of a family pooled). 95% CI: Wilson interval over episodes. "
        "better / worse: episodes solved only after / only before RL; p: two-sided exact sign test on those "
        "(McNemar's exact test), the evidence that RL changed the outcome.",
        "",
    ]
    return lines


# --- RL curve ------------------------------------------------------------------------------------
def rl_curve_lines(
    rl_run: Path, sets: Mapping[str, PairedSet], curves: Mapping[str, Sequence[Mapping[str, Any]] | None], out: Path
) -> list[str]:
    """The RL learning curve: the plays per iteration, and evaluation points per set (its ``curve``
    where given, else the before and after evaluations at the first and the final iteration)."""
    last = final_iteration(rl_run)
    points: dict[str, list[dict[str, Any]]] = {}
    for name, s in sets.items():
        given = curves.get(name)
        if given:
            points[name] = [dict(p) for p in given]
        else:
            points[name] = [{"step": 0, "success_rate": s.overall.before.mean, "ci95": list(s.overall.before.ci95)},
                            {"step": last, "success_rate": s.overall.after.mean, "ci95": list(s.overall.after.ci95)}]
    png = plot_rl_curve(rl_run, out, points)
    if png is None:
        return ["(the RL run logged no metrics)", ""]
    return [
        f"![RL learning curve]({png.name})", "",
        "Left: success of the RL plays per iteration (start success: every env worker's first episode of "
        "the iteration, so each start weighs the same; dashed: all episodes played) and of the evaluations "
        "(95% Wilson intervals). Right: mean return of the plays under the RL reward.", "",
    ]


# --- dense reward of one episode -----------------------------------------------------------------
def phase_lines(rl_run: Path, sets: Mapping[str, PairedSet], task: str, out: Path) -> list[str]:
    """The RL run's dense reward along one scripted-expert episode on the first recorded start's
    task and perturbation (about a second of simulation)."""
    cfg = _run_config(rl_run).get("reward", {})
    reward = config_lib.from_dict(DenseRewardConfig, cfg.get("dense", {}))
    pairs = [p for s in sets.values() for p in s.video_pairs()]
    rec = pairs[0][2] if pairs else {"task": task, "family": "none", "level": 0, "sample": 0}
    pert = perturbation_text(rec)
    res = plot_expert_phases(rec["task"], out, perturb=None if pert == "none" else pert, sample=int(rec["sample"]), reward=reward)
    kind = cfg.get("kind", "dense")
    return [
        f"![dense reward of one episode]({Path(res['out']).name})", "",
        f"The scripted expert on {res['task']} (perturbation {pert}), {res['steps']} steps, "
        f"{'success' if res['success'] else 'no success'}; phases start at steps "
        f"{', '.join(f'{k} {v}' for k, v in res['phase_start'].items())}; total reward {res['total_reward']:g}. "
        f"Reward constants of the RL run (which trained with reward `{kind}`). Panels: distances, gripper, "
        "phase, step reward with the cumulative reward.", "",
    ]


# --- the same starts before and after ------------------------------------------------------------
Pair = tuple[Path, Path, dict[str, Any], dict[str, Any]]


def by_change(pairs: Sequence[Pair]) -> tuple[list[Pair], list[Pair], list[Pair]]:
    """The recorded starts solved only after RL, only before, and either both times or neither."""
    gained = [p for p in pairs if p[3]["success"] and not p[2]["success"]]
    lost = [p for p in pairs if p[2]["success"] and not p[3]["success"]]
    same = [p for p in pairs if p[2]["success"] == p[3]["success"]]
    return gained, lost, same


def shown_pairs(pairs: Sequence[Pair], k: int = MAX_PAIRS) -> list[Pair]:
    """Which of the recorded starts (picked by index, before any outcome was known) the report shows:
    what RL changed first, so a reader sees a gain when there is one, but a loss too when there is
    one: up to ``k - 1`` starts solved only after RL, then one solved only before, then unchanged ones,
    in recorded order within each kind (filled from the others when a kind runs short)."""
    gained, lost, same = by_change(pairs)
    first = gained[: max(k - 1, 1)] + lost[:1]
    rest = [p for p in [*gained, *lost, *same] if p not in first]
    return (first + rest)[:k]


def recorded_text(pairs: Sequence[Pair], shown: int) -> str:
    """How the shown starts relate to all recorded ones."""
    gained, lost, same = by_change(pairs)
    return (f"{plural(len(pairs), 'start')} recorded (spread evenly over the set, chosen before any outcome was known): "
            f"{len(gained)} solved only after RL, {len(lost)} only before, {len(same)} unchanged. Shown: "
            f"{shown}, those RL changed first.")


def media_section(sets: Mapping[str, PairedSet], root: Path, media: Path) -> list[str]:
    """Per set, up to :data:`MAX_PAIRS` recorded starts (:func:`shown_pairs`): a labelled keyframe
    strip of the episode before and after RL, and both videos side by side."""
    lines: list[str] = []
    for name, s in sets.items():
        recorded = s.video_pairs()
        pairs = shown_pairs(recorded)
        lines += [f"### {name}", ""]
        if not pairs:
            lines += ["(no episode recorded in both evaluations)", ""]
        else:
            lines += [recorded_text(recorded, len(pairs)), ""]
        sizes = set()
        for b_path, a_path, b_rec, a_rec in pairs:
            b, a = read_video(b_path), read_video(a_path)
            sizes.add(b[0].shape[0])
            title = (f"{b_rec['task']}  |  perturbation {perturbation_text(b_rec)}  |  sample {b_rec['sample']}  |  "
                     f"before {'✓' if b_rec['success'] else '✗'}  after {'✓' if a_rec['success'] else '✗'}")
            labels = (outcome_text(b_rec["success"], b_rec["steps"]), outcome_text(a_rec["success"], a_rec["steps"]))
            stem = media / f"{_slug(name)}_{'_'.join(b_path.stem.split('_')[:2])}"  # e.g. held-out-starts_seed0_03
            strip = before_after_strip(b, a, stem.with_suffix(".png"), title, labels, k=STRIP_FRAMES, min_size=MIN_FRAME_PX)
            video = before_after_video(b, a, stem.with_suffix(".mp4"), title, labels, min_size=MIN_FRAME_PX)
            lines += [f"![{title}]({strip.relative_to(root)})", "",
                      f"[side-by-side video]({video.relative_to(root)}) · as recorded: "
                      f"[before]({os.path.relpath(b_path, root)}), [after]({os.path.relpath(a_path, root)})", ""]
        if sizes:
            lines += [frames_caption(min(sizes)), ""]
    return lines


def frames_caption(size: int) -> str:
    """What the strips' pixels are: recorded frames, enlarged (and by how much) or not."""
    factor = max(1, -(-MIN_FRAME_PX // size))
    grown = f", enlarged x{factor} by nearest neighbour (each square is one recorded pixel)" if factor > 1 else ""
    return (f"Frames: the recorded {size} px agentview images{grown}; {STRIP_FRAMES} frames evenly spaced from each "
            "episode's first to its last step.")
