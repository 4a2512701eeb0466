"""``savla train spatial-distill``: a shallower copy of a fused policy's spatial encoder, swapped in."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from savla import config as config_lib

SUMMARY_KEYS = ("token_rel_mse", "token_rel_mse_init", "token_cosine", "action_rmse", "action_rel_rmse", "checkpoint", "policy")


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("spatial-distill", help="distil a fused policy's spatial encoder into a shallower one and swap it in")
    parser.add_argument("--config", required=True, help="YAML preset, e.g. configs/spatial_distill/default.yaml")
    parser.add_argument("--out", default=None, help="run folder (default: runs/spatial_distill/<preset name>)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--export-policy", default=None, metavar="DIR",
                        help="also copy the policy with the student to DIR with its PROVENANCE.json (a `savla quickstart sft_policy=DIR`)")
    parser.add_argument("overrides", nargs="*", metavar="key=value",
                        help="config overrides, e.g. checkpoint=assets/quickstart/policy demos=runs/demos/demos.hdf5 depth=2")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from savla.train.spatial_distill import SpatialDistillConfig, distill

    out = Path(args.out) if args.out else Path("runs/spatial_distill") / Path(args.config).stem
    preset = out / "config.yaml" if args.resume and (out / "config.yaml").is_file() else args.config
    cfg = config_lib.resolve(SpatialDistillConfig, preset, args.overrides)
    if args.export_policy:
        from savla.experiments.quickstart import distill_provenance, export_policy
    result = distill(cfg, out, resume=args.resume, progress=not args.no_progress)
    if args.export_policy:
        provenance = distill_provenance(cfg, result)  # before the export: DIR may be the teacher's own folder
        export_policy(result["policy"], args.export_policy, provenance, "savla " + " ".join(sys.argv[1:]))
    print(json.dumps({k: result[k] for k in SUMMARY_KEYS}))
    return 0
