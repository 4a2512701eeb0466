"""``savla bench rollout``: env rate with and without the policy in the loop (one JSON line)."""

from __future__ import annotations

import argparse
import json

from savla.errors import SavlaError


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("bench", help="throughput benchmarks")
    bench_sub = parser.add_subparsers(dest="bench_command", required=True, metavar="WHAT")
    p = bench_sub.add_parser("rollout", help="bare vector-env rate vs. RL rollout rate with the policy in the loop")
    p.add_argument("--num-envs", type=int, default=2, help="parallel env workers")
    p.add_argument("--iterations", type=int, default=3, help="measured rollout iterations (after one warm-up)")
    p.add_argument("--chunks", type=int, default=16, help="chunk steps per iteration (each starts on fresh episodes)")
    p.add_argument("--policy", default=None, help="policy checkpoint folder (default: an untrained default-size policy)")
    p.add_argument("--sync", action="store_true", help="run env workers in this process")
    p.add_argument("--torch-threads", type=int, default=0,
                   help="intra-op threads of policy inference (0 = auto: all cores serial, 1 pipelined)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from savla.rl.bench import bench_rollout

    if args.num_envs < 1 or args.iterations < 1 or args.chunks < 1:
        raise SavlaError("--num-envs, --iterations and --chunks must be >= 1")
    if args.torch_threads < 0:
        raise SavlaError("--torch-threads must be >= 0")
    result = bench_rollout(args.num_envs, args.iterations, chunks_per_iter=args.chunks, policy_path=args.policy,
                           asynchronous=not args.sync, policy_threads=args.torch_threads)
    print(json.dumps({k: round(v, 4) for k, v in result.items()}))
    return 0
