"""Success rate of a policy on the tabletop suite, for SFT's periodic and final evaluation.

The episodes run through the project's one closed-loop evaluator (:func:`savla.eval.evaluate.evaluate`),
all of a call in lockstep: one batched ``policy.act`` per chunk for every episode still running,
then each env executes the first ``n_exec`` actions of its chunk (stopping early when its
episode ends). Episode ``i`` of a task is reset with seed ``seed + i`` and, when perturbed,
sample ``i``, so a call is deterministic and comparable across policies. The initial flow noise
of a chunk comes from one generator, drawn for the running episodes in order.
"""

from __future__ import annotations

import argparse
import json
import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from savla.envs import EnvConfig, list_tasks, parse_perturb
from savla.envs.eval_sets import EpisodeSpec
from savla.eval.evaluate import evaluate
from savla.models.checkpoint import load_policy
from savla.models.policy import FlowPolicyBase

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


class SharedNoiseActor:
    """``act(obs, episodes)`` with x_1 drawn from one generator for the running episodes, in order
    (idle workers get zero chunks and draw nothing)."""

    def __init__(self, policy: FlowPolicyBase, noise_seed: int) -> None:
        self.policy = policy
        self.gen = torch.Generator().manual_seed(noise_seed)

    def act(self, obs: dict[str, Any], episodes: list[int | None]) -> np.ndarray:
        cfg = self.policy.cfg
        idx = [b for b, e in enumerate(episodes) if e is not None]
        out = np.zeros((len(episodes), cfg.horizon, cfg.action_dim), dtype=np.float32)  # (num_envs, H, A)
        if not idx:
            return out
        running = {k: (tuple(v[b] for b in idx) if k == "instruction" else np.asarray(v)[idx]) for k, v in obs.items()}
        noise = torch.randn(len(idx), cfg.horizon, cfg.action_dim, generator=self.gen)  # (n, H, A)
        out[idx] = np.asarray(self.policy.act(running, noise=noise))
        return out


@torch.no_grad()
def evaluate_success(
    policy: FlowPolicyBase,
    tasks: list[str],
    episodes_per_task: int,
    *,
    perturb: str | None = None,
    seed: int = 10_000,
    max_steps: int | None = None,
    noise_seed: int = 0,
) -> EvalResult:
    """Run ``episodes_per_task`` episodes of every task and count successes."""
    family, level = parse_perturb(perturb) or ("none", 0)
    specs = [EpisodeSpec(task, family, level, i, env_seed=seed + i) for task in tasks for i in range(episodes_per_task)]
    env = EnvConfig(image_size=policy.cfg.image_size, max_steps=max_steps)
    was_training = policy.training
    policy.eval()
    try:
        records = evaluate(SharedNoiseActor(policy, noise_seed).act, specs, n_exec=policy.cfg.n_exec, num_envs=len(specs),
                           asynchronous=False, progress=False, env=env)
    finally:
        policy.train(was_training)
    per_task: dict[str, tuple[int, int]] = {}
    for rec in records:
        s, n = per_task.get(rec.task, (0, 0))
        per_task[rec.task] = (s + int(rec.success), n + 1)
    result = EvalResult(episodes=len(records), successes=sum(r.success for r in records), per_task=per_task, perturb=perturb)
    log.info("eval %s: success %.3f over %d episodes", perturb or "unperturbed", result.success_rate, result.episodes)
    return result


def main(argv: list[str] | None = None) -> None:
    """``python -m savla.train.sft_eval CKPT [--perturb camera:3] [--episodes 10]``: one JSON line."""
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
