"""Wall time of SFT until the policy reaches a target success rate on the unperturbed tabletop suite.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_sft.py --data runs/demos/tabletop_600.hdf5 \
        [--config configs/sft/default.yaml] [--slice 500] [--target 0.8] [--episodes 3] \
        [--out runs/bench/sft] [--until STEP] [key=value ...]

Trains in slices of ``--slice`` optimiser steps (``run_sft(stop_at=...)`` + exact resume, so the
sliced run is the same run as an uninterrupted one), and after each slice evaluates the EMA weights
for ``--episodes`` episodes per task. Training wall time (feature caching included, evaluation
excluded) is accumulated; the first slice whose success rate reaches ``--target`` gives
``time_to_target_s``. The run goes on to ``steps`` (and writes its final checkpoint) unless
``--stop-at-target``. Prints one row per slice, then one JSON line.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import torch

from savla import config as config_lib
from savla.envs import list_tasks
from savla.models.checkpoint import load_policy
from savla.train.sft import TRAIN_STATE, SFTConfig, run_sft
from savla.train.sft_eval import evaluate_success


def ema_policy(checkpoint: Path):  # noqa: ANN201 -- a FlowMatchingPolicy
    """The policy of a resumable SFT checkpoint with its EMA weights swapped in (what SFT would ship)."""
    policy = load_policy(checkpoint)
    state = torch.load(checkpoint / TRAIN_STATE, map_location="cpu", weights_only=False)
    if state.get("ema"):
        with torch.no_grad():
            params = dict(policy.named_parameters())
            for name, value in state["ema"].items():
                params[name].copy_(value)
    return policy.eval()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--config", default="configs/sft/default.yaml")
    ap.add_argument("--out", default="runs/bench/sft")
    ap.add_argument("--slice", type=int, default=500, help="optimiser steps between evaluations")
    ap.add_argument("--target", type=float, default=0.8)
    ap.add_argument("--episodes", type=int, default=3, help="evaluation episodes per task")
    ap.add_argument("--stop-at-target", action="store_true", help="stop at the first slice that reaches --target")
    ap.add_argument("--until", type=int, default=None,
                    help="stop after this step (the schedule still spans `steps`: a matched prefix of a longer run)")
    ap.add_argument("overrides", nargs="*", metavar="key=value")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)

    cfg = config_lib.resolve(SFTConfig, args.config, args.overrides)
    cfg.final_eval_episodes = 0
    cfg.eval_every = 0
    out = Path(args.out)
    tasks = list_tasks()
    rows, train_s, reached = [], 0.0, None
    resume = (out / "checkpoints" / "last" / TRAIN_STATE).is_file()
    step = 0
    end = cfg.steps if args.until is None else min(args.until, cfg.steps)
    while step < end:
        t0 = time.perf_counter()
        summary = run_sft(cfg, list(args.data), out, resume=resume, stop_at=min(step + args.slice, end))
        train_s += time.perf_counter() - t0
        resume, step = True, int(summary["steps"])
        res = evaluate_success(ema_policy(out / "checkpoints" / "last"), tasks, args.episodes)
        row = {"step": step, "train_s": round(train_s, 1), "success_rate": res.success_rate, "episodes": res.episodes}
        rows.append(row)
        print(json.dumps(row), flush=True)
        if reached is None and res.success_rate >= args.target:
            reached = row
            if args.stop_at_target:
                break
    print(json.dumps({
        "target": args.target,
        "time_to_target_s": None if reached is None else reached["train_s"],
        "step_at_target": None if reached is None else reached["step"],
        "slices": rows,
    }))


if __name__ == "__main__":
    main()
