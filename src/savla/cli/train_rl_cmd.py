"""``savla train rl``: PPO fine-tuning of an SFT policy over its denoising chain."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from savla.errors import SavlaError


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("rl", help="RL fine-tune a policy (PPO over the denoising chain)")
    parser.add_argument("--config", default=None, help="YAML preset, e.g. configs/rl/scan_dense.yaml")
    parser.add_argument("--init", default=None, help="SFT policy checkpoint folder to start from")
    parser.add_argument("--out", default=None, help="run folder (default: runs/rl/<preset name>)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, e.g. iterations=10")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from savla.rl.trainer import resolve_config, train_rl

    if args.out is None and args.config is None:
        raise SavlaError("pass --config PRESET (or --out RUN_DIR with --resume)")
    out = Path(args.out) if args.out else Path("runs/rl") / Path(args.config).stem
    if not args.resume and args.config is None:
        raise SavlaError("pass --config PRESET, e.g. configs/rl/scan_dense.yaml")
    cfg = resolve_config(args.config, args.overrides, out, args.resume)
    result = train_rl(cfg, args.init, out, resume=args.resume)
    print(json.dumps(result))
    return 0
