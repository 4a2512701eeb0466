"""Time the flow-matching policy on CPU: prefix, sampling, act, the batched expert and one SFT step.

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_policy.py [--batch 64] [--vision efficientnet]

Prints one JSON object (seconds, median of --repeats). ``sample_prefix_once`` is the policy's
sampler (prefix and its keys/values computed once per observation); ``sample_prefix_per_step``
re-encodes the prefix at every Euler step, the naive alternative. ``expert_s_batched`` evaluates S
chunks per observation in one call; ``expert_s_loop`` makes S calls.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from savla.models.policy import FlowMatchingPolicy, PolicyConfig


def timeit(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--vision", default="efficientnet", choices=["efficientnet", "vit"])
    ap.add_argument("--chunks", type=int, default=4, help="S chunks per observation for the expert timing")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    torch.manual_seed(0)
    policy = FlowMatchingPolicy(PolicyConfig(vision=args.vision)).eval()
    cfg, b, s = policy.cfg, args.batch, args.chunks
    rng = np.random.default_rng(0)
    obs = {
        "agentview": rng.integers(0, 256, (b, 64, 64, 3), dtype=np.uint8),
        "wrist": rng.integers(0, 256, (b, 64, 64, 3), dtype=np.uint8),
        "proprio": rng.standard_normal((b, 7)).astype(np.float32),
        "instruction": tuple("pick up the left red cube and place it on the plate" for _ in range(b)),
    }
    batch = policy.preprocess(obs)
    out: dict[str, object] = {
        "batch": b, "vision": args.vision, "threads": torch.get_num_threads(), "num_steps": cfg.num_steps,
        "trainable_params_sft": sum(p.numel() for p in policy.sft_parameters()),
        "expert_params": sum(p.numel() for p in policy.trainable_expert_parameters()),
    }
    with torch.no_grad():
        prefix = policy.encode_prefix(batch)
        feats = policy.backbone_features(batch["images"])
        cached = {**batch, "vision_feats": feats}
        out["encode_prefix"] = timeit(lambda: policy.encode_prefix(batch), args.repeats)
        out["encode_prefix_cached_features"] = timeit(lambda: policy.encode_prefix(cached), args.repeats)
        out["sample_prefix_once"] = timeit(lambda: policy.sample(prefix), args.repeats)

        def naive() -> None:
            x = torch.randn(b, cfg.horizon, cfg.action_dim)
            for i in range(cfg.num_steps):
                p = policy.encode_prefix(batch)
                v, _ = policy.expert_velocity(p, x[:, None], torch.full((b, 1), 1 - i / cfg.num_steps))
                x = x - v[:, 0] / cfg.num_steps

        out["sample_prefix_per_step"] = timeit(naive, args.repeats)
        out["act_total"] = timeit(lambda: policy.act(obs), args.repeats)
        x = torch.randn(b, s, cfg.horizon, cfg.action_dim)
        t = torch.rand(b, s)
        out["expert_s_batched"] = timeit(lambda: policy.expert_velocity(prefix, x, t), args.repeats)
        out["expert_s_loop"] = timeit(
            lambda: [policy.expert_velocity(prefix, x[:, j : j + 1], t[:, j : j + 1]) for j in range(s)], args.repeats
        )
    policy.train()
    train_batch = {**cached, "actions": torch.randn(b, cfg.horizon, cfg.action_dim)}
    opt = torch.optim.AdamW(policy.sft_parameters(), lr=1e-4)

    def step() -> None:
        loss, _ = policy.loss(train_batch)
        opt.zero_grad()
        loss.backward()
        opt.step()

    out["sft_step_cached_features"] = timeit(step, args.repeats)
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in out.items()}))


if __name__ == "__main__":
    main()
