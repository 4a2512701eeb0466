"""``savla train {spatial,spatial-distill,sft,rl}``: each trainer adds its own sub-command from its module."""

from __future__ import annotations

import argparse
import importlib

TRAIN_MODULES: list[str] = [
    "savla.cli.train_spatial_cmd",
    "savla.cli.train_spatial_distill_cmd",
    "savla.cli.train_sft_cmd",
    "savla.cli.train_rl_cmd",
]


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("train", help="pretrain the spatial encoder, SFT the policy, RL fine-tune")
    train_sub = parser.add_subparsers(dest="train_command", required=True, metavar="STAGE")
    for name in TRAIN_MODULES:
        importlib.import_module(name).register(train_sub)
