"""``savla demos collect`` (scripted-expert demos -> LIBERO-layout HDF5) and ``savla demos info``."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("demos", help="collect scripted-expert demonstrations, inspect demo files")
    demos_sub = parser.add_subparsers(dest="demos_command", required=True, metavar="ACTION")

    collect = demos_sub.add_parser("collect", help="run the scripted expert and save successful episodes")
    collect.add_argument("--suite", default="tabletop", help="env suite (default: tabletop)")
    collect.add_argument("--episodes", type=int, required=True, help="episodes to run, spread evenly over the tasks")
    collect.add_argument("--out", required=True, help="output file, e.g. data/demos.hdf5 (written atomically)")
    collect.add_argument("--tasks", default=None, help="comma-separated task names (default: every task of the suite)")
    collect.add_argument("--perturb", default=None, metavar="FAMILY:LEVEL", help="e.g. camera:3 (camera|robot_init|layout, 1..5)")
    collect.add_argument("--seed", type=int, default=0, help="episode i is reset with seed S + i")
    collect.add_argument("--image-size", type=int, default=64, metavar="PX", help="square image side (default: 64)")
    collect.add_argument("--max-steps", type=int, default=None, help="episode step limit (default: the env's)")
    collect.add_argument("--keep-failures", action="store_true", help="also save episodes the expert failed")
    collect.add_argument("--noise-std", type=float, default=0.0, metavar="S",
                         help="executed-action noise (pose entries, action units) with the expert's actions recorded "
                              "as labels: corrective (DART-style) demos; 0 = clean (default)")
    collect.add_argument("--noise-hold", type=int, default=1, metavar="K", help="steps each noise draw is held (default: 1)")
    collect.add_argument("--noise-steps", type=int, default=0, metavar="N",
                         help="noise on each episode's first N steps only (default: 0 = every step)")
    collect.add_argument("--noise-fraction", type=float, default=1.0, metavar="F",
                         help="share of episodes played with noise (default: 1)")
    collect.add_argument("--noise-drop-pushed", action="store_true",
                         help="leave each noisy episode's pushed first --noise-steps steps out of its demo")
    collect.add_argument("--no-progress", action="store_true", help="no progress bar")
    collect.set_defaults(func=run_collect)

    info = demos_sub.add_parser("info", help="demos per task, lengths and image size of a demo file")
    info.add_argument("file", help="a demo file (savla's or LIBERO's)")
    info.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    info.set_defaults(func=run_info)


def run_collect(args: argparse.Namespace) -> int:
    from savla.data.collect import collect_demos
    from savla.envs.experts import ActionNoise

    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()] if args.tasks else None
    result = collect_demos(
        tasks,
        args.episodes,
        args.out,
        perturb=args.perturb,
        seed=args.seed,
        image_size=args.image_size,
        max_steps=args.max_steps,
        progress=not args.no_progress,
        keep_failures=args.keep_failures,
        suite=args.suite,
        noise=ActionNoise(std=args.noise_std, hold=args.noise_hold, fraction=args.noise_fraction, steps=args.noise_steps,
                          drop_pushed=args.noise_drop_pushed),
    )
    print(json.dumps(result))
    return 0


def run_info(args: argparse.Namespace) -> int:
    from savla.data.hdf5 import inspect_demos

    info = inspect_demos(args.file)
    summary = {
        "file": str(info.path),
        "demos": len(info.demos),
        "steps": info.total,
        "image_size": list(info.image_size) if info.image_size else None,
        "perturb": info.perturb_counts(),
        "tasks": info.per_task(),
        "env_args": info.env_args,
    }
    if args.json:
        print(json.dumps(summary))
        return 0
    size = "x".join(map(str, info.image_size)) if info.image_size else "-"
    print(f"{info.path}: {len(info.demos)} demos, {info.total} steps, images {size}")
    if info.demos:
        width = max(len(t) for t in summary["tasks"])
        print(f"  {'task':<{width}}  demos  steps  len min/mean/max")
        for task, row in summary["tasks"].items():
            print(f"  {task:<{width}}  {row['demos']:>5}  {row['steps']:>5}  {row['min_len']}/{row['mean_len']}/{row['max_len']}")
        print("  perturbations: " + ", ".join(f"{k} x{v}" for k, v in summary["perturb"].items()))
    noise = info.env_args.get("action_noise")
    if noise:  # corrective demos: say so, a reader of the table alone would take them for clean ones
        print("  action noise (executed, not recorded): " + ", ".join(f"{k} {v}" for k, v in noise.items()))
    return 0
