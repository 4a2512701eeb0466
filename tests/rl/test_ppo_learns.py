"""PPO over the chain improves a one-step toy task: the whole gradient path has the right sign."""

from __future__ import annotations

import pytest
import torch

from double import DoublePolicy
from savla.models.noise import ExplorationNoise, NoiseConfig
from savla.models.value import ValueHead
from savla.rl.buffer import RolloutBuffer
from savla.rl.chain import sample_chain
from savla.rl.ppo import PPO, PPOConfig


def _one_step_rollout(policy, noise, value, obs, it, gen, target, group_ids=None):  # noqa: ANN001, ANN202
    """One-chunk episodes from ``obs``, rewarded by closeness of the executed actions to ``target``:
    the filled buffer and the rewards."""
    with torch.no_grad():
        prefix = policy.encode_prefix(obs)
        s = sample_chain(policy, noise, prefix, batch=len(obs), n_exec=5, train_step=it, generator=gen)
        values = value(prefix.pooled)
    r = -((s.actions[:, :5] - target) ** 2).mean(dim=(1, 2))  # (B,)
    buf = RolloutBuffer(len(obs), group_ids=group_ids)
    ones = torch.ones(len(obs), dtype=torch.bool)
    buf.add(prefix, s.chain, s.stochastic, s.terms, values, r, ones, ones, torch.zeros(len(obs)))
    return buf, r



@pytest.mark.parametrize("mode,level", [("sde", "chunk"), ("flow_noise", "chunk"), ("scan", "step"), ("sde", "dim")])
def test_ppo_moves_chunks_towards_the_reward(mode: str, level: str) -> None:
    torch.manual_seed(0)
    policy = DoublePolicy()
    noise = ExplorationNoise(NoiseConfig(mode=mode, sde_a=0.5), policy.cfg.dim, 7)
    value = ValueHead(policy.cfg.dim, None)
    ppo = PPO(policy, noise, value, PPOConfig(lr_policy=3e-3, lr_value=1e-3, num_minibatches=2, update_epochs=2,
                                                       ratio_level=level), n_exec=5)
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(64, policy.cfg.obs_dim, generator=gen)
    target = torch.full((5, 7), 0.8)
    history = []
    for it in range(15):
        buf, r = _one_step_rollout(policy, noise, value, obs, it, gen, target)
        history.append(r.mean().item())
        ppo.update(buf.finish(0.99, 0.95), train_step=it, generator=gen)
    assert sum(history[-3:]) / 3 > sum(history[:3]) / 3 + 0.1, history


def test_critic_warmup_trains_only_the_value_head_then_the_policy() -> None:
    torch.manual_seed(0)
    policy = DoublePolicy()
    noise = ExplorationNoise(NoiseConfig(mode="flow_noise"), policy.cfg.dim, 7)
    value = ValueHead(policy.cfg.dim, None)
    ppo = PPO(policy, noise, value, PPOConfig(lr_policy=3e-3, lr_value=1e-3, critic_warmup_iterations=2), n_exec=5)
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(32, policy.cfg.obs_dim, generator=gen)

    def snapshot(module: torch.nn.Module) -> list[torch.Tensor]:
        return [p.detach().clone() for p in module.parameters() if p.requires_grad]

    def changed(before: list[torch.Tensor], module: torch.nn.Module) -> bool:
        return any(not torch.equal(a, b) for a, b in zip(before, snapshot(module)))

    for it, warm in [(0, True), (1, True), (2, False)]:
        buf, _ = _one_step_rollout(policy, noise, value, obs, it, gen, 0.0)
        pol, noi, val = snapshot(policy), snapshot(noise), snapshot(value)
        stats = ppo.update(buf.finish(0.99, 0.95), train_step=it, generator=gen)
        assert stats["train/critic_only"] == float(warm)
        assert changed(val, value)
        assert changed(pol, policy) != warm and changed(noi, noise) != warm


def test_group_advantage_learns_without_a_critic() -> None:
    """16 starts x 4 plays: the leave-one-out baseline alone points the chain towards the reward."""
    torch.manual_seed(0)
    policy = DoublePolicy()
    noise = ExplorationNoise(NoiseConfig(mode="sde", sde_a=0.5), policy.cfg.dim, 7)
    value = ValueHead(policy.cfg.dim, None)
    ppo = PPO(policy, noise, value, PPOConfig(lr_policy=3e-3, num_minibatches=2, update_epochs=2, advantage="group",
                                              ratio_level="dim"), n_exec=5)
    gen = torch.Generator().manual_seed(0)
    starts = torch.randn(16, policy.cfg.obs_dim, generator=gen)
    obs, groups = starts.repeat_interleave(4, dim=0), torch.arange(16).repeat_interleave(4)
    target = torch.full((5, 7), 0.8)
    history = []
    for it in range(15):
        buf, r = _one_step_rollout(policy, noise, value, obs, it, gen, target, group_ids=groups)
        history.append(r.mean().item())
        data = buf.finish(0.99, 0.95, advantage="group")
        per_group = data.advantages.view(16, 4)
        torch.testing.assert_close(per_group.sum(1), torch.zeros(16), atol=1e-5, rtol=0)  # centred within each start
        ppo.update(data, train_step=it, generator=gen)
    assert sum(history[-3:]) / 3 > sum(history[:3]) / 3 + 0.1, history
