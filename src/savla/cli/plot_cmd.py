"""``savla plot phases``: one scripted-expert episode with its dense reward, phases and distances."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from savla import config as config_lib

PHASE_COLORS = ("#dbe9f6", "#fde3c8", "#d9f0d3")  # reach, place, leave backgrounds


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("plot", help="diagnostic plots")
    plot_sub = parser.add_subparsers(dest="plot_command", required=True, metavar="PLOT")
    phases = plot_sub.add_parser("phases", help="dense reward, phases and distances along one expert episode")
    phases.add_argument("--task", default=None, help="tabletop task (default: the first one)")
    phases.add_argument("--perturb", default=None, metavar="FAMILY:LEVEL", help="e.g. camera:3")
    phases.add_argument("--seed", type=int, default=0, help="reset seed")
    phases.add_argument("--sample", type=int, default=0, help="perturbation sample")
    phases.add_argument("--after-success", type=int, default=25, help="steps to keep running after success (to show Leave)")
    phases.add_argument("--out", required=True, help="output image, e.g. phases.png")
    phases.add_argument("overrides", nargs="*", metavar="key=value", help="DenseRewardConfig overrides, e.g. lambda_=0.5")
    phases.set_defaults(func=run_phases)


def plot_phase_trace(trace: dict[str, np.ndarray], out: str | Path, title: str) -> Path:
    """Four stacked panels (distances, gripper, phase, reward) over steps, phases shaded; saved as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def run_phases(args: argparse.Namespace) -> int:
    from savla import envs
    from savla.data.collect import resolve_tasks, run_expert_episode
    from savla.rewards import PHASE_NAMES, DenseRewardConfig, reward_trace

    cfg = config_lib.resolve(DenseRewardConfig, None, args.overrides)
    task = args.task or resolve_tasks(None)[0]
    resolve_tasks([task])
    env = envs.make_env(task, perturb=args.perturb, image_size=16, terminate_on_success=False)
    try:
        rollout = run_expert_episode(
            env, envs.make_expert(env), task=task, seed=args.seed, sample=args.sample,
            perturb=args.perturb, record=False, steps_after_success=args.after_success,
        )
    finally:
        env.close()
    trace = reward_trace(rollout.geometries, cfg)
    title = f"{task}" + (f" [{args.perturb}]" if args.perturb else "") + f"  seed {args.seed}  lambda={cfg.lambda_:g}"
    out = plot_phase_trace(trace, args.out, title)
    phase = trace["phase"]
    starts: dict[str, Any] = {PHASE_NAMES[p]: int(i) for i, p in reversed(list(enumerate(phase)))}
    print(json.dumps({
        "out": str(out), "task": task, "steps": rollout.steps, "success": rollout.success,
        "total_reward": round(float(trace["reward"].sum()), 4), "phase_start": dict(sorted(starts.items(), key=lambda kv: kv[1])),
    }))
    return 0
