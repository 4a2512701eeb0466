"""Matplotlib figures from run folders: RL learning curves (success and return vs iteration)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from savla.utils.run_dir import read_metrics  # noqa: E402

SUCCESS_KEY = "rollout/success_rate"
RETURN_KEY = "rollout/return_mean"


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
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def plot_curves_with_band(
    curves: dict[str, Sequence[Sequence[float]]], steps: Sequence[float], out: str | Path, ylabel: str = "success rate"
) -> Path:
    """One line per method: mean over seeds with a band of one std (the method's RQ figures)."""
    fig, ax = plt.subplots(figsize=(5, 3.2))
    for name, per_seed in curves.items():
        arr = np.asarray(per_seed, dtype=float)  # (seeds, steps)
        m, s = arr.mean(0), arr.std(0, ddof=1) if arr.shape[0] > 1 else np.zeros(arr.shape[1])
        ax.plot(steps, m, label=name)
        ax.fill_between(steps, m - s, m + s, alpha=0.2)
    ax.set(xlabel="training step", ylabel=ylabel)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
