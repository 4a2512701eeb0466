"""``savla plot phases``: one scripted-expert episode with its dense reward, phases and distances."""

from __future__ import annotations

import argparse
import json
from typing import Any


from savla import config as config_lib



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
    from savla.eval.plots import plot_phase_trace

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
