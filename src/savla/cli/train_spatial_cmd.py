"""``savla train spatial``: pretrain the spatial encoder on rendered tabletop scenes."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from savla import config as config_lib

# the last line the command prints: each held-out test metric beside its baseline
SUMMARY_KEYS = (
    "abs_rel", "abs_rel_baseline", "ratio",
    "rot_err_median_deg", "rot_err_median_deg_baseline", "rot_err_p95_deg", "rot_err_p95_deg_baseline",
    "trans_err_m", "trans_err_m_baseline",
    "pointmap_err_m", "pointmap_depth_pose_err_m", "pointmap_err_m_baseline",
    "checkpoint",
)


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("spatial", help="pretrain the spatial encoder (depth, point map, relative pose)")
    parser.add_argument("--config", required=True, help="YAML preset, e.g. configs/spatial/quick.yaml")
    parser.add_argument("--out", default=None, help="run folder (default: runs/spatial/<preset name>)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    parser.add_argument("--eval-only", action="store_true", help="re-evaluate the finished run in --out (writes eval.json)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, e.g. steps=100")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from savla.train.spatial import SpatialPretrainConfig, evaluate_run, pretrain

    cfg = config_lib.resolve(SpatialPretrainConfig, args.config, args.overrides)
    out = Path(args.out) if args.out else Path("runs/spatial") / Path(args.config).stem
    if args.eval_only:
        result = evaluate_run(cfg, out, progress=not args.no_progress)
    else:
        result = pretrain(cfg, out, resume=args.resume, progress=not args.no_progress)
    print(json.dumps({k: result[k] for k in SUMMARY_KEYS}))
    return 0
