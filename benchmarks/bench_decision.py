"""Time one rollout decision of a policy checkpoint on CPU: each frozen encoder, the prefix and the
ODE chain for a batch of observations, and the whole decision at 1 and 2 intra-op threads.

    PYTHONPATH=src .venv/bin/python benchmarks/bench_decision.py [--checkpoint assets/quickstart/policy] [--batch 48] [--precision auto]

Prints one JSON object: median wall ms and process CPU ms per call. Random images and proprio: the
cost does not depend on what the images show. The prefix runs at the rollout's precision
(``--precision auto``: bf16 on CPUs with AMX, fp32 elsewhere, as ``rollout.prefix_precision``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

from savla.utils.threads import passive_openmp_waits

passive_openmp_waits()  # as the CLI does, before torch is imported

import numpy as np  # noqa: E402
import torch  # noqa: E402

from savla.models.checkpoint import load_policy  # noqa: E402
from savla.rl.rollout import prefix_in_bf16  # noqa: E402


def timeit(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Median (wall ms, CPU ms) of ``repeats`` calls after one warm-up."""
    fn()
    wall, cpu = [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return round(statistics.median(wall) * 1e3, 1), round(statistics.median(cpu) * 1e3, 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="assets/quickstart/policy")
    ap.add_argument("--batch", type=int, default=48)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--precision", choices=("auto", "fp32", "bf16"), default="auto", help="the prefix's (rollout.prefix_precision)")
    args = ap.parse_args()
    bf16 = prefix_in_bf16(args.precision, "cpu")
    policy = load_policy(args.checkpoint).eval()
    b, s = args.batch, policy.cfg.image_size
    rng = np.random.default_rng(0)
    obs = {view: rng.integers(0, 255, (b, s, s, 3), dtype=np.uint8) for view in policy.cfg.views}
    obs.update(proprio=rng.normal(size=(b, policy.cfg.proprio_dim)).astype(np.float32), instruction=["put the cube on the plate"] * b)
    batch = policy.preprocess(obs)
    out: dict[str, object] = {"checkpoint": args.checkpoint, "batch": b, "prefix": "bf16" if bf16 else "fp32"}
    with torch.no_grad():
        torch.set_num_threads(1)
        images = batch["images"]
        out["backbone_ms"] = timeit(lambda: policy.backbone_features(images), args.repeats)
        if policy.spatial is not None:
            out["spatial_fp32_ms"] = timeit(lambda: policy.spatial_tokens(images), args.repeats)
            if bf16:  # emulated (and many times slower) on CPUs without native bf16 matmuls
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    out["spatial_bf16_ms"] = timeit(lambda: policy.spatial_tokens(images), args.repeats)
        out["prefix_ms"] = timeit(lambda: policy.encode_prefix(batch, bf16=bf16), args.repeats)
        prefix = policy.encode_prefix(batch, bf16=bf16)
        out["ode_chain_ms"] = timeit(lambda: policy.sample(prefix), args.repeats)
        for threads in (1, 2):
            torch.set_num_threads(threads)
            out[f"decision_{threads}_threads_ms"] = timeit(lambda: policy.sample(policy.encode_prefix(batch, bf16=bf16)), args.repeats)
    print(json.dumps(out))  # each value: [wall ms, CPU ms]


if __name__ == "__main__":
    main()
