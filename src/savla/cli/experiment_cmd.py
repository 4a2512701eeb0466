"""``savla experiment NAME``: run one of configs/experiments/ at a scale; last line is one JSON."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path


def _options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scale", default=None, help="smoke (end to end in a few minutes: the wiring), quick (CPU minutes, the default), full (the method's "
                        "protocol) or another scale the experiment's file defines (long: rl_sanity and scan_few_shot with "
                        "the 480-iteration RL recipe, rq1_fusion_zero_shot with three training seeds)")
    parser.add_argument("--out", default=None, help="run folder (default: runs/experiments/NAME/SCALE)")


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "experiment", help="run an experiment (rq1_fusion_zero_shot, rq2_reward_density, rq3_scan, ablation, noise_comparison, rl_sanity, scan_few_shot)",
        usage="savla experiment NAME [--scale smoke|quick|full|long] [--out DIR] [key=value ...]",
    )
    parser.add_argument("name", help="experiment name (configs/experiments/NAME.yaml) or a path to such a YAML file")
    _options(parser)
    # options and key=value overrides may follow NAME in any order; they are parsed in run()
    parser.add_argument("rest", nargs=argparse.REMAINDER, metavar="key=value",
                        help="e.g. fused_sft_checkpoint=runs/sft/fusion_300/checkpoints/final 'run.seeds=[0]'")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from savla.experiments.config import load_experiment
    from savla.experiments.pipeline import run_experiment

    inner = argparse.ArgumentParser(prog="savla experiment NAME")
    _options(inner)
    inner.add_argument("overrides", nargs="*")
    extra = inner.parse_intermixed_args(args.rest)
    scale = extra.scale or args.scale or "quick"
    out = extra.out or args.out
    overrides = list(extra.overrides) + ([f"out_dir={out}"] if out else [])
    cfg = load_experiment(args.name, scale, overrides)
    result = run_experiment(cfg, command=shlex.join(["savla", *sys.argv[1:]]))
    print(Path(result["report"]).read_text())
    print(f"report: {result['report']}")
    print(json.dumps(result))
    return 0
