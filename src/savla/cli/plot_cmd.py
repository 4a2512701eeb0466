"""``savla plot phases``: one scripted-expert episode with its dense reward, phases and distances."""

from __future__ import annotations

import argparse
import json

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
    from savla.eval.phases import plot_expert_phases
    from savla.rewards import DenseRewardConfig

    cfg = config_lib.resolve(DenseRewardConfig, None, args.overrides)
    result = plot_expert_phases(args.task, args.out, perturb=args.perturb, seed=args.seed, sample=args.sample,
                                after_success=args.after_success, reward=cfg)
    print(json.dumps(result))
    return 0
