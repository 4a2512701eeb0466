"""The PPO objective against closed-form values: clipping, dual clip, clipped value loss."""

from __future__ import annotations

import math

import pytest
import torch

from savla.rl.ppo import PPOConfig, ppo_loss


def _loss(ratio: list[float], adv: list[float], cfg: PPOConfig, new_v=None, old_v=None, ret=None):
    new_lp = torch.log(torch.tensor(ratio))
    n = len(ratio)
    z = torch.zeros(n)
    return ppo_loss(new_lp, z, torch.tensor(adv), z if new_v is None else torch.tensor(new_v),
                    z if old_v is None else torch.tensor(old_v), z if ret is None else torch.tensor(ret), z, cfg)


def test_clipped_surrogate_closed_form() -> None:
    cfg = PPOConfig(norm_adv=False, vf_coef=0.0)
    # A > 0, r = 1.5 -> clipped at 1.2 ; A < 0, r = 0.5 -> clipped at 0.8 ; A > 0, r = 0.9 -> unclipped
    loss, stats = _loss([1.5, 0.5, 0.9], [1.0, -1.0, 2.0], cfg)
    expected = (-1.0 * 1.2 + 1.0 * 0.8 - 2.0 * 0.9) / 3
    assert loss.item() == pytest.approx(expected, rel=1e-5)
    assert stats["clipfrac"].item() == pytest.approx(2 / 3)
    r = torch.tensor([1.5, 0.5, 0.9])
    assert stats["approx_kl"].item() == pytest.approx(((r - 1) - r.log()).mean().item(), rel=1e-5)


def test_dual_clip_caps_negative_advantage_loss() -> None:
    # A < 0 with a huge ratio: plain PPO loss is -A * r = 10; dual clip caps it at -c * A = 3
    plain, _ = _loss([10.0], [-1.0], PPOConfig(norm_adv=False, vf_coef=0.0))
    dual, _ = _loss([10.0], [-1.0], PPOConfig(norm_adv=False, vf_coef=0.0, dual_clip=3.0))
    assert plain.item() == pytest.approx(10.0)
    assert dual.item() == pytest.approx(3.0)


def test_value_loss_clipping() -> None:
    cfg = PPOConfig(norm_adv=False, vf_coef=1.0, vf_clip=0.2)
    # new value moved 1.0 from old towards the return 2.0: clipped prediction 0.2 gives the larger error
    loss, stats = _loss([1.0], [0.0], cfg, new_v=[1.0], old_v=[0.0], ret=[2.0])
    assert stats["v_loss"].item() == pytest.approx(0.5 * max((1.0 - 2.0) ** 2, (0.2 - 2.0) ** 2))
    unclipped, s2 = _loss([1.0], [0.0], PPOConfig(norm_adv=False, clip_vloss=False), new_v=[1.0], old_v=[0.0], ret=[2.0])
    assert s2["v_loss"].item() == pytest.approx(0.5)


def test_ratio_one_gives_zero_normalised_policy_loss() -> None:
    loss, stats = _loss([1.0, 1.0, 1.0, 1.0], [1.0, -2.0, 3.0, 0.5], PPOConfig(vf_coef=0.0))
    assert abs(loss.item()) < 1e-6 and stats["ratio_max_dev"].item() == 0.0
    assert math.isclose(stats["clipfrac"].item(), 0.0)


def test_factor_level_ratios_clip_each_factor_and_average_per_decision() -> None:
    cfg = PPOConfig(norm_adv=False, vf_coef=0.0)
    # decision 0 (A = 1): factor ratios 1.5 (clipped at 1.2) and 0.9; decision 1 (A = -1): 0.5
    # (clipped at 0.8) and a masked-out factor whose ratio must not count
    ratio = torch.tensor([[1.5, 0.9], [0.5, 7.0]])
    mask = torch.tensor([[True, True], [True, False]])
    z = torch.zeros(2)
    loss, stats = ppo_loss(ratio.log(), torch.zeros(2, 2), torch.tensor([1.0, -1.0]), z, z, z, z, cfg, mask=mask)
    expected = (-(1.2 + 0.9) / 2 + 0.8) / 2
    assert loss.item() == pytest.approx(expected, rel=1e-5)
    assert stats["clipfrac"].item() == pytest.approx(2 / 3)
    assert stats["ratio_max_dev"].item() == pytest.approx(0.5)
    # approx-KL is the decision's: the factors' log-ratios summed (1.5 * 0.9 and 0.5)
    chunk = torch.tensor([1.5 * 0.9, 0.5])
    assert stats["approx_kl"].item() == pytest.approx(((chunk - 1) - chunk.log()).mean().item(), rel=1e-5)


def test_one_factor_per_decision_equals_the_chunk_ratio() -> None:
    cfg = PPOConfig(norm_adv=False, vf_coef=0.0)
    lp = torch.log(torch.tensor([1.5, 0.5, 0.9]))
    adv, z = torch.tensor([1.0, -1.0, 2.0]), torch.zeros(3)
    chunk, _ = ppo_loss(lp, z, adv, z, z, z, z, cfg)
    factored, _ = ppo_loss(lp[:, None], z[:, None], adv, z, z, z, z, cfg)
    assert factored.item() == pytest.approx(chunk.item(), rel=1e-6)


@pytest.mark.parametrize("level", ["chunk", "step", "dim"])
def test_entropy_bonus_is_on_the_scale_of_the_ratio_factor(level: str) -> None:
    """The policy loss is a mean over the decision's ratio factors at ``step``/``dim``: the entropy
    is too, else the bonus weighs K * n_exec * A times more against it than at ``chunk``."""
    from double import DoublePolicy

    from savla.models.noise import ExplorationNoise, NoiseConfig
    from savla.models.value import ValueHead, ValueHeadConfig
    from savla.rl.chain import chain_log_prob, sample_chain
    from savla.rl.ppo import PPOObjective

    torch.manual_seed(0)
    policy = DoublePolicy()
    noise = ExplorationNoise(NoiseConfig(mode="flow_noise"), policy.cfg.dim, policy.cfg.action_dim)
    value = ValueHead(policy.cfg.dim, ValueHeadConfig())
    prefix = policy.encode_prefix(torch.randn(6, policy.cfg.obs_dim))
    s = sample_chain(policy, noise, prefix, batch=6, n_exec=5, train_step=0, stochastic_steps="all",
                     generator=torch.Generator().manual_seed(3))
    chunk_entropy = chain_log_prob(policy, noise, prefix, s.chain, s.stochastic, n_exec=5, train_step=0).entropy  # (6,)
    objective = PPOObjective(policy, noise, value, PPOConfig(ratio_level=level), n_exec=5)
    zeros = torch.zeros(6)
    _, stats = objective(prefix, s.chain, s.stochastic, s.terms, zeros, zeros, zeros, 0)
    K = policy.cfg.num_steps
    factors = {"chunk": 1, "step": K, "dim": K * 5 * policy.cfg.action_dim}[level]  # every step stochastic
    torch.testing.assert_close(stats["entropy"], chunk_entropy.mean() / factors)
