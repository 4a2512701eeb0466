"""Evaluate an RL run's SFT policy and final checkpoint on the run's own training starts, with the
deterministic (ODE) and the sampled (``noise=policy``) chain side by side, on the same episodes.

    MUJOCO_GL=egl python scripts/eval_training_starts.py RUN_DIR INIT_CHECKPOINT [--plays 3] [--out DIR]

RUN_DIR is an RL run folder (config.yaml, checkpoints/); INIT_CHECKPOINT the SFT policy it started
from. Prints one JSON line: successes / episodes per (policy, chain).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from savla import config as config_lib
from savla.eval.runner import EvalConfig, run_evaluation
from savla.rl.checkpoint import latest_checkpoint
from savla.rl.config import RLConfig
from savla.rl.trainer import training_specs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("init")
    ap.add_argument("--plays", type=int, default=3)
    ap.add_argument("--num-envs", type=int, default=4)
    ap.add_argument("--max-steps", type=int, default=100)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    run = Path(args.run_dir)
    cfg = config_lib.resolve(RLConfig, run / "config.yaml", [])
    specs = training_specs(cfg.rollout) * args.plays
    final = latest_checkpoint(run / "checkpoints")
    out = Path(args.out or run / "eval_training_starts")
    result = {}
    for name, ckpt in (("sft", args.init), ("rl", str(final))):
        for noise in ("ode", "policy"):
            ev = EvalConfig(checkpoint=ckpt, tasks=list(cfg.rollout.tasks), perturb=",".join(cfg.rollout.perturb),
                            num_envs=args.num_envs, image_size=cfg.rollout.image_size, max_steps=args.max_steps, videos=0,
                            noise=noise, out_dir=str(out / f"{name}_{noise}"))
            summary = run_evaluation(ev, specs=specs, noise_run=str(run) if (noise == "policy" and name == "sft") else "")
            result[f"{name}/{noise}"] = f"{round(summary['success_rate'] * summary['episodes'])}/{summary['episodes']}"
    print(json.dumps({"run": str(run), "final": str(final), **result}))


if __name__ == "__main__":
    main()
