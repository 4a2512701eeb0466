"""Short fixed-seed runs of the training and evaluation paths, reduced to their logged numbers.

:func:`record` plays a three-iteration RL run (episodes short enough to end, so rewards and
updates are not zero), a four-step SFT run (with periodic and final
evaluation), two evaluations (deterministic chain, and the RL checkpoint's sampled chain), a
scripted-expert evaluation, a demo collection and the expert's phase trace, all on the tiny
policy the other tests build. Wall-clock fields are dropped; everything else must replay
bit for bit. ``golden.json`` holds what the code gave when it was recorded, one record per machine
kind (torch build, CPU vendor and kernels: SFT and the rollout's prefix run in bf16 on CPUs with
bfloat16 units, AMX or AVX512-BF16, each with its own kernels, and in fp32 elsewhere, so a run's
numbers are not the same path across kinds)::

    OMP_NUM_THREADS=1 MUJOCO_GL=egl PYTHONPATH=src python tests/regression/golden_runs.py --write

which replaces this machine kind's record and keeps the others. Re-record only on purpose (a change
that is meant to alter results), never to make the test pass; a change that is meant to alter
results re-records on every kind it can, and drops the records it cannot redo.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from pathlib import Path
from typing import Any

GOLDEN = Path(__file__).with_name("golden.json")
ROOT = Path(__file__).resolve().parents[2]
TIMING_KEYS = ("wall_s",)  # besides every metric under time/
TASK = "left-cube-plate"


def _clean(value: Any) -> Any:
    """JSON-stable: NaN -> None, tuples -> lists, timing keys dropped."""
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items() if not (k.startswith("time/") or k in TIMING_KEYS)}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, float) and math.isnan(value):
        return None
    return value


def _tiny_policy(folder: Path) -> Path:
    import torch

    from savla.models.checkpoint import save_policy
    from savla.models.policy import FlowMatchingPolicy, PolicyConfig

    torch.manual_seed(0)
    cfg = PolicyConfig(vision="vit", vit_width=32, vit_depth=1, width=32, heads=2, prefix_depth=1,
                       expert_depth=1, max_lang_tokens=8, fusion_heads=2)
    return save_policy(FlowMatchingPolicy(cfg), folder / "policy")


def _digest(array: Any) -> str:
    import numpy as np

    return hashlib.sha1(np.ascontiguousarray(array).tobytes()).hexdigest()[:16]


def _demos(out: Path) -> dict[str, Any]:
    from savla.data.collect import collect_demos
    from savla.data.hdf5 import read_demos

    summary = collect_demos([TASK, "right-cube-tray"], 2, out, perturb="camera:2", image_size=32, progress=False)
    episodes = [{"task": e.task, "steps": len(e), "actions": _digest(e.actions), "proprio": _digest(e.proprio),
                 "agentview": _digest(e.agentview)} for e in read_demos(out)]
    return {"summary": {k: v for k, v in summary.items() if k != "out"}, "episodes": episodes}


def _sft(demos: Path, out: Path) -> dict[str, Any]:
    from savla.config import resolve
    from savla.train.sft import SFTConfig, run_sft
    from savla.utils.run_dir import read_metrics

    cfg = resolve(SFTConfig, None, [
        "policy.image_size=32", "policy.vision=vit", "policy.vit_patch=16", "policy.vit_width=32", "policy.vit_depth=1",
        "policy.width=32", "policy.heads=2", "policy.prefix_depth=1", "policy.expert_depth=1", "policy.max_lang_tokens=12",
        "policy.fusion_heads=2", "batch_size=8", "warmup_steps=2", "log_every=1", "val_every=2", "val_fraction=0.5",
        "steps=4", "lr=0.003", "eval_every=2", "eval_episodes=1", "final_eval_episodes=2", "eval_max_steps=12",
        "ema_decay=0.9", "feature_cache_dir=null", "device=cpu", "precision=fp32",
    ])
    summary = run_sft(cfg, [str(demos)], out)
    return {"summary": {k: v for k, v in summary.items() if k != "checkpoint"}, "metrics": read_metrics(out)}


def _rl(policy: Path, out: Path) -> dict[str, Any]:
    from savla.rl.trainer import resolve_config, train_rl
    from savla.utils.run_dir import read_metrics

    cfg = resolve_config(ROOT / "configs" / "rl" / "smoke.yaml",
                         ["iterations=3", "rollout.asynchronous=false", "rollout.max_steps=10", "rollout.chunks_per_iter=4",
                          "rollout.prefix_precision=fp32",  # the same numbers on CPUs with and without AMX
                          "device=cpu"], out, resume=False)
    summary = train_rl(cfg, policy, out)
    paths = ("checkpoint", "best_checkpoint")  # this run's temporary folder
    return {"summary": {k: v for k, v in summary.items() if k not in paths}, "metrics": read_metrics(out),
            "checkpoint": summary["checkpoint"]}


def _eval(checkpoint: str, out: Path, **overrides: Any) -> dict[str, Any]:
    from savla.eval.runner import EvalConfig, run_evaluation

    cfg = EvalConfig(checkpoint=checkpoint, tasks=[TASK], perturb="none,camera:2", samples_per_cell=1, num_envs=2,
                     max_steps=12, videos=0, device="cpu", out_dir=str(out), **overrides)
    run_evaluation(cfg)
    data = json.loads((out / "eval.json").read_text())
    noise = data["summary"]["noise"]
    if "source" in noise:  # the checkpoint's path names this run's temporary folder
        noise["source"] = Path(noise["source"].split(" (")[0]).name
    return data


def _expert() -> dict[str, Any]:
    from savla.envs.experts import evaluate_expert

    return evaluate_expert([TASK], "camera:2", 2, seed=3)


def _phases(out: Path) -> dict[str, Any]:
    from savla.eval.phases import plot_expert_phases

    trace = plot_expert_phases(TASK, out / "phases.png", perturb="layout:1", seed=1, sample=1)
    return {k: v for k, v in trace.items() if k != "out"}


def record(work: Path) -> dict[str, Any]:
    """Every run above, into ``work``; returns their numbers (timings dropped)."""
    from savla.utils.threads import torch_threads

    with torch_threads(1):  # float summation order follows the thread count
        policy = _tiny_policy(work)
        demos = _demos(work / "demos.hdf5")
        sft = _sft(work / "demos.hdf5", work / "sft")
        rl = _rl(policy, work / "rl")
        ode = _eval(str(policy), work / "eval_ode")
        sampled = _eval(rl.pop("checkpoint"), work / "eval_policy", noise="policy")
        expert = _expert()
        phases = _phases(work)
    return _clean({"demos": demos, "sft": sft, "rl": rl, "eval_ode": ode, "eval_policy": sampled, "expert": expert,
                   "phases": phases})


def machine() -> dict[str, str]:
    """What the numbers depend on besides the code: torch's build, the CPU kernels it picks (vector
    width; MKL and oneDNN also dispatch on the vendor) and the bfloat16 units, which decide whether
    ``auto`` precision runs SFT and the rollout's prefix in bf16, and with which kernels."""
    import torch

    from savla.utils.device import cpu_bf16_matmul, cpu_vendor

    return {"torch": torch.__version__, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "cpu_vendor": cpu_vendor(), "bf16_matmul": cpu_bf16_matmul()}


def records() -> list[dict[str, Any]]:
    """The recorded ``{"machine": ..., "runs": ...}`` of each machine kind."""
    return json.loads(GOLDEN.read_text())["records"]


if __name__ == "__main__":
    import tempfile

    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: golden_runs.py --write   (re-records tests/regression/golden.json)")
    with tempfile.TemporaryDirectory() as tmp:
        numbers = record(Path(tmp))
    kept = [r for r in records() if r["machine"] != machine()] if GOLDEN.exists() else []
    GOLDEN.write_text(json.dumps({"records": [*kept, {"machine": machine(), "runs": numbers}]}, indent=1, sort_keys=True) + "\n")
    print(f"wrote {GOLDEN}")
