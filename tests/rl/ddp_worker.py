"""One rank of the distributed-PPO test: the same toy update, its minibatches shared by ranks."""

from __future__ import annotations

import os
from pathlib import Path

import torch
from double import DoublePolicy

from savla.models.noise import ExplorationNoise, NoiseConfig
from savla.models.value import ValueHead
from savla.rl.buffer import RolloutBuffer, Transitions
from savla.rl.chain import sample_chain
from savla.rl.ppo import PPO, PPOConfig

BATCH = 30  # minibatches of 15 rows: unequal shares (8 + 7) on two ranks


def toy_run(mode: str, level: str = "chunk") -> tuple[PPO, Transitions, torch.Generator]:
    """Heads, PPO and one rollout's transitions, identical in every process (fixed seeds)."""
    torch.manual_seed(0)
    policy = DoublePolicy()
    noise = ExplorationNoise(NoiseConfig(mode=mode, sde_a=0.5), policy.cfg.dim, 7)
    value = ValueHead(policy.cfg.dim, None)
    ppo = PPO(policy, noise, value, PPOConfig(lr_policy=3e-3, lr_value=1e-3, num_minibatches=2, update_epochs=2,
                                                       ratio_level=level), n_exec=5)
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(BATCH, policy.cfg.obs_dim, generator=gen)
    with torch.no_grad():
        prefix = policy.encode_prefix(obs)
        s = sample_chain(policy, noise, prefix, batch=BATCH, n_exec=5, train_step=0, generator=gen)
        values = value(prefix.pooled)
    reward = -((s.actions[:, :5] - 0.8) ** 2).mean(dim=(1, 2))
    buf = RolloutBuffer(BATCH)
    ones = torch.ones(BATCH, dtype=torch.bool)
    buf.add(prefix, s.chain, s.stochastic, s.terms, values, reward, ones, ones, torch.zeros(BATCH))
    return ppo, buf.finish(0.99, 0.95), gen


def trained_weights(ppo: PPO) -> dict[str, torch.Tensor]:
    out = {f"policy.{k}": v.detach().clone() for k, v in ppo.policy.state_dict().items()}
    out.update({f"noise.{k}": v.detach().clone() for k, v in ppo.noise.state_dict().items()})
    out.update({f"value.{k}": v.detach().clone() for k, v in ppo.value.state_dict().items()})
    return out


def rank_main(rank: int, world: int, store: str, out_dir: str, mode: str, level: str = "chunk",
              nan_rank: int | None = None) -> None:
    """``nan_rank``: that rank's loss of the first minibatch is NaN (the others' are not)."""
    import torch.distributed as dist

    if rank == nan_rank:
        from savla.rl import ppo as ppo_mod

        real, calls = ppo_mod.ppo_loss, []

        def nan_first(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
            loss, stats = real(*args, **kwargs)
            calls.append(1)
            return (loss * float("nan") if len(calls) == 1 else loss), stats

        ppo_mod.ppo_loss = nan_first

    os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")  # ranks talk over loopback only
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=world)
    try:
        ppo, data, gen = toy_run(mode, level)
        stats = ppo.update(data, train_step=0, generator=gen)
        torch.save({"weights": trained_weights(ppo), "stats": stats}, Path(out_dir) / f"rank{rank}.pt")
        dist.barrier()  # no rank tears gloo down while the other still talks (that aborts the process)
    finally:
        dist.destroy_process_group()
