"""The denoising chain as a stochastic policy: sample it at rollout, re-score it at update.

A chunk is produced by K Euler steps x_1 (noise) -> x_{1-dt} -> ... -> x_0; with exploration
noise every step is ``x_{t-dt} ~ N(mu_theta(x_t, t, obs), std^2)``. The chunk's log-probability is
the sum of the per-step Gaussian log-probs of the stochastic steps, over the executed part of the
chunk (its first ``n_exec`` actions). The rollout stores the whole chain (all x_k) and which steps
were stochastic; the update re-evaluates all K steps in ONE ``expert_velocity`` call (S = K chunk
queries per observation), so re-scoring costs one expert pass, not K.

``stochastic_steps``: ``all`` (joint log-prob of every step), ``one`` (a random step per chunk
is stochastic, the rest follow the ODE exactly; the chosen step is stored in the mask) or ``last``
(only the final step x_dt -> x_0 is stochastic). With ``last`` and the plain-Euler means of
``flow_noise`` / ``scan``, the executed action is Gaussian around exactly the action the
deterministic (ODE) policy takes from the same x_1, so what PPO improves (the noisy policy's mean)
is what a deterministic evaluation plays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import torch

from savla.models.noise import ExplorationNoise
from savla.utils.device import randint_on, randn_on

StochasticSteps = Literal["all", "one", "last"]


class ChainPolicy(Protocol):
    """What the chain needs of a flow-matching policy (``savla.models.policy.FlowMatchingPolicy``)."""

    cfg: Any  # .horizon, .action_dim, .num_steps

    def prefix_kv(self, prefix: Any) -> Any: ...

    def expert_velocity(self, prefix: Any, x_t: torch.Tensor, t: torch.Tensor, kv: Any = None) -> tuple[torch.Tensor, torch.Tensor]: ...


@dataclass
class ChainSample:
    """One sampled chain per observation."""

    chain: torch.Tensor  # (B, K+1, H, A): x at t = 1, 1 - dt, ..., 0 (normalised action space)
    stochastic: torch.Tensor  # (B, K) bool: which steps drew noise
    terms: torch.Tensor  # (B, K, n_exec, A) per-dimension log-densities of the executed actions (0 where deterministic)
    std: torch.Tensor  # (B, K, H, A) the std of every step (0 where deterministic)

    @property
    def actions(self) -> torch.Tensor:
        return self.chain[:, -1]  # (B, H, A) x_0

    @property
    def log_prob(self) -> torch.Tensor:
        return self.terms.sum(dim=(1, 2, 3))  # (B,) the chunk log-prob


@dataclass
class ChainEval:
    """Re-scored chain: differentiable w.r.t. the expert and the noise head."""

    terms: torch.Tensor  # (B, K, n_exec, A) per-dimension log-densities (0 on deterministic steps)
    entropy: torch.Tensor  # (B,) Gaussian entropy of the stochastic steps' executed part
    std: torch.Tensor  # (B, K, H, A)
    mean: torch.Tensor  # (B, K, H, A) each evaluated step's Gaussian mean (0 on steps not evaluated)

    @property
    def log_prob(self) -> torch.Tensor:
        return self.terms.sum(dim=(1, 2, 3))  # (B,)


def time_grid(num_steps: int, device: torch.device | str | None = None) -> torch.Tensor:
    """t_k = 1 - k / K for k = 0..K-1: the time of the input of step k."""
    return 1.0 - torch.arange(num_steps, dtype=torch.float32, device=device) / num_steps  # (K,)


def stochastic_mask(
    batch: int, num_steps: int, mode: StochasticSteps, generator: torch.Generator | None, device: torch.device | str | None = None
) -> torch.Tensor:
    """(B, K) bool on ``device``: all True, exactly one True per row at a uniformly drawn step
    (drawn on the generator's device, see :func:`savla.utils.device.randn_on`), or the last step."""
    device = device if device is not None else torch.device("cpu")
    if mode == "all":
        return torch.ones(batch, num_steps, dtype=torch.bool, device=device)
    if mode == "last":
        mask = torch.zeros(batch, num_steps, dtype=torch.bool, device=device)
        mask[:, -1] = True
        return mask
    k = randint_on(num_steps, (batch,), device, generator)  # (B,)
    return torch.nn.functional.one_hot(k, num_steps).bool()  # (B, K)


def step_gaussians(
    noise: ExplorationNoise,
    x_t: torch.Tensor,  # (B, S, H, A)
    v: torch.Tensor,  # (B, S, H, A)
    feats: torch.Tensor,  # (B, S, H, D)
    t: torch.Tensor,  # (B, S)
    dt: float,
    train_step: int,
    stochastic: torch.Tensor,  # (B, S) bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """(mu, std) per step; deterministic steps take the plain ODE mean and std 0."""
    mu, std = noise.step(x_t, v, feats, t, dt, train_step)  # (B, S, H, A) each
    keep = stochastic[..., None, None]  # (B, S, 1, 1)
    mu = torch.where(keep, mu, x_t - dt * v)
    std = torch.where(keep, std, torch.zeros_like(std))
    return mu, std


def gaussian_log_prob_terms(
    x_next: torch.Tensor,  # (B, S, H, A)
    mu: torch.Tensor,  # (B, S, H, A)
    std: torch.Tensor,  # (B, S, H, A)
    stochastic: torch.Tensor,  # (B, S) bool
    n_exec: int,
) -> torch.Tensor:
    """Per-dimension N(mu, std^2) log-densities of the first n_exec actions, 0 on deterministic
    steps: (B, S, n_exec, A). PPO can form its ratio from their sum (the chain) or per dimension."""
    safe_std = torch.where(stochastic[..., None, None], std, torch.ones_like(std))
    z = (x_next - mu) / safe_std
    lp = -0.5 * z**2 - torch.log(safe_std) - 0.5 * math.log(2 * math.pi)  # (B, S, H, A)
    return lp[:, :, :n_exec] * stochastic[..., None, None].float()


def gaussian_entropy(std: torch.Tensor, stochastic: torch.Tensor, n_exec: int) -> torch.Tensor:
    """Entropy of the stochastic steps' Gaussians over the executed actions: (B,)."""
    safe_std = torch.where(stochastic[..., None, None], std, torch.ones_like(std))
    ent = (0.5 + 0.5 * math.log(2 * math.pi) + torch.log(safe_std))[:, :, :n_exec].sum(dim=(2, 3))  # (B, S)
    return (ent * stochastic.float()).sum(dim=1)


@torch.no_grad()
def sample_chain(
    policy: ChainPolicy,
    noise: ExplorationNoise,
    prefix: Any,
    *,
    batch: int,
    n_exec: int,
    train_step: int,
    stochastic_steps: StochasticSteps = "all",
    generator: torch.Generator | None = None,
) -> ChainSample:
    """Run the K steps one at a time (each needs the previous x), recording the whole chain.

    The chain lives on the prefix's device; its noise comes from ``generator`` on the generator's
    device (so a seeded CPU generator gives the same chain noise whatever device the model is on).
    """
    cfg = policy.cfg
    K, H, A = cfg.num_steps, cfg.horizon, cfg.action_dim
    dt = 1.0 / K
    device = prefix.pooled.device
    grid = time_grid(K, device)  # (K,)
    mask = stochastic_mask(batch, K, stochastic_steps, generator, device)  # (B, K)
    if noise.cfg.mode == "ode":
        mask = torch.zeros_like(mask)
    kv = policy.prefix_kv(prefix)  # prefix keys/values once for all K steps
    x = randn_on((batch, H, A), device, generator)  # (B, H, A) x_1
    chain, mus, stds = [x], [], []
    for k in range(K):
        t = grid[k].expand(batch, 1)  # (B, 1)
        v, feats = policy.expert_velocity(prefix, x[:, None], t, kv=kv)  # (B, 1, H, A), (B, 1, H, D)
        mu, std = step_gaussians(noise, x[:, None], v, feats, t, dt, train_step, mask[:, k : k + 1])
        eps = randn_on((batch, 1, H, A), device, generator)  # (B, 1, H, A)
        x = (mu + std * eps)[:, 0]  # (B, H, A); equals mu exactly where deterministic
        chain.append(x)
        mus.append(mu[:, 0])
        stds.append(std[:, 0])
    x_all, mu_all, std_all = torch.stack(chain, 1), torch.stack(mus, 1), torch.stack(stds, 1)  # (B, K+1|K, H, A)
    terms = gaussian_log_prob_terms(x_all[:, 1:], mu_all, std_all, mask, n_exec)  # all steps in one pass
    return ChainSample(chain=x_all, stochastic=mask, terms=terms, std=std_all)


def chain_log_prob(
    policy: ChainPolicy,
    noise: ExplorationNoise,
    prefix: Any,
    chain: torch.Tensor,  # (B, K+1, H, A)
    stochastic: torch.Tensor,  # (B, K) bool
    *,
    n_exec: int,
    train_step: int,
) -> ChainEval:
    """Re-score stored chains with the current parameters in one expert call.

    Deterministic steps carry no log-density, so only stochastic ones are re-evaluated: all K
    queries per observation when several steps drew noise, else the one stochastic step of each
    row (``one`` / ``last``: a K-times smaller expert pass). Outputs keep the (B, K, ...) layout,
    zeros on the steps that were not evaluated.
    """
    B, K1 = chain.shape[:2]
    K = K1 - 1
    dt = 1.0 / K
    if stochastic.device.type != "meta" and bool((stochastic.sum(1) == 1).all()):  # meta tensors hold no values to branch on
        return _rescore_single_step(policy, noise, prefix, chain, stochastic, n_exec=n_exec, train_step=train_step)
    x_t = chain[:, :-1]  # (B, K, H, A)
    t = time_grid(K, chain.device).expand(B, K)  # (B, K)
    v, feats = policy.expert_velocity(prefix, x_t, t)  # (B, K, H, A), (B, K, H, D)
    mu, std = step_gaussians(noise, x_t, v, feats, t, dt, train_step, stochastic)
    terms = gaussian_log_prob_terms(chain[:, 1:], mu, std, stochastic, n_exec)
    return ChainEval(terms=terms, entropy=gaussian_entropy(std, stochastic, n_exec), std=std, mean=mu)


def _rescore_single_step(
    policy: ChainPolicy,
    noise: ExplorationNoise,
    prefix: Any,
    chain: torch.Tensor,  # (B, K+1, H, A)
    stochastic: torch.Tensor,  # (B, K) bool, exactly one True per row
    *,
    n_exec: int,
    train_step: int,
) -> ChainEval:
    """Re-score chains with one stochastic step per row: one expert query per observation."""
    B, K1, H, A = chain.shape
    K = K1 - 1
    k = stochastic.float().argmax(dim=1)  # (B,) the stochastic step of each row
    rows = torch.arange(B, device=chain.device)
    x_t = chain[rows, k][:, None]  # (B, 1, H, A)
    x_next = chain[rows, k + 1][:, None]  # (B, 1, H, A)
    t = time_grid(K, device=chain.device)[k][:, None]  # (B, 1)
    v, feats = policy.expert_velocity(prefix, x_t, t)  # (B, 1, H, A), (B, 1, H, D)
    one = torch.ones(B, 1, dtype=torch.bool, device=chain.device)
    mu, std1 = step_gaussians(noise, x_t, v, feats, t, 1.0 / K, train_step, one)
    terms1 = gaussian_log_prob_terms(x_next, mu, std1, one, n_exec)  # (B, 1, n_exec, A)
    place = stochastic[:, :, None, None].to(terms1.dtype)  # (B, K, 1, 1) one-hot over steps
    return ChainEval(terms=terms1 * place, entropy=gaussian_entropy(std1, one, n_exec), std=std1 * place, mean=mu * place)
