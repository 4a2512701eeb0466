"""``savla bench rollout`` (env rate with and without the policy in the loop) and ``savla bench rl``
(where a training iteration's time goes); each prints one JSON object as its last line."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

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

    q = bench_sub.add_parser("rl", help="time whole RL training iterations: rollout, update, other; env rate end to end")
    q.add_argument("--config", default="configs/rl/scan_dense.yaml", help="RL preset (default: %(default)s)")
    q.add_argument("--num-envs", type=int, nargs="+", default=[16, 48, 64], help="env worker counts to time (default: 16 48 64)")
    q.add_argument("--iterations", type=int, default=3, help="training iterations per setting; the first is a warm-up when >= 2")
    q.add_argument("--policy", choices=["plain", "fused"], default="fused",
                   help="freshly initialised policy to time: plain, or fused (Spatial Token Fusion, untrained spatial encoder)")
    q.add_argument("--init", default=None, help="time this policy checkpoint folder instead of a fresh --policy")
    q.add_argument("--bare-steps", type=int, default=20, help="vector-env steps of the bare env rate per setting")
    q.add_argument("--out", default=None, help="keep the benchmark runs (metrics.jsonl, tb/) in this new folder")
    q.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, e.g. rollout.max_steps=100 ppo.ratio_level=dim")
    q.set_defaults(func=run_rl)


def run_rl(args: argparse.Namespace) -> int:
    from savla.rl.bench_train import bench_rl, format_table, rounded

    if args.init is not None and not Path(args.init).is_dir():
        raise SavlaError(f"--init '{args.init}' is not a policy folder; drop it to time a fresh --policy")
    result = bench_rl(args.config, args.overrides, num_envs=tuple(args.num_envs), iterations=args.iterations,
                      policy=args.policy, init=args.init, bare_steps=args.bare_steps, out=args.out)
    print(format_table(result))
    print(json.dumps(rounded(result)))
    return 0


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
