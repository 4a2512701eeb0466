"""A non-finite loss or gradient skips that minibatch's update (counted), and leaves the weights alone."""

from __future__ import annotations

import pytest
import torch

from double import DoublePolicy
from savla.models.noise import ExplorationNoise, NoiseConfig
from savla.models.value import ValueHead
from savla.rl import ppo as ppo_mod
from savla.rl.ppo import PPO, PPOConfig
from test_ppo_learns import _one_step_rollout


def _setup(**ppo_kwargs):  # noqa: ANN003, ANN202
    torch.manual_seed(0)
    policy = DoublePolicy()
    noise = ExplorationNoise(NoiseConfig(mode="flow_noise"), policy.cfg.dim, 7)
    value = ValueHead(policy.cfg.dim, None)
    ppo = PPO(policy, noise, value, PPOConfig(lr_policy=1e-3, num_minibatches=2, update_epochs=2, **ppo_kwargs), n_exec=5)
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(32, policy.cfg.obs_dim, generator=gen)
    buf, _ = _one_step_rollout(policy, noise, value, obs, 0, gen, 0.5)
    return ppo, buf.finish(0.99, 0.95), gen


def _weights(ppo: PPO) -> list[torch.Tensor]:
    return [p.detach().clone() for m in (ppo.policy, ppo.noise, ppo.value) for p in m.parameters() if p.requires_grad]


def test_nan_advantages_skip_every_update_and_change_nothing(caplog: pytest.LogCaptureFixture) -> None:
    ppo, data, gen = _setup()
    data.advantages[:] = float("nan")  # e.g. a NaN reward spread by GAE over the whole rollout
    before = _weights(ppo)
    stats = ppo.update(data, train_step=0, generator=gen)
    assert stats["train/nonfinite_skipped"] == 4 and stats["train/minibatches"] == 0
    assert all(torch.equal(a, b) for a, b in zip(before, _weights(ppo)))
    assert not ppo.policy_opt.state and not ppo.value_opt.state  # Adam never saw a NaN gradient
    assert "skipped 4 of 4 minibatch updates" in caplog.text


def test_one_nan_loss_skips_only_its_minibatch(monkeypatch: pytest.MonkeyPatch) -> None:
    ppo, data, gen = _setup()
    calls = {"n": 0}
    real = ppo_mod.ppo_loss

    def nan_once(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        loss, stats = real(*args, **kwargs)
        calls["n"] += 1
        return (loss * float("nan") if calls["n"] == 2 else loss), stats

    monkeypatch.setattr(ppo_mod, "ppo_loss", nan_once)
    before = _weights(ppo)
    stats = ppo.update(data, train_step=0, generator=gen)
    assert stats["train/nonfinite_skipped"] == 1 and stats["train/minibatches"] == 3
    after = _weights(ppo)
    assert all(torch.isfinite(w).all() for w in after) and any(not torch.equal(a, b) for a, b in zip(before, after))
    assert all(v == v for k, v in stats.items() if k != "train/explained_variance")  # monitors are not NaN


def test_an_infinite_gradient_with_a_finite_loss_is_skipped_too() -> None:
    ppo, data, gen = _setup()
    calls = {"n": 0}

    def inf_on_first(grad: torch.Tensor) -> torch.Tensor:
        calls["n"] += 1
        return grad * float("inf") if calls["n"] == 1 else grad

    next(ppo.value.parameters()).register_hook(inf_on_first)
    stats = ppo.update(data, train_step=0, generator=gen)
    assert stats["train/nonfinite_skipped"] == 1 and stats["train/minibatches"] == 3
    assert all(torch.isfinite(w).all() for w in _weights(ppo))
