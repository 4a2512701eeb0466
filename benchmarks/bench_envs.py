"""Tabletop env throughput: image size x number of envs, and what shadows / MSAA cost.

Runs ``savla envs bench`` once per configuration (a fresh process each, so no renderer or GL state
is shared) and prints a markdown table to stdout. Run it on a quiet machine:

    .venv/bin/python benchmarks/bench_envs.py [--steps 1000]

Targets on a 2-core CPU machine, one env per core, both cameras rendered each step:
>= 300 env steps/s per core at 64x64 and >= 150 at 128x128 (shadows and MSAA off).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CONFIGS = [
    # (image size, envs, extra flags)
    (64, 1, []),
    (64, 2, []),
    (128, 1, []),
    (128, 2, []),
    (224, 1, []),
    (64, 1, ["--shadows"]),
    (64, 1, ["--msaa", "4"]),
    (128, 1, ["--shadows", "--msaa", "4"]),
]


def run(image_size: int, num_envs: int, extra: list[str], steps: int) -> dict:
    cmd = [sys.executable, "-m", "savla.cli.main", "envs", "bench", "--num-envs", str(num_envs), "--steps", str(steps), "--image-size", str(image_size), *extra]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=600, help="vector steps per configuration")
    args = parser.parse_args()
    print("| image | envs | shadows | msaa | steps/s (all) | steps/s per core | render ms/step | physics ms/step | CPU ms/step | steps/s per core from CPU time |")
    print("|---:|---:|:---:|---:|---:|---:|---:|---:|---:|---:|")
    for size, n, extra in CONFIGS:
        r = run(size, n, extra, args.steps)
        print(
            f"| {r['image_size']} | {r['num_envs']} | {'on' if r['shadows'] else 'off'} | {r['msaa']} | "
            f"{r['steps_per_s']:.0f} | {r['steps_per_s_per_core']:.0f} | {r['render_ms']:.2f} | {r['physics_ms']:.2f} | "
            f"{r['cpu_ms']:.2f} | {r['steps_per_s_per_core_cpu']:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
