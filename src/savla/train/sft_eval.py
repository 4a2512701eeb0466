"""Success rate of a policy on the tabletop suite, for SFT's periodic and final evaluation.

All episodes of one call step in lockstep: one batched ``policy.act`` per chunk for every episode
still running, then each env executes the first ``n_exec`` actions of its chunk (stopping early
when its episode ends). Episode ``i`` of a task is reset with seed ``seed + i`` and, when
perturbed, ``options={"sample": i}``, so a call is deterministic and comparable across policies.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from savla.models.policy import FlowMatchingPolicy

log = logging.getLogger(__name__)


@dataclass
class EvalResult:
    """Successes per task over ``episodes`` episodes each."""

    episodes: int  # total episodes
    successes: int
    per_task: dict[str, tuple[int, int]] = field(default_factory=dict)  # task -> (successes, episodes)
    perturb: str | None = None

    @property
    def success_rate(self) -> float:
        return self.successes / max(self.episodes, 1)

    def to_dict(self) -> dict[str, Any]:
        return {
            "success_rate": self.success_rate,
            "episodes": self.episodes,
            "successes": self.successes,
            "perturb": self.perturb,
            "per_task": {t: {"successes": s, "episodes": n} for t, (s, n) in self.per_task.items()},
        }


def _stack(obs_list: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {"instruction": tuple(o["instruction"] for o in obs_list)}
    for key in obs_list[0]:
        if key != "instruction":
            out[key] = np.stack([o[key] for o in obs_list])
    return out


@torch.no_grad()
def evaluate_success(
    policy: FlowMatchingPolicy,
    tasks: list[str],
    episodes_per_task: int,
    *,
    perturb: str | None = None,
    seed: int = 10_000,
    max_steps: int | None = None,
    noise_seed: int = 0,
) -> EvalResult:
    """Run ``episodes_per_task`` episodes of every task and count successes."""
    from savla.envs import make_env

    cfg = policy.cfg
    was_training = policy.training
    policy.eval()
    specs = [(task, i) for task in tasks for i in range(episodes_per_task)]
    envs = [make_env(task, perturb=perturb, image_size=cfg.image_size, max_steps=max_steps) for task, _ in specs]
    gen = torch.Generator().manual_seed(noise_seed)
    try:
        obs = []
        for env, (_, i) in zip(envs, specs, strict=True):
            o, _ = env.reset(seed=seed + i, options={"sample": i} if perturb else None)
            obs.append(o)
        running = np.ones(len(envs), dtype=bool)
        success = np.zeros(len(envs), dtype=bool)
        while running.any():
            idx = np.flatnonzero(running)
            noise = torch.randn(len(idx), cfg.horizon, cfg.action_dim, generator=gen)
            chunks = policy.act(_stack([obs[j] for j in idx]), noise=noise)  # (n, H, A)
            for row, j in enumerate(idx):
                for a in chunks[row, : cfg.n_exec]:
                    o, _, terminated, truncated, info = envs[j].step(a)
                    obs[j] = o
                    success[j] |= bool(info.get("success", False))
                    if terminated or truncated:
                        running[j] = False
                        break
    finally:
        for env in envs:
            env.close()
        policy.train(was_training)
    per_task: dict[str, tuple[int, int]] = {}
    for (task, _), ok in zip(specs, success, strict=True):
        s, n = per_task.get(task, (0, 0))
        per_task[task] = (s + int(ok), n + 1)
    result = EvalResult(episodes=len(specs), successes=int(success.sum()), per_task=per_task, perturb=perturb)
    log.info("eval %s: success %.3f over %d episodes", perturb or "unperturbed", result.success_rate, result.episodes)
    return result


def main(argv: list[str] | None = None) -> None:
    """``python -m savla.train.sft_eval CKPT [--perturb camera:3] [--episodes 10]``: one JSON line."""
    import argparse
    import json

    from savla.envs import list_tasks
    from savla.models.checkpoint import load_policy

    ap = argparse.ArgumentParser(description="success rate of a policy checkpoint on the tabletop suite")
    ap.add_argument("checkpoint")
    ap.add_argument("--episodes", type=int, default=10, help="episodes per task")
    ap.add_argument("--perturb", default=None, help="family:level, e.g. camera:3")
    ap.add_argument("--tasks", default=None, help="comma-separated tasks (default: all)")
    ap.add_argument("--seed", type=int, default=10_000)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    tasks = args.tasks.split(",") if args.tasks else list_tasks()
    res = evaluate_success(load_policy(args.checkpoint), tasks, args.episodes, perturb=args.perturb, seed=args.seed)
    print(json.dumps({"checkpoint": args.checkpoint, **res.to_dict()}))


if __name__ == "__main__":
    main()
