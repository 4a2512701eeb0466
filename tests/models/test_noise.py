"""Exploration noise: formulas, bounds, gradients, the SCAN schedule and marginal preservation."""

from __future__ import annotations

import math

import pytest
import torch

from savla.models.noise import ExplorationNoise, NoiseConfig, ScanSchedule, sigma_shape, softplus_beta

H, A, D = 8, 7, 16


def _inputs(B: int = 3, S: int = 4, K: int = 4, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, S, H, A, generator=g)
    v = torch.randn(B, S, H, A, generator=g, requires_grad=True)
    feats = torch.randn(B, S, H, D, generator=g, requires_grad=True)
    t = (1.0 - torch.arange(S) / K).expand(B, S).contiguous()
    return x, v, feats, t


def test_sde_std_matches_formula_and_has_no_gradient() -> None:
    K = 4
    dt = 1 / K
    noise = ExplorationNoise(NoiseConfig(mode="sde", sde_a=0.7), D, A)
    x, v, feats, t = _inputs(K=K)
    mu, std = noise.step(x, v, feats, t, dt, train_step=0)
    tc = t.clamp(max=1 - dt)
    expected = math.sqrt(dt) * 0.7 * torch.sqrt(tc / (1 - tc))  # (B, S)
    torch.testing.assert_close(std, expected[..., None, None].expand_as(std))
    assert not std.requires_grad
    assert torch.isfinite(std).all() and torch.isfinite(mu).all()  # t = 1 is handled
    # mean: x - dt * [v + sigma^2 / (2t) * (x + (1 - t) v)]
    sigma2 = (0.7 * torch.sqrt(tc / (1 - tc))) ** 2
    tt, s2 = t[..., None, None], sigma2[..., None, None]
    torch.testing.assert_close(mu, x - dt * (v + s2 / (2 * tt) * (x + (1 - tt) * v)))


def test_ode_is_plain_euler_with_zero_std() -> None:
    noise = ExplorationNoise(NoiseConfig(mode="ode"), D, A)
    x, v, feats, t = _inputs()
    mu, std = noise.step(x, v, feats, t, 0.25, 0)
    torch.testing.assert_close(mu, x - 0.25 * v)
    assert (std == 0).all()


def test_flow_noise_std_in_range_and_gets_gradient() -> None:
    cfg = NoiseConfig(mode="flow_noise", std_min=0.08, std_max=0.16)
    noise = ExplorationNoise(cfg, D, A)
    torch.nn.init.normal_(noise.head.net[-1].weight, std=5.0)  # push tanh into saturation
    x, v, feats, t = _inputs()
    _, std = noise.step(x, v, 10 * feats, t, 0.25, 0)
    assert std.min() >= 0.08 - 1e-6 and std.max() <= 0.16 + 1e-6
    assert std.max() - std.min() > 0.04  # it actually varies
    std.sum().backward()
    grads = [p.grad for p in noise.head.parameters()]
    assert all(g is not None for g in grads) and sum(g.abs().sum() for g in grads) > 0


@pytest.mark.parametrize("k", [0, 40, 80, 200])
def test_scan_floor_follows_schedule_and_bounds_std(k: int) -> None:
    K_train = 80
    sched = ScanSchedule(alpha0=0.2, alpha1=0.0, steps=K_train)
    expected_alpha = {0: 0.2, 40: 0.1, 80: 0.0, 200: 0.0}[k]
    assert sched.alpha(k) == pytest.approx(expected_alpha)
    dt = 0.25
    t = torch.tensor([1.0, 0.75, 0.5, 0.25])
    floor = sched.floor(t, dt, k)
    torch.testing.assert_close(floor, math.sqrt(dt) * expected_alpha * sigma_shape(t, dt))

    noise = ExplorationNoise(NoiseConfig(mode="scan", scan_alpha0=0.2, scan_alpha1=0.0, scan_steps=K_train), D, A)
    torch.nn.init.normal_(noise.head.net[-1].weight, std=3.0)
    x, v, feats, tt = _inputs()
    _, std = noise.step(x, v, feats, tt, dt, k)
    fl = noise.floor_value(tt, dt, k)[..., None, None]
    assert (std >= fl).all()
    assert (std > 0).all()
    std.sum().backward()
    assert noise.head.net[0].weight.grad.abs().sum() > 0


def test_scan_floor_dominates_when_large() -> None:
    """With alpha0 big the floor exceeds the head's range, and std tracks the floor from above."""
    noise = ExplorationNoise(NoiseConfig(mode="scan", scan_alpha0=2.0, scan_alpha1=2.0), D, A)
    x, v, feats, t = _inputs()
    _, std = noise.step(x, v, feats, t, 0.25, 0)
    fl = noise.floor_value(t, 0.25, 0)[..., None, None].expand_as(std)
    assert (std >= fl).all() and (std - fl).max() < 0.05


def _toy_velocity(x: torch.Tensor, t: torch.Tensor, m: float, s: float) -> torch.Tensor:
    """Exact E[noise - x0 | x_t] for x0 ~ N(m, s^2), x_t = t noise + (1 - t) x0."""
    mean_t = (1 - t) * m
    var_t = t**2 + (1 - t) ** 2 * s**2
    return -m + (t - (1 - t) * s**2) * (x - mean_t) / var_t


def test_sde_mean_correction_keeps_the_marginal() -> None:
    m, s, K, n = 1.5, 0.4, 100, 40000
    dt = 1 / K
    g = torch.Generator().manual_seed(0)
    results = {}
    for mode in ("ode", "sde"):
        noise = ExplorationNoise(NoiseConfig(mode=mode, sde_a=0.8), 1, 1)
        x = torch.randn(n, 1, 1, 1, generator=g)  # (B, S=1, H=1, A=1)
        for k in range(K):
            t = torch.full((n, 1), 1 - k / K)
            v = _toy_velocity(x, t[..., None, None], m, s)
            mu, std = noise.step(x, v, torch.zeros(n, 1, 1, 1), t, dt, 0)
            x = mu + std * torch.randn(x.shape, generator=g)
        results[mode] = (x.mean().item(), x.std().item())
    for mode, (mean, std) in results.items():
        assert mean == pytest.approx(m, abs=0.03), mode
        assert std == pytest.approx(s, abs=0.03), mode
    # and without the correction the marginal is visibly wrong (the test can fail)
    x = torch.randn(n, generator=g)
    for k in range(K):
        t = torch.tensor(1 - k / K)
        tc = t.clamp(max=1 - dt)
        x = x - dt * _toy_velocity(x, t, m, s) + math.sqrt(dt) * 0.8 * torch.sqrt(tc / (1 - tc)) * torch.randn(n, generator=g)
    assert abs(x.std().item() - s) > 0.1


def test_config_validation() -> None:
    with pytest.raises(ValueError):
        NoiseConfig(mode="bogus")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        NoiseConfig(std_min=0.2, std_max=0.1)


def test_scan_std_follows_its_learned_part_above_the_floor() -> None:
    """With the default sharpness the softplus adds at most log(2)/beta < 0.01 to max(floor,
    learned), and the std moves one-for-one with the learned part where that lies above the floor:
    the policy can shrink its own noise down to the floor (at beta = 10 it added up to 0.07)."""
    cfg = NoiseConfig(mode="scan", scan_alpha0=0.2, scan_alpha1=0.0, scan_steps=80, std_min=0.02, std_max=0.3)
    noise = ExplorationNoise(cfg, D, A)
    torch.nn.init.normal_(noise.head.net[-1].weight, std=3.0)
    x, v, feats, t = _inputs()
    dt = 0.25
    _, std = noise.step(x, v, feats, t, dt, train_step=0)
    learned = noise.head(feats).detach().requires_grad_(True)
    floor = noise.floor_value(t, dt, 0)[..., None, None].expand_as(std)
    again = floor + softplus_beta(learned - floor, cfg.scan_beta)  # the same std as a function of the learned part
    torch.testing.assert_close(again, std)
    top = torch.maximum(floor, learned)
    assert (std >= top - 1e-6).all()
    assert (std - top).max() <= math.log(2) / cfg.scan_beta + 1e-6 < 0.01
    above = learned > floor + 0.05
    assert above.sum() > 10
    (grad,) = torch.autograd.grad(again[above].sum(), learned)
    assert grad[above].min() > 0.99  # d std / d learned ~ 1 where the learned part rules
