"""``savla report RUN_DIR...``: rebuild markdown tables and PNG plots from run folders."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("report", help="rebuild tables and plots from experiment, eval or RL run folders")
    parser.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="folders written by savla experiment / eval / train rl")
    parser.add_argument("--out", default=None, help="folder of the combined report (default: the folder itself, or runs/report for several)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from savla.eval.report import build_report

    path = build_report(args.run_dirs, args.out)
    print(f"report: {path}")
    return 0
