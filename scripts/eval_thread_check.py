"""Evaluate one checkpoint twice on the few-shot training starts of `scan_few_shot`'s quick scale
at a given torch thread count, and print each pass's successes and per-episode outcomes.

Shows that an evaluation replays exactly at one thread count and may differ at another (closed-loop
rollouts amplify the last bits that the summation order changes).

    MUJOCO_GL=egl python scripts/eval_thread_check.py CHECKPOINT --threads 1
"""

from __future__ import annotations

import argparse
import json
import tempfile

TASKS = ["left-cube-plate", "right-cube-tray", "between-cube-plate", "can-left-plate"]


def main() -> None:
    from savla.eval.runner import EvalConfig, run_evaluation
    from savla.rl.rollout import RolloutConfig
    from savla.rl.trainer import training_specs

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads during evaluation")
    ap.add_argument("--passes", type=int, default=2)
    args = ap.parse_args()
    specs = training_specs(RolloutConfig(tasks=TASKS))  # the 48 pinned starts of seed 0's subset
    for rep in range(args.passes):
        out = tempfile.mkdtemp()
        cfg = EvalConfig(checkpoint=args.checkpoint, perturb="none", samples_per_cell=1, seeds=[0], num_envs=2,
                         image_size=64, max_steps=100, videos=0, out_dir=out, torch_threads=args.threads)
        run_evaluation(cfg, specs=specs)
        episodes = json.load(open(f"{out}/eval.json"))["episodes"]["0"]
        print(rep, sum(e["success"] for e in episodes), "".join("1" if e["success"] else "0" for e in episodes), flush=True)


if __name__ == "__main__":
    main()
