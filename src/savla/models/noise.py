"""Exploration noise for the denoising chain: one Euler step from t to t - dt becomes a Gaussian.

Flow convention (shared with the policy): ``x_t = t * noise + (1 - t) * x0`` and the network
predicts ``v = noise - x0``, so the ODE step is ``x_{t-dt} = x_t - dt * v``. Each mode turns that
step into ``x_{t-dt} ~ N(mu, std^2)``:

``ode``         std = 0, mu = x_t - dt * v (evaluation).
``sde``         policy-independent std = sqrt(dt) * sigma(t), sigma(t) = a * sqrt(t / (1 - t)), and
                the mean corrected so the SDE keeps the ODE's marginals. The score of the rectified
                flow is ``-(x_t + (1 - t) v) / t`` (from x_t = t*noise + (1-t)*x0 and v = noise - x0,
                noise = x_t + (1 - t) v), and the reverse-time SDE with diffusion sigma has drift
                ``-v + sigma^2 / 2 * score``, giving
                ``mu = x_t - dt * [v + sigma^2 / (2 t) * (x_t + (1 - t) v)]``.
``flow_noise``  a learned head on the expert's features gives a bounded std (tanh-rescaled
                log-variance in [std_min^2, std_max^2]); mu is the plain Euler step.
``scan``        std = floor + softplus_beta(learned - floor), with the floor a decaying SDE-shaped
                schedule (:class:`ScanSchedule`) so exploration never collapses below it early on.

sigma(t) diverges at t = 1; the first step uses sigma at ``min(t, 1 - dt)`` (the second grid
point), which keeps the step finite and the marginal correction exact for any sigma(t).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

NoiseMode = Literal["ode", "sde", "flow_noise", "scan"]


@dataclass
class NoiseConfig:
    """Which exploration noise the chain uses, and its constants."""

    mode: NoiseMode = "sde"
    """ode (deterministic) | sde (fixed, marginal-preserving) | flow_noise (learned) | scan (learned above a floor)."""
    sde_a: float = 0.5
    """Scale ``a`` of sigma(t) = a * sqrt(t / (1 - t)) for ``sde``."""
    std_min: float = 0.08
    """Smallest std the learned head can output (flow_noise, and scan's learned part)."""
    std_max: float = 0.16
    """Largest std the learned head can output."""
    head_hidden: int = 64
    """Hidden width of the learned noise head's MLP."""
    scan_alpha0: float = 0.2
    """SCAN floor scale at training step 0."""
    scan_alpha1: float = 0.0
    """SCAN floor scale at and after ``scan_steps``."""
    scan_steps: int = 80
    """Training steps ``K`` over which the SCAN floor scale moves from alpha0 to alpha1."""
    scan_beta: float = 100.0
    """Sharpness of the softplus that keeps SCAN's std above the floor. The softplus adds up to
    log(2) / beta on top of max(floor, learned): at beta = 10 that is 0.07, as large as the learned
    std itself, and the head could barely move its own noise; at 100 it is 0.007, so the std follows
    the learned part wherever that lies above the floor."""

    def __post_init__(self) -> None:
        if self.mode not in ("ode", "sde", "flow_noise", "scan"):
            raise ValueError(f"noise mode must be ode|sde|flow_noise|scan, got {self.mode!r}")
        if self.sde_a < 0:
            raise ValueError("sde_a must be >= 0")
        if not 0 < self.std_min < self.std_max:
            raise ValueError("need 0 < std_min < std_max")
        if self.head_hidden <= 0:
            raise ValueError("head_hidden must be positive")
        if self.scan_alpha0 < 0 or self.scan_alpha1 < 0:
            raise ValueError("scan alphas must be >= 0")
        if self.scan_steps <= 0:
            raise ValueError("scan_steps must be positive")
        if self.scan_beta <= 0:
            raise ValueError("scan_beta must be positive")

    @property
    def learned(self) -> bool:
        """True when the std depends on policy parameters (its log-prob gradient trains a head)."""
        return self.mode in ("flow_noise", "scan")


def sigma_shape(t: torch.Tensor, dt: float) -> torch.Tensor:
    """sqrt(t / (1 - t)) with t clamped to <= 1 - dt, so the first step (t = 1) stays finite."""
    tc = t.clamp(max=1.0 - dt)
    return torch.sqrt(tc / (1.0 - tc))


def softplus_beta(z: torch.Tensor, beta: float) -> torch.Tensor:
    """log(1 + exp(beta z)) / beta: a smooth max(z, 0) whose corner sharpens with beta."""
    return F.softplus(z, beta=beta, threshold=20.0)


@dataclass(frozen=True)
class ScanSchedule:
    """SCAN's exploration floor: floor(t, k) = sqrt(dt) * alpha(k) * sqrt(t / (1 - t)).

    alpha(k) = alpha0 + (alpha1 - alpha0) * min(k, K) / K, with k the global training step: the
    floor is wide early (forced exploration) and decays to alpha1 over K steps.
    """

    alpha0: float = 0.2
    alpha1: float = 0.0
    steps: int = 80

    def alpha(self, k: int) -> float:
        frac = min(max(int(k), 0), self.steps) / self.steps
        return self.alpha0 + (self.alpha1 - self.alpha0) * frac

    def floor(self, t: torch.Tensor, dt: float, k: int) -> torch.Tensor:
        return math.sqrt(dt) * self.alpha(k) * sigma_shape(t, dt)


class NoiseHead(nn.Module):
    """Maps the action expert's per-action features to a bounded std per action dimension."""

    def __init__(self, feat_dim: int, action_dim: int, cfg: NoiseConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.net = nn.Sequential(nn.Linear(feat_dim, cfg.head_hidden), nn.SiLU(), nn.Linear(cfg.head_hidden, action_dim))
        # Start in the middle of the range: tanh(0) = 0 -> geometric mean of std_min and std_max.
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        raw = self.net(feats)  # (..., A)
        lo, hi = 2 * math.log(self.cfg.std_min), 2 * math.log(self.cfg.std_max)
        log_var = lo + 0.5 * (torch.tanh(raw) + 1.0) * (hi - lo)  # in [lo, hi]
        return torch.exp(0.5 * log_var)  # (..., A) in [std_min, std_max]


class ExplorationNoise(nn.Module):
    """Gaussian parameters of one denoising step under the configured mode.

    Holds the learned head (flow_noise, scan) so that its parameters are trained and checkpointed
    beside the policy; ``ode`` and ``sde`` hold none.
    """

    def __init__(self, cfg: NoiseConfig, feat_dim: int, action_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.head = NoiseHead(feat_dim, action_dim, cfg) if cfg.learned else None
        self.schedule = ScanSchedule(cfg.scan_alpha0, cfg.scan_alpha1, cfg.scan_steps)

    def step(
        self,
        x_t: torch.Tensor,  # (..., H, A)
        v: torch.Tensor,  # (..., H, A)
        feats: torch.Tensor,  # (..., H, D)
        t: torch.Tensor,  # (...,) time of x_t, broadcast over (H, A)
        dt: float,
        train_step: int,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(mu, std) of x_{t-dt}, both shaped like ``x_t``; std is 0 for ``ode``."""
        tt = t[..., None, None]  # (..., 1, 1)
        mode = self.cfg.mode
        if mode == "sde":
            sigma = (self.cfg.sde_a * sigma_shape(tt, dt)).detach()  # (..., 1, 1); no gradient to theta
            score_term = (x_t + (1.0 - tt) * v) / tt.clamp(min=1e-6)  # = -score
            mu = x_t - dt * (v + 0.5 * sigma**2 * score_term)
            std = (math.sqrt(dt) * sigma).expand_as(x_t)
            return mu, std
        mu = x_t - dt * v
        if mode == "ode":
            return mu, torch.zeros_like(x_t)
        assert self.head is not None
        learned = self.head(feats)  # (..., H, A)
        if mode == "flow_noise":
            return mu, learned
        floor = self.schedule.floor(tt, dt, train_step).expand_as(x_t)  # (..., H, A)
        return mu, floor + softplus_beta(learned - floor, self.cfg.scan_beta)

    def floor_value(self, t: torch.Tensor, dt: float, train_step: int) -> torch.Tensor:
        """The SCAN floor at times ``t`` (for logging)."""
        return self.schedule.floor(t, dt, train_step)
