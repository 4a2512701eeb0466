"""The update's size control: the adaptive-KL lr follows the measured KL, the hard KL stop ends an update."""

from __future__ import annotations

import pytest
import torch

from double import DoublePolicy
from savla.models.noise import ExplorationNoise, NoiseConfig
from savla.models.value import ValueHead
from savla.rl.buffer import RolloutBuffer
from savla.rl.chain import sample_chain
from savla.rl.ppo import PPO, PPOConfig, desired_kl_at


def _parts(**ppo_kwargs):  # noqa: ANN003, ANN202
    torch.manual_seed(0)
    policy = DoublePolicy()
    noise = ExplorationNoise(NoiseConfig(mode="scan", std_min=0.04, std_max=0.2), policy.cfg.dim, 7)
    value = ValueHead(policy.cfg.dim, None)
    cfg = PPOConfig(num_minibatches=4, update_epochs=2, ratio_level="dim", **ppo_kwargs)
    return policy, noise, value, PPO(policy, noise, value, cfg, n_exec=5)


def _rollout(policy, noise, value, it: int, gen: torch.Generator):  # noqa: ANN001, ANN202
    obs = torch.randn(64, policy.cfg.obs_dim, generator=gen)
    with torch.no_grad():
        prefix = policy.encode_prefix(obs)
        s = sample_chain(policy, noise, prefix, batch=len(obs), n_exec=5, train_step=it, generator=gen)
        values = value(prefix.pooled)
    r = -((s.actions[:, :5] - 0.8) ** 2).mean(dim=(1, 2))  # (B,)
    buf = RolloutBuffer(len(obs))
    ones = torch.ones(len(obs), dtype=torch.bool)
    buf.add(prefix, s.chain, s.stochastic, s.terms, values, r, ones, ones, torch.zeros(len(obs)))
    return buf.finish(0.99, 0.95)


def _lr_after(lr_policy: float, iterations: int = 3, **kw):  # noqa: ANN003, ANN202
    policy, noise, value, ppo = _parts(lr_policy=lr_policy, lr_schedule="adaptive_kl", **kw)
    gen = torch.Generator().manual_seed(0)
    stats = {}
    for it in range(iterations):
        stats = ppo.update(_rollout(policy, noise, value, it, gen), train_step=it, generator=gen)
    return ppo, stats


def test_adaptive_kl_shrinks_a_step_that_moves_the_chain_too_far() -> None:
    ppo, stats = _lr_after(3e-2, desired_kl=0.01)
    assert ppo.lr_scale < 1.0
    assert stats["train/lr_policy"] == pytest.approx(3e-2 * ppo.lr_scale)
    assert ppo.policy_opt.param_groups[1]["lr"] == pytest.approx(ppo.cfg.lr_noise * ppo.lr_scale)  # the noise head too


def test_adaptive_kl_grows_a_step_that_barely_moves_the_chain() -> None:
    ppo, stats = _lr_after(1e-7, desired_kl=0.5, lr_scale_max=20.0)
    assert ppo.lr_scale == pytest.approx(20.0)  # 16 minibatch steps of x1.5 would pass 20: the bound holds
    assert stats["train/lr_scale"] == pytest.approx(20.0)


def test_constant_schedule_keeps_the_configured_lr() -> None:
    policy, noise, value, ppo = _parts(lr_policy=3e-2)
    gen = torch.Generator().manual_seed(0)
    stats = ppo.update(_rollout(policy, noise, value, 0, gen), train_step=0, generator=gen)
    assert stats["train/lr_policy"] == 3e-2 and ppo.lr_scale == 1.0


def test_lr_scale_survives_a_checkpoint_round_trip() -> None:
    ppo, _ = _lr_after(3e-2, desired_kl=0.01)
    *_, fresh = _parts(lr_policy=3e-2, lr_schedule="adaptive_kl", desired_kl=0.01)
    fresh.load_state_dict(ppo.state_dict())
    assert fresh.lr_scale == ppo.lr_scale != 1.0
    assert [g["lr"] for g in fresh.policy_opt.param_groups] == [g["lr"] for g in ppo.policy_opt.param_groups]


def test_target_kl_stops_the_update_before_the_step_that_would_exceed_it() -> None:
    policy, noise, value, ppo = _parts(lr_policy=3e-2, target_kl=1e-6)
    gen = torch.Generator().manual_seed(0)
    stats = ppo.update(_rollout(policy, noise, value, 0, gen), train_step=0, generator=gen)
    # the first minibatch is on-policy (KL 0) and steps; the second already sees the moved chain and stops
    assert stats["train/early_stop"] == 1.0 and stats["train/minibatches"] == 1.0


def test_bad_schedule_settings_fail_in_one_line() -> None:
    with pytest.raises(ValueError, match="lr_schedule"):
        PPOConfig(lr_schedule="cosine")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="lr_scale_min"):
        PPOConfig(lr_scale_min=2.0)


def test_desired_kl_anneals_linearly_then_holds() -> None:
    cfg = PPOConfig(lr_schedule="adaptive_kl", desired_kl=0.5, desired_kl_end=0.1, desired_kl_iterations=4)
    assert [desired_kl_at(cfg, it) for it in (0, 2, 4, 9)] == pytest.approx([0.5, 0.3, 0.1, 0.1])
    assert desired_kl_at(PPOConfig(desired_kl=0.3), 50) == 0.3  # no end: constant


def test_an_annealed_target_steers_the_lr_by_the_target_of_its_iteration() -> None:
    # the same KL that sits inside the band of a target of 0.5 is far above a target of 0.001:
    # an update at an iteration whose annealed target is 0.001 shrinks the step, a constant 0.5 does not
    kw = dict(lr_policy=3e-3, lr_schedule="adaptive_kl", desired_kl=0.5)
    policy, noise, value, annealed = _parts(**kw, desired_kl_end=0.001, desired_kl_iterations=1)
    *_, constant = _parts(**kw)
    gen_a, gen_c = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    data = _rollout(policy, noise, value, 5, torch.Generator().manual_seed(1))
    stats = annealed.update(data, train_step=5, generator=gen_a)
    assert stats["train/desired_kl"] == pytest.approx(0.001)
    assert annealed.lr_scale < 1.0
    assert constant.update(data, train_step=5, generator=gen_c)["train/desired_kl"] == 0.5


def test_desired_kl_end_without_iterations_is_a_config_error() -> None:
    with pytest.raises(ValueError, match="desired_kl_iterations"):
        PPOConfig(lr_schedule="adaptive_kl", desired_kl_end=0.1)
