"""The ``savla`` command: parse, load configs, call library code. No logic a test would want.

Each sub-command lives in its own module under ``savla.cli`` and exposes ``register(subparsers)``;
a :class:`~savla.errors.SavlaError` becomes one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from savla.errors import SavlaError
from savla.utils.threads import passive_openmp_waits

# Modules that add sub-commands, in the order they appear in ``savla --help``.
COMMAND_MODULES = [
    "savla.cli.envs_cmd",
    "savla.cli.demos_cmd",
    "savla.cli.plot_cmd",
    "savla.cli.probe_cmd",
    "savla.cli.train_cmd",
    "savla.cli.eval_cmd",
    "savla.cli.quickstart_cmd",
    "savla.cli.experiment_cmd",
    "savla.cli.report_cmd",
    "savla.cli.stages_cmd",
    "savla.cli.bench_cmd",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="savla", description="savla: spatially-aware RL fine-tuning of flow-matching VLA policies (SA-VLA)")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser




def main(argv: list[str] | None = None) -> int:
    passive_openmp_waits()  # before anything imports torch
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        rc = args.func(args)
    except SavlaError as exc:
        print(f"savla: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("savla: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
