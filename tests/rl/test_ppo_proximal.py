"""``ppo.proximal``: under a policy lag the ratio and approx-KL are taken against the learner's weights
at the update's start, and each factor's surrogate is weighted by pi_update_start / pi_behaviour.

Without a lag the two anchors take the same step; with one the behaviour anchor's first minibatch
already shows the previous update's KL, the proximal one shows none and logs it as ``train/lag_kl``.
"""

from __future__ import annotations

import pytest
import torch

from double import DoublePolicy
from savla.models.noise import ExplorationNoise, NoiseConfig
from savla.models.value import ValueHead
from savla.rl.buffer import RolloutBuffer
from savla.rl.chain import sample_chain
from savla.rl.ppo import PPO, PPOConfig, ppo_loss


def _parts(proximal: str, lagged: bool = False, **kw):  # noqa: ANN003, ANN202
    torch.manual_seed(0)
    policy = DoublePolicy()
    noise = ExplorationNoise(NoiseConfig(mode="scan", std_min=0.04, std_max=0.2), policy.cfg.dim, 7)
    value = ValueHead(policy.cfg.dim, None)
    cfg = PPOConfig(**{"num_minibatches": 4, "update_epochs": 2, "ratio_level": "dim", "lr_policy": 3e-3, "proximal": proximal, **kw})
    return policy, noise, value, PPO(policy, noise, value, cfg, n_exec=5, lagged=lagged)


def _rollout(policy, noise, value, gen: torch.Generator):  # noqa: ANN001, ANN202
    obs = torch.randn(64, policy.cfg.obs_dim, generator=gen)
    with torch.no_grad():
        prefix = policy.encode_prefix(obs)
        s = sample_chain(policy, noise, prefix, batch=len(obs), n_exec=5, train_step=0, generator=gen)
        values = value(prefix.pooled)
    r = -((s.actions[:, :5] - 0.8) ** 2).mean(dim=(1, 2))
    buf = RolloutBuffer(len(obs))
    ones = torch.ones(len(obs), dtype=torch.bool)
    buf.add(prefix, s.chain, s.stochastic, s.terms, values, r, ones, ones, torch.zeros(len(obs)))
    return buf.finish(0.99, 0.95)


def _lag(policy: DoublePolicy, scale: float = 0.05) -> None:
    """Move the learner's trained weights as a previous update would have."""
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in policy.parameters():
            if p.requires_grad:
                p.add_(scale * torch.randn(p.shape, generator=gen))


def test_auto_re_scores_only_lagged_buffers() -> None:
    assert not _parts("auto")[3].use_proximal
    assert _parts("auto", lagged=True)[3].use_proximal
    assert _parts("update_start")[3].use_proximal
    assert not _parts("behaviour", lagged=True)[3].use_proximal


def test_without_a_lag_both_anchors_take_the_same_step() -> None:
    after = {}
    for mode in ("behaviour", "update_start"):
        policy, noise, value, ppo = _parts(mode)
        gen = torch.Generator().manual_seed(0)
        stats = ppo.update(_rollout(policy, noise, value, gen), train_step=0, generator=gen)
        after[mode] = ([p.detach().clone() for p in policy.parameters()], stats)
    (p_b, s_b), (p_u, s_u) = after["behaviour"], after["update_start"]
    assert s_b["train/minibatches"] == s_u["train/minibatches"] == 8
    assert any(not torch.equal(a, b) for a, b in zip(p_b, _parts("behaviour")[0].parameters()))  # it did move
    for a, b in zip(p_b, p_u):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
    assert s_u["train/lag_kl"] == pytest.approx(0.0, abs=1e-6)  # the stored log-probs are the learner's own
    assert s_u["train/behaviour_weight_mean"] == pytest.approx(1.0, abs=1e-5)
    assert "train/lag_kl" not in s_b


def test_with_a_lag_the_proximal_kl_is_the_updates_own_step() -> None:
    first = {}
    for mode in ("behaviour", "update_start"):
        policy, noise, value, ppo = _parts(mode, lr_policy=1e-9, lr_noise=1e-9)  # a step too small to move the chain
        gen = torch.Generator().manual_seed(0)
        data = _rollout(policy, noise, value, gen)
        _lag(policy)  # the buffer was played by the weights of before the previous update
        first[mode] = ppo.update(data, train_step=0, generator=gen)
    lagged, proximal = first["behaviour"], first["update_start"]
    assert lagged["train/approx_kl"] > 1e-3  # the behaviour anchor reads the previous update's KL as this one's
    assert lagged["train/first_ratio_max_dev"] > 1e-2
    assert proximal["train/approx_kl"] < 1e-6 and proximal["train/first_ratio_max_dev"] < 1e-4
    assert proximal["train/lag_kl"] == pytest.approx(lagged["train/approx_kl"], rel=0.05)  # the lag, now logged apart
    assert proximal["train/behaviour_weight_mean"] != pytest.approx(1.0, abs=1e-3)


def test_importance_weights_scale_each_factor_and_are_truncated() -> None:
    cfg = PPOConfig(norm_adv=False, vf_coef=0.0)
    z = torch.zeros(2)
    new_lp = torch.log(torch.tensor([1.1, 0.9]))
    adv = torch.tensor([1.0, -1.0])
    plain, _ = ppo_loss(new_lp, z, adv, z, z, z, z, cfg)
    weighted, _ = ppo_loss(new_lp, z, adv, z, z, z, z, cfg, weights=torch.tensor([2.0, 0.5]))
    assert plain.item() == pytest.approx((-1.1 + 0.9) / 2, rel=1e-5)
    assert weighted.item() == pytest.approx((-1.1 * 2.0 + 0.9 * 0.5) / 2, rel=1e-5)

    means = {}
    for cap in (1.0, 100.0):
        policy, noise, value, ppo = _parts("update_start", behaviour_weight_max=cap, lr_policy=1e-9, lr_noise=1e-9)
        gen = torch.Generator().manual_seed(0)
        data = _rollout(policy, noise, value, gen)
        _lag(policy, 0.5)
        means[cap] = ppo.update(data, train_step=0, generator=gen)["train/behaviour_weight_mean"]
    assert means[1.0] <= 1.0 and means[1.0] < means[100.0]  # the cap cuts the weights above it


def test_bad_proximal_settings_fail_in_one_line() -> None:
    with pytest.raises(ValueError, match="ppo.proximal"):
        PPOConfig(proximal="old")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="behaviour_weight_max"):
        PPOConfig(behaviour_weight_max=0.5)
