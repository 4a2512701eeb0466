"""``savla plot phases`` (one scripted-expert episode's dense reward), ``savla plot fusion`` (what a fused
policy's Spatial Token Fusion reads and adds on one observation) and ``savla plot spatial`` (the
spatial encoder's predicted depth, point map and camera poses on one observation against the truth)."""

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
    fusion = plot_sub.add_parser("fusion", help="a fused policy's fusion attention and gate on one observation")
    fusion.add_argument("--checkpoint", required=True, help="fused policy folder (SFT or RL checkpoint)")
    fusion.add_argument("--task", default=None, help="tabletop task (default: the first one)")
    fusion.add_argument("--perturb", default=None, metavar="FAMILY:LEVEL", help="e.g. camera:4")
    fusion.add_argument("--seed", type=int, default=0, help="reset seed")
    fusion.add_argument("--sample", type=int, default=0, help="perturbation sample")
    fusion.add_argument("--device", default="cpu", help="torch device of the policy (cpu, cuda, cuda:N)")
    fusion.add_argument("--out", required=True, help="output image, e.g. fusion.png")
    fusion.set_defaults(func=run_fusion)
    spatial = plot_sub.add_parser("spatial", help="a spatial pretraining checkpoint's depth, point map and camera poses on one observation")
    spatial.add_argument("--checkpoint", required=True, help="pretraining checkpoint folder (runs/spatial/<preset>/checkpoint)")
    spatial.add_argument("--task", default=None, help="tabletop task (default: the first one)")
    spatial.add_argument("--azimuth", type=float, default=0.0, help="agentview azimuth offset, degrees")
    spatial.add_argument("--elevation", type=float, default=0.0, help="agentview elevation offset, degrees")
    spatial.add_argument("--seed", type=int, default=0, help="reset seed")
    spatial.add_argument("--sample", type=int, default=0, help="perturbation sample")
    spatial.add_argument("--device", default="cpu", help="torch device of the model (cpu, cuda, cuda:N)")
    spatial.add_argument("--out", required=True, help="output image, e.g. spatial.png")
    spatial.set_defaults(func=run_spatial)


def run_phases(args: argparse.Namespace) -> int:
    from savla.eval.phases import plot_expert_phases
    from savla.rewards import DenseRewardConfig

    cfg = config_lib.resolve(DenseRewardConfig, None, args.overrides)
    result = plot_expert_phases(args.task, args.out, perturb=args.perturb, seed=args.seed, sample=args.sample,
                                after_success=args.after_success, reward=cfg)
    print(json.dumps(result))
    return 0


def run_fusion(args: argparse.Namespace) -> int:
    from savla.eval.fusion_view import plot_fusion
    from savla.utils.device import resolve_device

    result = plot_fusion(args.checkpoint, args.task, args.out, perturb=args.perturb, seed=args.seed,
                         sample=args.sample, device=str(resolve_device(args.device)))
    print(json.dumps(result))
    return 0


def run_spatial(args: argparse.Namespace) -> int:
    from savla.train.spatial_view import plot_spatial
    from savla.utils.device import resolve_device

    result = plot_spatial(args.checkpoint, args.task, args.out, azimuth=args.azimuth, elevation=args.elevation,
                          seed=args.seed, sample=args.sample, device=str(resolve_device(args.device)))
    print(json.dumps(result))
    return 0
