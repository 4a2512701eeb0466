"""``savla stages ROOT [--prune]``: the cached stages of a run folder, the code that computed each, and
removal of the stages that other code computed (set aside when this code computed them again)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from savla.errors import SavlaError


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("stages", help="list a run folder's cached stages (and the code of each); --prune removes set-aside ones")
    parser.add_argument("root", metavar="ROOT", help="a stage root (runs/experiments/stages) or a quickstart run folder (runs/quickstart)")
    parser.add_argument("--prune", action="store_true", help="delete the set-aside stages (<hash>~<code>: computed by other code and computed again since)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from savla.experiments.cache import list_stages, prune_set_aside, stage_root_of
    from savla.utils.code_version import code_version

    root = stage_root_of(args.root)
    if not root.is_dir():
        raise SavlaError(f"'{args.root}' is not a folder of cached stages; pass e.g. runs/quickstart or runs/experiments/stages")
    stages = list_stages(root)
    here = code_version()
    print(f"{'stage':8s} {'folder':28s} {'state':10s} {'code':14s} {'wall s':>8s} {'MB':>8s}")
    for s in stages:
        code = (s.code or "-") + (" (this)" if s.code == here else "")
        wall = f"{s.wall_s:.1f}" if s.wall_s is not None else "-"
        print(f"{s.stage:8s} {s.folder.name:28s} {s.state:10s} {code:14s} {wall:>8s} {s.size_bytes / 2**20:8.1f}")
    pruned = prune_set_aside(root) if args.prune else []
    for s in pruned:
        print(f"removed {Path(s.stage) / s.folder.name} ({s.size_bytes / 2**20:.1f} MB, code {s.code})")
    summary = {
        "root": str(root), "this_code": here, "stages": len(stages),
        "finished_this_code": sum(s.state == "finished" and s.code == here for s in stages),
        "finished_other_code": sum(s.state == "finished" and s.code != here for s in stages),
        "unfinished": sum(s.state == "unfinished" for s in stages),
        "set_aside": sum(s.state == "set aside" for s in stages) - len(pruned),
        "pruned": len(pruned), "pruned_mb": round(sum(s.size_bytes for s in pruned) / 2**20, 1),
    }
    print(json.dumps(summary))
    return 0
