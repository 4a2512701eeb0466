"""Reports (markdown tables + matplotlib PNGs + JSON) rebuilt from run folders alone.

Three kinds of folder are understood:

- an experiment run (``results.json`` from ``savla experiment``): its tables, curves with a band
  of one std over seeds, rollout media; written into the folder itself;
- an evaluation (``eval.json`` from ``savla eval``): success per family, level and task;
- an RL run (``metrics.jsonl`` from ``savla train rl``): its learning curve and last metrics.

Numbers are recomputed from the episode records every time, never copied from an earlier report.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from savla.errors import SavlaError
from savla.eval.plots import plot_band_curves, plot_rl_curve
from savla.eval.stats import mean_std
from savla.eval.summary import (
    FAMILY_TITLES,
    breakdown_table,
    ci_text,
    family_table,
    summarize,
)
from savla.utils.atomic import atomic_write_text
from savla.utils.run_dir import read_metrics

log = logging.getLogger(__name__)

RESULTS_FILE = "results.json"
TRAIN_KEY = "rollout/success_rate"
START_KEY = "rollout/start_success_rate"  # one episode per worker and iteration: each start weighs the same


def classify(run_dir: str | Path) -> str:
    """``experiment`` | ``eval`` | ``rl``, by the files the folder holds."""
    d = Path(run_dir)
    if (d / RESULTS_FILE).is_file():
        return "experiment"
    if (d / "eval.json").is_file():
        return "eval"
    if (d / "metrics.jsonl").is_file():
        return "rl"
    raise SavlaError(f"'{d}' holds no results.json, eval.json or metrics.jsonl; pass an experiment, eval or RL run folder")


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-") or "arm"


def _pct(v: float | None) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.1f}"


# ----------------------------------------------------------------------------- curves over seeds
def band(per_seed: Sequence[Sequence[tuple[int, float]]]) -> tuple[list[float], list[float], list[float]]:
    """(steps, mean, std) over seeds at the steps every seed has; std is the sample std (0 for one seed)."""
    if not per_seed:
        return [], [], []
    common = set.intersection(*({s for s, _ in pts} for pts in per_seed))
    steps = sorted(common)
    table = [dict(pts) for pts in per_seed]
    means, stds = [], []
    for s in steps:
        m, sd = mean_std([t[s] for t in table])
        means.append(m)
        stds.append(sd)
    return [float(s) for s in steps], means, stds


def _train_points(seed_result: Mapping[str, Any]) -> list[tuple[int, float]]:
    """Rollout success per iteration: of every worker's first episode where the run logged it (runs
    before that metric: of every episode that ended, which counts quick successes more often)."""
    rows = seed_result.get("train_curve", [])
    key = START_KEY if rows and all(r.get(START_KEY) is not None for r in rows) else TRAIN_KEY
    return [(int(r["step"]), float(r[key])) for r in rows if r.get(key) is not None and not math.isnan(float(r[key]))]


def _eval_points(seed_result: Mapping[str, Any], which: str) -> list[tuple[int, float]]:
    return [(int(p["step"]), float(p[which]["success_rate"])) for p in seed_result.get("eval_curve", []) if which in p]


# ----------------------------------------------------------------------------- experiment report
def _chain_text(noise: str) -> str:
    if noise == "policy":
        return "Chain: sampled with each RL run's exploration noise (`eval.noise=policy`)."
    return "Chain: the deterministic ODE (`eval.noise=ode`)."


def summarize_experiment(results: Mapping[str, Any]) -> dict[str, Any]:
    """Per arm: zero-shot (and few-shot) summaries over seeds, and its curves as (steps, mean, std)."""
    arms = []
    for arm in results["arms"]:
        seeds = arm["seeds"]
        entry: dict[str, Any] = {"name": arm["name"], "policy": arm["policy"], "rl_preset": arm.get("rl_preset", "")}
        entry["zero_shot"] = summarize({int(s): r["zero_shot"] for s, r in seeds.items()})
        if any("few_shot" in r for r in seeds.values()):
            entry["few_shot"] = summarize({int(s): r["few_shot"] for s, r in seeds.items() if "few_shot" in r})
        curves: dict[str, Any] = {}
        train = [p for p in (_train_points(r) for r in seeds.values()) if p]
        if train:
            curves["train"] = band(train)
        for which in ("zero_shot", "few_shot", "zero_shot_noisy", "few_shot_noisy"):
            pts = [p for p in (_eval_points(r, which) for r in seeds.values()) if p]
            if pts:
                curves[which] = band(pts)
        entry["curves"] = curves
        arms.append(entry)
    return {"experiment": results.get("experiment"), "scale": results.get("scale"), "arms": arms}


def _media(run_dir: Path, arms: Sequence[Mapping[str, Any]]) -> list[str]:
    """Copy the first seed's rollout videos and keyframe strips of each arm next to the report."""
    lines: list[str] = []
    for arm in arms:
        seeds = arm["seeds"]
        if not seeds:
            continue
        first = seeds[min(seeds, key=int)]
        src = Path(first.get("zero_shot_dir", "")) / "videos"
        dst = run_dir / "media" / _slug(arm["name"])
        if src.is_dir():
            dst.mkdir(parents=True, exist_ok=True)
            for f in sorted(src.iterdir()):
                if f.suffix in (".mp4", ".gif", ".png"):
                    shutil.copy2(f, dst / f.name)
        files = sorted(dst.iterdir()) if dst.is_dir() else []
        if not files:
            continue
        lines.append(f"**{arm['name']}**: " + ", ".join(f"[{f.name}]({f.relative_to(run_dir)})" for f in files if f.suffix != ".png"))
        lines += ["", *[f"![{f.stem}]({f.relative_to(run_dir)})" for f in files if f.suffix == ".png"], ""]
    return lines


def _mean_pm(s: Mapping[str, Any]) -> str:
    """``mean ± std`` in percent (just the mean for one seed)."""
    return _pct(s["success_rate"]) + (f" ± {_pct(s['success_std'])}" if s["seeds"] > 1 else "")


def _overall_table(rows: Mapping[str, Mapping[str, Any]]) -> str:
    lines = ["| Method | Success % (mean ± std over seeds) | seeds | episodes | 95% CI over episodes |", "|---|---|---|---|---|"]
    for name, s in rows.items():
        lines.append(f"| {name} | {_mean_pm(s)} | {s['seeds']} | {s['episodes']} | {ci_text(s.get('ci95'))} |")
    return "\n".join(lines) + "\n"


def build_experiment_report(run_dir: str | Path) -> Path:
    """``report.md``, ``report.json`` and PNG curves of an experiment run folder; returns report.md."""
    run_dir = Path(run_dir)
    path = run_dir / RESULTS_FILE
    if not path.is_file():
        raise SavlaError(f"'{run_dir}' has no {RESULTS_FILE}; run `savla experiment NAME --out {run_dir}` first")
    results = json.loads(path.read_text())
    summ = summarize_experiment(results)
    families = list(results.get("families") or ["camera", "robot_init"])
    zero = {a["name"]: a["zero_shot"] for a in summ["arms"]}
    ev = results.get("eval", {})
    lines = [
        f"# {results.get('title') or results.get('experiment')} ({results.get('scale')} scale)",
        "",
        results.get("description", "").strip(),
        "",
        "## Zero-shot success rate (%) under perturbations",
        "",
        "Mean ± std over seeds " + str(results.get("seeds")) + "; n = evaluation episodes behind each number, pooled over seeds. "
        f"Cells: `{ev.get('perturb')}`, {ev.get('samples_per_cell')} sample(s) per cell x {ev.get('epochs')} epoch(s) per seed; "
        f"none of the {results.get('excluded_training_episodes', 0)} RL training-subset episodes is evaluated. "
        + _chain_text(ev.get("noise", "ode")),
        "",
        family_table(zero, families),
        _overall_table(zero),
    ]
    lines += _before_after_section(results)
    lines += _against_first_arm_section(results)
    few = {a["name"]: a["few_shot"] for a in summ["arms"] if "few_shot" in a}
    if few:
        lines += ["## Few-shot (RL training subset) vs zero-shot (held-out), final checkpoint", "",
                  "| Method | Few-shot % | n | Zero-shot % | n |", "|---|---|---|---|---|"]
        for name, f in few.items():
            z = zero[name]
            lines.append(f"| {name} | {_mean_pm(f)} | {f['episodes']} | {_mean_pm(z)} | {z['episodes']} |")
        lines.append("")
    panels: dict[str, dict[str, Any]] = {}
    for key, title in (("train", "RL rollouts (training starts, with noise)"), ("few_shot", "few-shot eval (training subset), ODE"),
                       ("zero_shot", "zero-shot eval (held-out), ODE"),
                       ("few_shot_noisy", "few-shot eval, sampled with the run's noise"),
                       ("zero_shot_noisy", "zero-shot eval, sampled with the run's noise")):
        series = {a["name"]: a["curves"][key] for a in summ["arms"] if key in a["curves"]}
        if series:
            panels[title] = series
    if panels:
        n_seeds = len(results.get("seeds") or [])
        plot_band_curves(panels, run_dir / "curves.png", ylabel="success rate")
        lines += ["## Curves", "", f"Mean over {n_seeds} seed(s); the band is one std over seeds. Evaluation curves: the "
                  "deterministic ODE chain, and the chain sampled with the run's own exploration noise (as its rollouts "
                  "play; step 0: the SFT policy with the noise the run started with), on the same episodes.", "",
                  "![curves](curves.png)", ""]
    media = _media(run_dir, results["arms"])
    if media:
        lines += ["## Rollouts (first seed; video and 8-keyframe strip per sampled episode)", "", *media]
    lines += _provenance(results)
    report = run_dir / "report.md"
    atomic_write_text(report, "\n".join(lines) + "\n")
    atomic_write_text(run_dir / "report.json", json.dumps(summ, indent=1))
    return report


def _paired_row(label: str, cell: str, c: Mapping[str, Any]) -> str:
    diff = 100 * (c["success_after"] - c["success_before"])
    return (f"| {label} | {cell} | {_pct(c['success_before'])} {ci_text(c['ci95_before'])} | "
            f"{_pct(c['success_after'])} {ci_text(c['ci95_after'])} | {diff:+.1f} | {c['better']} / {c['worse']} | "
            f"{c['p_value']:.2g} | {c['episodes']} |")


def _before_after_section(results: Mapping[str, Any]) -> list[str]:
    """Each RL arm against its own SFT policy on the very same episodes: few-shot per training cell,
    zero-shot per perturbation family (seeds pooled)."""
    paired = {k: v for k, v in (results.get("before_after") or {}).items() if v}
    if not paired:
        return []
    lines = ["## Before and after RL, paired (same episodes, seeds pooled)", "",
             "Before: the SFT policy the arm starts from. Exact sign test over the episodes where exactly one of the two "
             "succeeds; 95% Wilson intervals.", "",
             "| Method | episodes | SFT % | after RL % | difference (points) | better / worse | p | n |",
             "|---|---|---|---|---|---|---|---|"]
    for name, entry in paired.items():
        for which, title in (("few_shot", "few-shot"), ("zero_shot", "zero-shot")):
            if which not in entry:
                continue
            lines.append(_paired_row(name, f"**{title}, all**", entry[which]))
            lines += [_paired_row(name, f"{title} {cell}", c) for cell, c in (entry.get(f"{which}_by_cell") or {}).items()]
    return lines + [""]


def _against_first_arm_section(results: Mapping[str, Any]) -> list[str]:
    """Each later arm against the first on the very same zero-shot episodes (all seeds pooled)."""
    paired = results.get("against_first_arm") or {}
    if not paired:
        return []
    first = results["arms"][0]["name"]
    lines = [f"## Paired against {first}, zero-shot (same episodes, seeds pooled)", "",
             "Exact sign test over the episodes where exactly one of the two succeeds; 95% Wilson intervals.", "",
             f"| Method | cells | {first} % | this arm % | difference (points) | better / worse | p | episodes |",
             "|---|---|---|---|---|---|---|---|"]
    for name, cells in paired.items():
        lines += [_paired_row(name, cell, c) for cell, c in cells.items()]
    return lines + [""]


def _provenance(results: Mapping[str, Any]) -> list[str]:
    m = results.get("machine", {}).get("start", {})
    end = results.get("machine", {}).get("end", {})
    computed = results.get("computed_s", {})
    lines = ["## How this was made", ""]
    if results.get("command"):
        lines += ["```", results["command"], "```", ""]
    where = (
        f"Machine: {m.get('cpu', '?')}, {m.get('cpus', '?')} CPUs, {m.get('platform', '?')}; "
        f"load average {m.get('load_avg', '?')} at the start, {end.get('load_avg', '?')} at the end. "
        f"Wall time of this run {results.get('wall_s', '?')} s; of computing every stage it used "
        f"{round(sum(computed.values()), 1)} s."
    )
    lines += [
        where,
        "",
        "| stage | s when computed | s in this run (a reused stage: its lookup) |",
        "|---|---|---|",
        *[f"| {k} | {computed.get(k, '-')} | {v} |" for k, v in results.get("timings", {}).items()],
        "",
    ]
    return lines


# ----------------------------------------------------------------------------- plain run folders
def _names(dirs: Sequence[Path]) -> list[str]:
    """Short unique labels: the folder name, with its parents' names while two would collide."""
    depth = 1
    while True:
        names = ["/".join(d.resolve().parts[-depth:]) for d in dirs]
        if len(set(names)) == len(names) or depth > 8:
            return names
        depth += 1


def _eval_section(dirs: Sequence[Path], out: Path) -> list[str]:
    rows: dict[str, Any] = {}
    for d, name in zip(dirs, _names(dirs), strict=True):
        data = json.loads((d / "eval.json").read_text())
        rows[name] = summarize({int(s): recs for s, recs in data["episodes"].items()})
    families = list(dict.fromkeys(f for s in rows.values() for f in s["families"]))
    lines = ["## Evaluations", "", family_table(rows, families), _overall_table(rows)]
    for name, s in rows.items():
        lines += [f"### {name}: by family and level", "", breakdown_table(s, "levels"), f"### {name}: by task", "", breakdown_table(s, "tasks")]
    return lines


def _rl_section(dirs: Sequence[Path], out: Path) -> list[str]:
    lines = ["## RL runs", "", "| run | iterations | last rollout success % | last mean return |", "|---|---|---|---|"]
    series, images = {}, []
    for d, name in zip(dirs, _names(dirs), strict=True):
        rows = read_metrics(d)
        last = rows[-1] if rows else {}
        ret = last.get("rollout/return_mean")
        lines.append(f"| {name} | {len(rows)} | {_pct(last.get(TRAIN_KEY))} | {'-' if ret is None else f'{ret:.3f}'} |")
        pts = [(r["step"], r[TRAIN_KEY]) for r in rows if r.get(TRAIN_KEY) is not None]
        if pts:
            series[name] = band([pts])
        png = plot_rl_curve(d, out / f"{_slug(name)}_curve.png")
        if png is not None:
            images += ["", f"![{name}]({os.path.relpath(png, out)})"]
    lines += images
    if len(series) > 1:
        plot_band_curves({"RL rollouts": series}, out / "rl_curves.png")
        lines += ["", "![all runs](rl_curves.png)"]
    return lines + [""]


def build_report(run_dirs: Sequence[str | Path], out: str | Path | None = None) -> Path:
    """Rebuild the report of every folder; several folders also get one combined ``report.md`` in ``out``.

    A single experiment folder is reported into itself (``out`` ignored unless given).
    """
    dirs = [Path(d) for d in run_dirs]
    if not dirs:
        raise SavlaError("pass at least one run folder")
    for d in dirs:
        if not d.is_dir():
            raise SavlaError(f"run folder '{d}' does not exist")
    kinds = {d: classify(d) for d in dirs}
    experiments = [d for d in dirs if kinds[d] == "experiment"]
    reports = {d: build_experiment_report(d) for d in experiments}
    if len(dirs) == 1 and experiments and out is None:
        return reports[dirs[0]]
    out = Path(out) if out is not None else (dirs[0] if len(dirs) == 1 else Path("runs/report"))
    out.mkdir(parents=True, exist_ok=True)
    lines = ["# Report", "", "Rebuilt from: " + ", ".join(f"`{d}`" for d in dirs), ""]
    if experiments:
        lines += ["## Experiments", ""]
        for d in experiments:
            summ = json.loads((d / "report.json").read_text())
            lines.append(f"### [{summ.get('experiment')} ({summ.get('scale')})]({os.path.relpath(reports[d], out)})")
            lines += ["", family_table({a["name"]: a["zero_shot"] for a in summ["arms"]}, _families_of(summ)), ""]
    evals = [d for d in dirs if kinds[d] == "eval"]
    if evals:
        lines += _eval_section(evals, out)
    rls = [d for d in dirs if kinds[d] == "rl"]
    if rls:
        lines += _rl_section(rls, out)
    path = out / "report.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def _families_of(summ: Mapping[str, Any]) -> list[str]:
    fams = [f for a in summ["arms"] for f in a["zero_shot"]["families"]]
    order = list(FAMILY_TITLES)
    return sorted(dict.fromkeys(fams), key=lambda f: order.index(f) if f in order else len(order))
