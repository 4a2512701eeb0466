"""Spatial-encoder pretraining steps per second: the real step (forward, losses, backward, AdamW) timed.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_spatial_speed.py [--config configs/spatial/default.yaml] \
        [--steps 40] [--samples 64] [--precision fp32,bf16] [key=value ...]

Renders ``--samples`` training scenes of the preset's data config once (not cached, not timed), then
per precision trains a fresh model of the preset for ``--steps`` steps at its batch size and thread
count (``step_threads=2``: the step split by rows over two threads, as in training), the first 5
steps left out (one-off set-up). Reports wall seconds and process CPU seconds per step (CPU seconds
count all threads and are disturbed less by other jobs on a shared machine) and the last loss; the
last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

from savla.utils.threads import passive_openmp_waits

passive_openmp_waits()  # as the savla CLI does, before torch loads libgomp

import torch  # noqa: E402

from savla import config as config_lib  # noqa: E402
from savla.models.spatial.heads import SpatialPretrainModel  # noqa: E402
from savla.train.sharded import ShardPool  # noqa: E402
from savla.train.spatial import SpatialPretrainConfig, _batch_indices, _param_groups, generate_dataset, make_batch, step_gradients  # noqa: E402
from savla.utils.device import cpu_bf16_matmul  # noqa: E402
from savla.utils.threads import torch_threads  # noqa: E402

WARMUP = 5


def time_steps(cfg: SpatialPretrainConfig, data, precision: str, steps: int) -> dict[str, float]:
    torch.manual_seed(cfg.seed)
    model = SpatialPretrainModel(cfg.encoder, cfg.heads).train()
    opt = torch.optim.AdamW(_param_groups(model, cfg.weight_decay), lr=cfg.lr, betas=(0.9, 0.95))
    cpu = torch.device("cpu")
    shards = ShardPool(list(model.parameters()), cfg.step_threads) if cfg.step_threads > 1 else None
    wall, proc, loss = [], [], float("nan")
    for step in range(steps + WARMUP):
        images, tgt = make_batch(data, _batch_indices(cfg, step, len(data)), cfg.data.max_depth, cpu)
        t, c = time.perf_counter(), time.process_time()
        opt.zero_grad(set_to_none=True)
        _, parts = step_gradients(model, images, tgt, cfg, precision, shards)  # the training run's step (split with step_threads)
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        if step >= WARMUP:
            wall.append(time.perf_counter() - t)
            proc.append(time.process_time() - c)
        loss = float(parts["loss"])
    if shards is not None:
        shards.close()
    return {"sec_per_step": statistics.median(wall), "cpu_s_per_step": statistics.median(proc),
            "steps_per_s": 1.0 / statistics.median(wall), "last_loss": loss}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/spatial/default.yaml")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--samples", type=int, default=64)
    ap.add_argument("--precision", default="fp32,bf16",
                    help="comma-separated (one value, so key=value overrides may follow it)")
    ap.add_argument("overrides", nargs="*", metavar="key=value")
    args = ap.parse_args()
    precisions = args.precision.split(",")
    bad = [p for p in precisions if p not in ("fp32", "bf16")]
    if bad:
        raise SystemExit(f"--precision takes fp32 and/or bf16, comma-separated; got {bad[0]!r}")
    cfg = config_lib.resolve(SpatialPretrainConfig, args.config, args.overrides)
    data = generate_dataset(cfg.data, "train", args.samples, progress=False)
    rows = {}
    with torch_threads(cfg.num_threads):
        for precision in precisions:
            load = os.getloadavg()[0]
            rows[precision] = {**time_steps(cfg, data, precision, args.steps), "load_before": load}
            r = rows[precision]
            print(f"{precision}: {r['sec_per_step'] * 1e3:.0f} ms/step wall, {r['cpu_s_per_step'] * 1e3:.0f} CPU ms/step, "
                  f"loss {r['last_loss']:.3f} (load {load:.1f})", flush=True)
    print(json.dumps({"config": args.config, "batch_size": cfg.batch_size, "threads": cfg.num_threads, "step_threads": cfg.step_threads,
                      "bf16_units": cpu_bf16_matmul(), "torch": torch.__version__, "rows": rows}))


if __name__ == "__main__":
    main()
