"""Matplotlib figures: RL learning curves and the dense-reward phase trace."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from savla.utils.run_dir import read_metrics  # noqa: E402

PHASE_COLORS = ("#dbe9f6", "#fde3c8", "#d9f0d3")  # reach, place, leave backgrounds
SUCCESS_KEY = "rollout/success_rate"
RETURN_KEY = "rollout/return_mean"


def _save(fig: plt.Figure, out: str | Path, dpi: int = 100) -> Path:
    """Lay out, write the PNG (creating its folder) and free the figure."""
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


def plot_rl_curve(run_dir: str | Path, out: str | Path) -> Path | None:
    """Success rate and mean return of the rollouts per iteration; None if the run logged nothing."""
    rows = read_metrics(run_dir)
    rows = [r for r in rows if SUCCESS_KEY in r]
    if not rows:
        return None
    steps = [r["step"] for r in rows]
    fig, ax = plt.subplots(1, 2, figsize=(8, 3))
    ax[0].plot(steps, [r[SUCCESS_KEY] for r in rows], marker="o")
    ax[0].set(xlabel="RL iteration", ylabel="rollout success rate", ylim=(-0.02, 1.02))
    ax[1].plot(steps, [r.get(RETURN_KEY, np.nan) for r in rows], marker="o", color="tab:orange")
    ax[1].set(xlabel="RL iteration", ylabel="mean episode return")
    return _save(fig, out)


def plot_phase_trace(trace: dict[str, np.ndarray], out: str | Path, title: str) -> Path:
    """Four stacked panels (distances, gripper, phase, reward) over steps, phases shaded; saved as PNG."""
    from savla.rewards import PHASE_NAMES

    steps, phase = trace["step"], trace["phase"]
    fig, axes = plt.subplots(4, 1, figsize=(9, 8.5), sharex=True, gridspec_kw={"height_ratios": [3, 2, 1.4, 2.4]})
    for ax in axes:  # shade each phase's span
        start = 0
        for i in range(1, len(phase) + 1):
            if i == len(phase) or phase[i] != phase[start]:
                ax.axvspan(steps[start] - 0.5, steps[i - 1] + 0.5, color=PHASE_COLORS[phase[start]], lw=0)
                start = i
        ax.grid(alpha=0.3)
    axes[0].plot(steps, trace["d_ro"], label="d_ro  |eef - object|", color="tab:blue", lw=2)
    axes[0].plot(steps, trace["d_od"], label="d_od  |object - destination|", color="tab:orange", lw=2)
    axes[0].set_ylabel("distance (m)")
    axes[0].legend(loc="upper right")
    axes[1].plot(steps, trace["gripper_opening"], color="tab:purple", lw=2)
    axes[1].set_ylabel("gripper opening")
    axes[1].set_ylim(-0.05, 1.05)
    axes[2].step(steps, phase, where="mid", color="black", lw=2)
    axes[2].set_yticks(range(len(PHASE_NAMES)), PHASE_NAMES)
    axes[2].set_ylim(-0.4, len(PHASE_NAMES) - 0.6)
    axes[2].set_ylabel("phase")
    axes[3].bar(steps, trace["dense"], color="tab:green", label="dense step reward")
    success = np.flatnonzero(trace["success"] > 0)
    if success.size:
        axes[3].axvline(steps[success[0]], color="tab:red", ls="--", label=f"success (+{trace['success'][success[0]]:g})")
    axes[3].set_ylabel("step reward")
    axes[3].set_xlabel("step (20 Hz)")
    twin = axes[3].twinx()
    twin.plot(steps, np.cumsum(trace["reward"]), color="tab:red", lw=1.5, label="cumulative reward")
    twin.set_ylabel("cumulative")
    lines = axes[3].get_legend_handles_labels()[0] + twin.get_legend_handles_labels()[0]
    axes[3].legend(lines, [h.get_label() for h in lines], loc="upper left", fontsize=8)
    fig.suptitle(title)
    return _save(fig, out, dpi=110)


def plot_band_curves(
    panels: dict[str, dict[str, tuple[list[float], list[float], list[float]]]],
    out: str | Path,
    xlabel: str = "RL iteration",
    ylabel: str = "success rate",
) -> Path:
    """One panel per title (rows of at most 3), one line per label: ``(steps, mean, std)``; a band of one
    std around the mean."""
    cols = min(3, len(panels))
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.4 * rows), squeeze=False)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    for ax, (title, series) in zip(axes.flat, panels.items()):
        for label, (x, m, s) in series.items():
            x, m, s = (np.asarray(v, dtype=float) for v in (x, m, s))
            (line,) = ax.plot(x, m, marker="o", ms=3, label=label)
            if np.any(s > 0):
                ax.fill_between(x, m - s, m + s, color=line.get_color(), alpha=0.2, lw=0)
        ax.set(title=title, xlabel=xlabel, ylabel=ylabel, ylim=(-0.02, 1.02))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    return _save(fig, out)
