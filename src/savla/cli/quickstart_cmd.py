"""``savla quickstart``: the main job end to end on the built-in default; last line is one JSON."""

from __future__ import annotations

import argparse
import json

from savla import config as config_lib


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("quickstart", help="demos -> spatial encoder -> SFT -> SA-VLA RL -> eval -> report")
    parser.add_argument("--config", default=None, help="optional YAML preset, e.g. configs/quickstart/smoke.yaml (a seconds-scale run); default: the built-in main job")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="e.g. out_dir=runs/qs2 demo_episodes=80")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from savla.experiments.quickstart import QuickstartConfig, run_quickstart

    cfg = config_lib.resolve(QuickstartConfig, args.config, args.overrides)
    result = run_quickstart(cfg)
    print(open(result["report"]).read())
    print(f"report: {result['report']}")
    print(json.dumps(result))
    return 0
