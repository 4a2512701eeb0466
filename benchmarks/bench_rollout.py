"""RL rollout throughput: policy in the loop vs. the bare vector env, for several worker counts.

Runs ``savla bench rollout`` once per worker count (a fresh process each) and prints a markdown
table. Run it on a quiet machine (other processes on the cores distort every number):

    .venv/bin/python benchmarks/bench_rollout.py [--iterations 3] [--policy SFT_DIR]

``bare``: ``savla.envs.make_vector_env`` with random actions, one step per call. ``chunk``: the RL
chunk workers with random chunks (one call per n_exec steps). ``rollout``: the RL collector with
the policy (prefix + K-step chain + value + dense reward), serial (inference on every core) and
pipelined (one inference thread beside the other group's workers); ``ratio`` is the better rollout
rate over ``bare``. Target: ratio >= 0.8 on 2 cores with the default policy.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

COLUMNS = ("num_envs", "bare_env_steps_per_s", "chunk_env_steps_per_s", "rollout_serial_env_steps_per_s",
           "rollout_pipelined_env_steps_per_s", "policy_ms_per_chunk", "ratio")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, nargs="+", default=[2, 4, 8], help="worker counts to measure")
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--policy", default=None, help="policy checkpoint (default: untrained default-size policy)")
    args = parser.parse_args()
    print("| " + " | ".join(COLUMNS) + " |")
    print("|" + "---|" * len(COLUMNS))
    for n in args.envs:
        cmd = [sys.executable, "-m", "savla.cli.main", "bench", "rollout", "--num-envs", str(n),
               "--iterations", str(args.iterations)] + (["--policy", args.policy] if args.policy else [])
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        row = json.loads(out.strip().splitlines()[-1])
        print("| " + " | ".join(f"{row[c]:.3g}" for c in COLUMNS) + " |", flush=True)


if __name__ == "__main__":
    main()
