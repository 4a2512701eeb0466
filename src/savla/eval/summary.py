"""Turn episode records (per seed) into the numbers the method's tables show, and into markdown."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from savla.eval.stats import group_rates, over_seeds

FAMILY_TITLES = {"none": "Unperturbed", "camera": "View", "robot_init": "Init State", "layout": "Layout"}


def summarize(records_by_seed: Mapping[int, Sequence[Mapping[str, Any]]]) -> dict[str, Any]:
    """Success rates overall, per family, per (family, level) and per task: mean/std over seeds.

    ``records_by_seed[seed]`` is a list of episode dicts with task, family, level, success.
    """
    def grouped(key):
        per_seed = {s: group_rates(recs, key) for s, recs in records_by_seed.items() if recs}
        return over_seeds(per_seed)

    total = {s: group_rates([dict(r, all="all") for r in recs], "all") for s, recs in records_by_seed.items() if recs}
    overall = over_seeds(total).get("all", {"mean": float("nan"), "std": float("nan"), "episodes": 0, "seeds": 0})
    by_family = grouped("family")
    by_level = {f"{f}:{lvl}": v for (f, lvl), v in grouped(("family", "level")).items()}
    by_task = grouped("task")
    return {
        "success_rate": overall["mean"],
        "success_std": overall["std"],
        "episodes": overall["episodes"],
        "seeds": overall["seeds"],
        "ci95": overall.get("ci95"),
        "by_family": {k: v["mean"] for k, v in by_family.items()},
        "families": by_family,
        "levels": by_level,
        "tasks": by_task,
    }


def _cell(v: Mapping[str, Any] | None) -> str:
    if not v:
        return "-"
    if v["seeds"] > 1:
        return f"{100 * v['mean']:.1f} ± {100 * v['std']:.1f} (n={v['episodes']})"
    return f"{100 * v['mean']:.1f} (n={v['episodes']})"


def family_table(rows: Mapping[str, Mapping[str, Any]], families: Sequence[str]) -> str:
    """Markdown table: one row per method/run, one column per family, plus Total.

    ``rows[name]`` is a :func:`summarize` result.
    """
    head = ["Method"] + [FAMILY_TITLES.get(f, f) for f in families] + ["Total"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, summ in rows.items():
        total = {"mean": summ["success_rate"], "std": summ["success_std"], "episodes": summ["episodes"], "seeds": summ["seeds"]}
        cells = [_cell(summ["families"].get(f)) for f in families] + [_cell(total)]
        lines.append("| " + " | ".join([name] + cells) + " |")
    return "\n".join(lines) + "\n"


def breakdown_table(summ: Mapping[str, Any], part: str = "levels") -> str:
    """Markdown table of one breakdown (``levels`` or ``tasks``) of a :func:`summarize` result."""
    lines = [f"| {'Family:level' if part == 'levels' else 'Task'} | Success % | 95% CI (episodes) |", "|---|---|---|"]
    for key, v in summ[part].items():
        lines.append(f"| {key} | {_cell(v)} | {ci_text(v.get('ci95'))} |")
    return "\n".join(lines) + "\n"


def ci_text(ci: Sequence[float] | None) -> str:
    """``[lo, hi]`` in percent, or ``-`` when there were no episodes."""
    if not ci or any(math.isnan(v) for v in ci):
        return "-"
    return f"[{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"


def _pct(rate: Any) -> str:
    return "-" if rate.n == 0 else f"{100 * rate.mean:.1f}"


def paired_table(rows: Mapping[str, Any], label: str = "Cell") -> str:
    """Markdown table of before/after comparisons on the same episodes, one row per name.

    ``rows[name]`` is a :class:`savla.eval.stats.PairedComparison`; better / worse count the
    episodes solved only after / only before RL.
    """
    lines = [f"| {label} | n | before % | 95% CI | after % | 95% CI | better | worse | p |", "|---|---|---|---|---|---|---|---|---|"]
    for name, c in rows.items():
        lines.append(f"| {name} | {c.after.n} | {_pct(c.before)} | {ci_text(c.before.ci95)} | {_pct(c.after)} | "
                     f"{ci_text(c.after.ci95)} | {c.better} | {c.worse} | {c.p_value:.3g} |")
    return "\n".join(lines) + "\n"


def paired_sentence(name: str, c: Any, alpha: float = 0.05) -> str:
    """One plain-words line: both rates with their intervals, the changed episodes and the verdict."""
    changed = c.better + c.worse
    if changed == 0:
        verdict = "no episode changed outcome, so there is no evidence of a change"
    elif c.p_value < alpha:
        verdict = f"RL made it {'better' if c.better > c.worse else 'worse'} (p = {c.p_value:.3g} < {alpha:g})"
    else:
        verdict = f"not a significant change at the {100 * alpha:g}% level (p = {c.p_value:.3g})"
    return (f"**{name}** ({plural(c.after.n, 'episode')}, the same starts before and after): success {_pct(c.before)}% "
            f"{ci_text(c.before.ci95)} before RL -> {_pct(c.after)}% {ci_text(c.after.ci95)} after RL; "
            f"{plural(c.better, 'episode')} solved only after RL, {c.worse} only before (exact sign test on those {changed}): {verdict}.")


def plural(n: int, word: str) -> str:
    """``1 episode`` / ``3 episodes``."""
    return f"{n} {word}{'' if n == 1 else 's'}"
