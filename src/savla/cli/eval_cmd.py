"""``savla eval``: success rates of a checkpoint per task and perturbation family/level."""

from __future__ import annotations

import argparse
import json

from savla import config as config_lib


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("eval", help="evaluate a policy checkpoint under perturbations")
    parser.add_argument("--checkpoint", required=True, help="policy checkpoint folder")
    parser.add_argument("--suite", default="tabletop", help="env suite (savla envs list)")
    parser.add_argument("--perturb", default=None, help="cells, e.g. 'none,camera:1-5,robot_init:1-5'")
    parser.add_argument("--config", default=None, help="optional YAML file of EvalConfig fields (savla/eval/runner.py); flags and key=value override it")
    parser.add_argument("--out", default=None, help="output folder (default: <checkpoint>/eval)")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="e.g. samples_per_cell=3 seeds=[0,1] num_envs=2")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from savla.eval.runner import EvalConfig, run_evaluation

    extra = [f"checkpoint={args.checkpoint}", f"suite={args.suite}"]
    if args.perturb:
        extra.append(f"perturb={args.perturb}")
    extra.append(f"out_dir={args.out or args.checkpoint.rstrip('/') + '/eval'}")
    cfg = config_lib.resolve(EvalConfig, args.config, extra + list(args.overrides))
    summary = run_evaluation(cfg)
    print(open(f"{cfg.out_dir}/eval.md").read())
    print(json.dumps({"success_rate": summary["success_rate"], "episodes": summary["episodes"],
                      "by_family": summary["by_family"], "out": cfg.out_dir}))
    return 0
