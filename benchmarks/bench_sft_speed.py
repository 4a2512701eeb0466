"""SFT optimiser steps per second on cached frozen features: the real ``run_sft`` loop, timed.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_sft_speed.py --data runs/demos/tabletop.hdf5 \
        [--config configs/sft/default.yaml] [--steps 200] [--repeats 3] [key=value ...]

Each repeat is a fresh ``run_sft`` of ``--steps`` steps (no validation, evaluation or intermediate
checkpoint; the feature cache is built once, then loaded) into a scratch folder. Its rate is read
from the ``time/steps_per_s`` (and ``time/cpu_s_per_step``: CPU seconds of all threads, which other
jobs on a shared machine disturb less) that SFT logs every ``log_every`` steps, with the first
window left out (one-off set-up costs). Prints one row per repeat with the machine's load average before it,
then one JSON line (median rate, the repeats, the final training losses, threads, OpenMP wait
policy, CPU model).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import tempfile
import time
from pathlib import Path

from savla.utils.threads import passive_openmp_waits

passive_openmp_waits()  # as the savla CLI does, before torch loads libgomp (an explicit OMP_WAIT_POLICY wins)

import torch  # noqa: E402

from savla import config as config_lib  # noqa: E402
from savla.train.sft import SFTConfig, run_sft  # noqa: E402
from savla.utils.run_dir import read_metrics  # noqa: E402


def cpu_model() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").is_file() else []:
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown"


def one_run(cfg: SFTConfig, data: list[str], out: Path) -> tuple[float, float | None, float]:
    """(steps/s and CPU ms per step after the first logging window, last logged training loss) of one run."""
    run_sft(cfg, data, out)
    rows = [m for m in read_metrics(out) if "time/steps_per_s" in m]
    timed = rows[1:] or rows
    rate = cfg.log_every * len(timed) / sum(cfg.log_every / m["time/steps_per_s"] for m in timed)
    cpu = [m["time/cpu_s_per_step"] for m in timed if "time/cpu_s_per_step" in m]
    return rate, 1e3 * statistics.mean(cpu) if cpu else None, float(rows[-1]["train/loss"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--config", default="configs/sft/default.yaml")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cache", default="runs/cache/sft_features", help="feature cache folder (shared with savla train sft)")
    ap.add_argument("overrides", nargs="*", metavar="key=value")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    fixed = [f"steps={args.steps}", "val_every=0", "eval_every=0", "final_eval_episodes=0", f"ckpt_every={args.steps}",
             "log_every=25", f"feature_cache_dir={args.cache}"]
    cfg = config_lib.resolve(SFTConfig, args.config, [*fixed, *args.overrides])
    rates, cpus, losses = [], [], []
    with tempfile.TemporaryDirectory(prefix="savla-bench-sft-") as scratch:
        for r in range(args.repeats):
            load = os.getloadavg()[0]
            t0 = time.perf_counter()
            rate, cpu, loss = one_run(cfg, args.data, Path(scratch) / f"run{r}")
            rates.append(rate)
            cpus.append(cpu)
            losses.append(loss)
            print(json.dumps({"repeat": r, "steps_per_s": round(rate, 3), "cpu_ms_per_step": cpu and round(cpu, 1),
                              "final_train_loss": round(loss, 5),
                              "load_before": round(load, 2), "wall_s": round(time.perf_counter() - t0, 1)}), flush=True)
    print(json.dumps({"steps_per_s_median": round(statistics.median(rates), 3), "steps_per_s": [round(x, 3) for x in rates],
                      "cpu_ms_per_step": [x and round(x, 1) for x in cpus],
                      "final_train_loss": [round(x, 5) for x in losses], "batch_size": cfg.batch_size,
                      "torch_threads": torch.get_num_threads(), "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
                      "cpu": cpu_model()}))


if __name__ == "__main__":
    main()
