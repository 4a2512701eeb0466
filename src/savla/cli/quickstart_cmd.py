"""``savla quickstart``: the main job end to end on the built-in default; last line is one JSON."""

from __future__ import annotations

import argparse
import json

from savla import config as config_lib
from savla.errors import SavlaError


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("quickstart", help="fused SFT policy -> SA-VLA RL -> SFT vs RL on the same episodes -> report")
    parser.add_argument("--config", default=None, help="optional YAML preset, e.g. configs/quickstart/smoke.yaml (a seconds-scale run); default: the built-in main job")
    parser.add_argument("--from-scratch", action="store_true",
                        help="train the SFT policy here (demos -> spatial encoder -> fused SFT -> its encoder distilled to depth 2) "
                             "instead of using the shipped one")
    parser.add_argument("--export-policy", default=None, metavar="DIR",
                        help="with --from-scratch: also copy the trained SFT policy to DIR with its PROVENANCE.json")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="e.g. out_dir=runs/qs2 demo_episodes=80")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from savla.experiments.quickstart import QuickstartConfig, run_quickstart

    if args.export_policy and not args.from_scratch:
        raise SavlaError("--export-policy exports a policy trained here: add --from-scratch")
    overrides = [*args.overrides, "sft_policy="] if args.from_scratch else args.overrides
    cfg = config_lib.resolve(QuickstartConfig, args.config, overrides)
    result = run_quickstart(cfg, export=args.export_policy)
    print(open(result["report"]).read())
    print(f"report: {result['report']}")
    print(json.dumps(result))
    return 0
