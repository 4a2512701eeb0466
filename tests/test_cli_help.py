"""Every config path a ``savla ... --help`` text names exists in the repository."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from savla.cli.main import build_parser

ROOT = Path(__file__).resolve().parents[1]


def _helps(parser: argparse.ArgumentParser) -> list[tuple[str, str]]:
    """(command, help text) of a parser and of every sub-command under it."""
    out = [(parser.prog, parser.format_help())]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                out += _helps(sub)
    return out


def test_config_paths_in_help_texts_exist() -> None:
    named = 0
    for prog, text in _helps(build_parser()):
        for ref in re.findall(r"configs/[\w./-]*\w/?", " ".join(text.split())):
            path = ROOT / ref
            if re.search(r"/[A-Z]+\.yaml$", ref):  # a placeholder such as configs/experiments/NAME.yaml
                path = path.parent
            assert path.exists(), f"`{prog} --help` names {ref}, which does not exist"
            named += 1
    assert named >= 4  # the presets of quickstart, train sft/rl/spatial and experiment are named
