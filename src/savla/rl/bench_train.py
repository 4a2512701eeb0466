"""Where an RL training iteration's time goes, end to end (``savla bench rl``).

Each setting (a number of env workers) is a real :func:`~savla.rl.trainer.train_rl` run of the
preset into a scratch folder: rollout, advantages, the PPO update with the preset's epochs and
minibatches, logging and a checkpoint after every iteration (``checkpoint_every=1``: an upper bound
on the checkpoint's share; a ``key=value`` override changes it). The breakdown comes from the
``time/*`` keys the trainer logs to ``metrics.jsonl``, so the bench measures what training runs
do. The first iteration pays one-off costs (worker start-up, instruction embeddings) and is left
out of the means when there are more. The bare vector-env rate under random actions is measured
in the same process, with the same workers and env settings, just before each run.

The run starts from a freshly initialised policy saved by the normal checkpoint code (``plain``:
the SFT baseline's architecture; ``fused``: with Spatial Token Fusion over a freshly initialised
spatial encoder saved by the spatial-checkpoint code), so it needs no download and no earlier run;
its actions are random-looking, which is fine for timing (episodes then mostly run to the limit).

With ``engine.overlap_update=true`` an iteration's wall holds its update and the *next* rollout
(played beside it), so the per-iteration stage means shift work between iterations; the end-to-end
rate counts each rollout's env steps in the iteration that played it (:func:`played_env_steps`), so
it compares runs with and without the overlap, as do ``all_iterations_s`` and
``env_steps_per_s_all`` (every iteration, the first included). The pipeline drains at checkpoints: pass ``checkpoint_every`` above the iteration count, or
every iteration checkpoints and nothing overlaps.
"""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from savla import config as config_lib
from savla.errors import SavlaError
from savla.models.checkpoint import read_env_config, save_policy
from savla.models.policy import FlowMatchingPolicy, PolicyConfig
from savla.models.spatial import SpatialEncoder, SpatialEncoderConfig, save_spatial
from savla.rl.bench import bare_rate
from savla.rl.config import RLConfig
from savla.rl.trainer import rollout_env, train_rl, training_specs
from savla.rl.worker_pool import preload_worker_modules
from savla.utils.run_dir import read_metrics

log = logging.getLogger(__name__)

PolicyKind = Literal["plain", "fused"]

# per-iteration stage times summed over the measured iterations (metrics.jsonl keys)
_STAGES = {"iteration_s": "time/iteration_s", "rollout_s": "time/rollout_s", "env_wait_s": "time/env_wait_s",
           "policy_s": "time/policy_s", "update_s": "time/update_s", "other_s": "time/other_s",
           "env_steps": "rollout/env_steps", "cpu_s": "time/cpu_s",
           "update_overlap_s": "time/update_overlap_s", "next_rollout_s": "time/next_rollout_s"}  # engine.overlap_update


def fresh_policy(kind: PolicyKind, folder: Path, image_size: int = 64, seed: int = 0) -> Path:
    """An untrained policy folder (``folder/policy``) of the SFT presets' architecture.

    ``fused`` also writes an untrained spatial encoder (``folder/spatial``, the default
    architecture of configs/spatial/default.yaml) that the policy's config points at.
    """
    if kind not in ("plain", "fused"):
        raise SavlaError(f"--policy must be plain or fused, got {kind!r}")
    torch.manual_seed(seed)
    spatial: str | None = None
    if kind == "fused":
        spatial = str(save_spatial(SpatialEncoder(SpatialEncoderConfig(image_size=image_size)), folder / "spatial"))
    cfg = PolicyConfig(vision="efficientnet", fusion="on" if spatial else "off", spatial_checkpoint=spatial,
                       image_size=image_size)  # configs/sft/default.yaml and fusion.yaml
    return save_policy(FlowMatchingPolicy(cfg), folder / "policy")


def played_env_steps(metrics: list[dict[str, Any]]) -> list[float]:
    """Env steps of the rollouts played within each iteration's wall time.

    Sequentially that is the iteration's own rollout. With ``engine.overlap_update`` an iteration's
    rollout may have been played in the previous iteration (``time/rollout_ahead`` 1), beside its
    update, and it may play the next one: counting each rollout where its time was spent keeps
    steps and seconds of a window of iterations together (a drained last iteration plays none).
    """
    steps = [float(m.get("rollout/env_steps", 0.0)) for m in metrics]
    ahead = [bool(m.get("time/rollout_ahead", 0.0)) for m in metrics] + [False]
    return [(0.0 if ahead[i] else steps[i]) + (steps[i + 1] if ahead[i + 1] else 0.0) for i in range(len(steps))]


def summarize(metrics: list[dict[str, Any]]) -> dict[str, float]:
    """Mean per-iteration breakdown of one run's metrics (the first iteration left out when there are more)."""
    if not metrics:
        raise SavlaError("the benchmark run logged no iterations")
    first = 1 if len(metrics) > 1 else 0
    measured = metrics[first:]
    sums = {name: float(sum(m.get(key, 0.0) for m in measured)) for name, key in _STAGES.items()}
    played = float(sum(played_env_steps(metrics)[first:]))
    n = len(measured)
    out = {name: v / n for name, v in sums.items()}
    every_s = float(sum(m["time/iteration_s"] for m in metrics))
    out.update(
        all_iterations_s=every_s,  # the first included: with overlap_update the rollouts played ahead are in it
        env_steps_per_s_all=float(sum(m.get("rollout/env_steps", 0.0) for m in metrics)) / max(every_s, 1e-9),
        iterations_measured=float(n),
        first_iteration_s=float(metrics[0]["time/iteration_s"]),
        startup_s=float(metrics[0]["time/startup_s"]),
        env_steps_per_s=played / max(sums["iteration_s"], 1e-9),  # end to end: steps played in those seconds
        cpu_ms_per_step=1e3 * sums["cpu_s"] / max(played, 1.0),  # trainer + env workers
        rollout_env_steps_per_s=sums["env_steps"] / max(sums["rollout_s"], 1e-9),
        # the share of wall time the update holds the run up: what of it no rollout ran beside
        update_fraction=(sums["update_s"] - sums["update_overlap_s"]) / max(sums["iteration_s"], 1e-9),
    )
    return out


def bench_setting(preset: str | Path | None, overrides: list[str], init: Path, num_envs: int, iterations: int,
                  bare_steps: int, out: Path) -> dict[str, float]:
    """One ``train_rl`` run at ``num_envs`` workers into ``out`` and the bare env rate beside it."""
    cfg = config_lib.resolve(RLConfig, preset, ["checkpoint_every=1", *overrides, f"rollout.num_envs={num_envs}",
                                                f"iterations={iterations}"])
    if cfg.engine.overlap_update and cfg.checkpoint_every < iterations:
        log.warning("engine.overlap_update drains at every checkpoint (checkpoint_every=%d): pass checkpoint_every=%d "
                    "to overlap every iteration but the last", cfg.checkpoint_every, iterations)
    specs = training_specs(cfg.rollout)
    env = rollout_env(cfg.rollout, read_env_config(init))  # the envs the run will play
    tasks = [specs[i % len(specs)].task for i in range(num_envs)]
    preload_worker_modules()  # the bare env's workers would otherwise start the forkserver without it
    bare = bare_rate(tasks, bare_steps, asynchronous=cfg.rollout.asynchronous, env=env)
    log.info("bare env rate at %d envs: %.1f steps/s", num_envs, bare)
    train_rl(cfg, init, out)
    row = summarize(read_metrics(out))
    row.update(num_envs=float(num_envs), bare_env_steps_per_s=bare)
    log.info("%d envs: %.1f env steps/s end to end (%.1f s per iteration)", num_envs, row["env_steps_per_s"],
             row["iteration_s"])
    return row


def bench_rl(
    preset: str | Path | None,
    overrides: list[str] | None = None,
    *,
    num_envs: tuple[int, ...] = (16, 48, 64),
    iterations: int = 3,
    policy: PolicyKind = "fused",
    init: str | Path | None = None,
    bare_steps: int = 20,
    out: str | Path | None = None,
) -> dict[str, Any]:
    """Breakdown of each setting (``settings``) and, at top level, the keys of the fastest one.

    ``init``: time this policy folder instead of a fresh ``policy``; ``out``: keep the runs there
    (default: a temporary folder, removed afterwards).
    """
    if not num_envs or min(num_envs) < 1 or iterations < 1 or bare_steps < 1:
        raise SavlaError("--num-envs, --iterations and --bare-steps must be >= 1")
    if out is not None and Path(out).exists() and any(Path(out).iterdir()):
        raise SavlaError(f"'{out}' is not empty; pick a new --out for the benchmark runs")
    source = str(init) if init is not None else policy
    with tempfile.TemporaryDirectory(prefix="savla-bench-rl-") as scratch:
        root = Path(out) if out is not None else Path(scratch)
        if init is None:
            init = fresh_policy(policy, root / "init")
        rows = [bench_setting(preset, list(overrides or []), Path(init), n, iterations, bare_steps, root / f"envs_{n}")
                for n in num_envs]
    best = max(rows, key=lambda r: r["env_steps_per_s"])
    return {**best, "policy": source, "settings": rows}


def format_table(result: dict[str, Any]) -> str:
    """The per-setting breakdown as a fixed-width table (seconds per iteration, rates per second)."""
    head = (f"{'envs':>5} {'iter s':>7} {'rollout s':>9} {'env wait':>8} {'policy':>7} {'update s':>8} {'other s':>7} "
            f"{'steps/s':>8} {'bare/s':>7} {'update %':>8} {'startup s':>9} {'CPU ms/step':>11} {'overlap s':>9} "
            f"{'all iter s':>10}")
    lines = [head]
    for r in result["settings"]:
        lines.append(f"{int(r['num_envs']):>5} {r['iteration_s']:>7.2f} {r['rollout_s']:>9.2f} {r['env_wait_s']:>8.2f} "
                     f"{r['policy_s']:>7.2f} {r['update_s']:>8.2f} {r['other_s']:>7.2f} {r['env_steps_per_s']:>8.1f} "
                     f"{r['bare_env_steps_per_s']:>7.1f} {100 * r['update_fraction']:>7.1f}% {r['startup_s']:>9.1f} "
                     f"{r['cpu_ms_per_step']:>11.2f} {r['update_overlap_s']:>9.2f} {r['all_iterations_s']:>10.2f}")
    return "\n".join(lines)


def rounded(result: dict[str, Any], digits: int = 4) -> dict[str, Any]:
    """JSON-ready copy with floats rounded."""
    def clean(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list):
            return [clean(x) for x in v]
        return round(v, digits) if isinstance(v, float) and np.isfinite(v) else v

    return clean(result)
