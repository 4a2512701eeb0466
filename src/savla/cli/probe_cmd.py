"""``savla probe``: linear probes of a policy's tokens for the camera pose and the scene's layout."""

from __future__ import annotations

import argparse
import json
import sys

from savla.utils.atomic import atomic_write_text


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("probe", help="how much camera pose / object position a policy's tokens hold (ridge R^2)")
    parser.add_argument("--checkpoint", required=True, help="policy folder (SFT or RL checkpoint; plain or fused)")
    parser.add_argument("--tasks", default=None, help="comma-separated tabletop tasks (default: the quickstart's four)")
    parser.add_argument("--perturb", default="camera:1-5", help="cells of the episodes, e.g. camera:1-5,robot_init:1-5")
    parser.add_argument("--samples", type=int, default=20, help="episodes per task and cell")
    parser.add_argument("--seed", type=int, default=0, help="seed of the evaluation set and of the folds")
    parser.add_argument("--folds", type=int, default=5, help="cross-validation folds")
    parser.add_argument("--device", default="cpu", help="torch device of the policy (cpu, cuda, cuda:N)")
    parser.add_argument("--out", default=None, help="also write the JSON here")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from savla.eval.token_probe import format_table, probe_policy
    from savla.experiments.quickstart import QuickstartConfig
    from savla.utils.device import resolve_device

    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()] if args.tasks else list(QuickstartConfig().tasks)
    result = probe_policy(args.checkpoint, tasks=tasks, perturb=args.perturb, samples_per_cell=args.samples,
                          seed=args.seed, folds=args.folds, device=str(resolve_device(args.device)))
    print(format_table(result), file=sys.stderr)
    text = json.dumps(result)
    if args.out:
        atomic_write_text(args.out, text + "\n")
    print(text)
    return 0
