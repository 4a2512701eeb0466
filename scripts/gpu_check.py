"""SFT, RL and eval smoke runs of one policy on one device: steps/s and peak GPU memory per stage.

    python scripts/gpu_check.py --policy small --device cuda     # the small policy (main .venv)
    python scripts/gpu_check.py --policy pi05 --device cuda      # the tiny pi0.5 (.venv-pi05)
    python scripts/gpu_check.py --policy small --device cpu --steps 2   # a dry run of the same code

Inputs are synthetic observations of the env contract (uint8 views, proprio, instruction), so the
check needs no simulator or renderer: it measures the model side of each stage.
- sft:  Adam steps of ``policy.loss`` on a batch of ``--batch`` chunks.
- rl:   one PPO iteration = prefix + value + chain sampling for ``--envs`` envs x 2 chunk steps,
        then ``PPO.update`` (1 epoch, 2 minibatches) on the expert, noise and value heads.
- eval: ``policy.act`` (deterministic ODE chain) on ``--envs`` observations.
Prints one JSON line: {"policy", "device", "stages": {stage: {"steps_per_s", "peak_mem_mib"}}}.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch


def make_policy(kind: str) -> Any:
    if kind == "small":
        from savla.models.policy import FlowMatchingPolicy, PolicyConfig

        return FlowMatchingPolicy(PolicyConfig())
    from savla.models.pi05 import Pi05Config, Pi05FlowPolicy

    return Pi05FlowPolicy(Pi05Config())


def fake_obs(policy: Any, n: int, seed: int) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    size = int(getattr(policy.cfg, "image_size", 64))
    obs: dict[str, Any] = {v: rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8) for v in policy.cfg.views}
    obs["proprio"] = rng.uniform(-1, 1, (n, policy.cfg.proprio_dim)).astype(np.float32)
    obs["instruction"] = ["put the red cube on the plate"] * n
    return obs


def timed(step: Callable[[], Any], steps: int, device: torch.device) -> dict[str, float | None]:
    """One warm-up call, then ``steps`` timed calls: rate and the peak memory of the timed part."""
    step()
    cuda = device.type == "cuda"
    if cuda:
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    if cuda:
        torch.cuda.synchronize(device)
    wall = time.perf_counter() - t0
    peak = torch.cuda.max_memory_allocated(device) / 2**20 if cuda else None
    return {"steps_per_s": round(steps / wall, 3), "peak_mem_mib": None if peak is None else round(peak, 1)}


def sft_stage(policy: Any, batch_size: int, steps: int, device: torch.device) -> dict[str, float | None]:
    policy.train()
    batch = policy.preprocess(fake_obs(policy, batch_size, 0))
    batch["actions"] = torch.rand(batch_size, policy.cfg.horizon, policy.cfg.action_dim, device=device) * 2 - 1
    opt = torch.optim.AdamW(policy.sft_parameters(), lr=1e-4)

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        policy.loss(batch)[0].backward()
        opt.step()

    return timed(step, steps, device)


def rl_stage(policy: Any, envs: int, steps: int, device: torch.device) -> dict[str, float | None]:
    from savla.models.noise import ExplorationNoise, NoiseConfig
    from savla.models.value import ValueHead
    from savla.rl.buffer import RolloutBuffer
    from savla.rl.chain import sample_chain
    from savla.rl.ppo import PPO, PPOConfig

    policy.freeze_for_rl()
    noise = ExplorationNoise(NoiseConfig(mode="scan"), policy.feature_width, policy.cfg.action_dim).to(device)
    value = ValueHead(policy.pooled_width).to(device)
    ppo = PPO(policy, noise, value, PPOConfig(update_epochs=1, num_minibatches=2), n_exec=policy.cfg.n_exec)
    gen, update_gen = torch.Generator().manual_seed(0), torch.Generator(device=device).manual_seed(1)
    observations = [fake_obs(policy, envs, seed) for seed in range(2)]

    def step() -> None:
        policy.eval()
        buf = RolloutBuffer(num_envs=envs)
        for t, obs in enumerate(observations):
            with torch.no_grad():
                prefix = policy.encode_prefix(policy.preprocess(obs))
                s = sample_chain(policy, noise, prefix, batch=envs, n_exec=policy.cfg.n_exec, train_step=0,
                                 stochastic_steps="one", generator=gen)
                v = value(prefix.pooled).float().cpu()
            buf.add(prefix.detach(), s.chain, s.stochastic, s.terms, v, torch.randn(envs),
                    torch.zeros(envs, dtype=torch.bool), torch.full((envs,), t == len(observations) - 1), torch.zeros(envs))
        ppo.update(buf.finish(0.99, 0.95), train_step=0, generator=update_gen)

    return timed(step, steps, device)


def eval_stage(policy: Any, envs: int, steps: int, device: torch.device) -> dict[str, float | None]:
    policy.eval()
    obs = fake_obs(policy, envs, 2)
    return timed(lambda: policy.act(obs), steps, device)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--policy", choices=["small", "pi05"], required=True)
    ap.add_argument("--device", default="cuda", help="cuda (the check) or cpu (a dry run of the same code)")
    ap.add_argument("--steps", type=int, default=10, help="timed steps per stage (after one warm-up step)")
    ap.add_argument("--batch", type=int, default=32, help="SFT batch size")
    ap.add_argument("--envs", type=int, default=16, help="envs of the RL and eval stages")
    args = ap.parse_args(argv)
    if args.steps <= 0 or args.batch <= 0 or args.envs < 2:
        print("gpu_check: --steps and --batch must be positive and --envs at least 2", file=sys.stderr)
        return 2
    from savla.errors import SavlaError
    from savla.utils.device import resolve_device

    try:
        device = resolve_device(args.device)
        torch.manual_seed(0)
        policy = make_policy(args.policy).to(device)
    except SavlaError as exc:
        print(f"gpu_check: {exc}", file=sys.stderr)
        return 2
    stages = {"sft": sft_stage(policy, args.batch, args.steps, device),
              "rl": rl_stage(policy, args.envs, max(1, args.steps // 5), device),
              "eval": eval_stage(policy, args.envs, args.steps, device)}
    gpu = torch.cuda.get_device_name(device) if device.type == "cuda" else None
    print(json.dumps({"policy": args.policy, "device": str(device), "gpu": gpu, "torch": torch.__version__,
                      "params_m": round(sum(p.numel() for p in policy.parameters()) / 1e6, 3), "stages": stages}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
