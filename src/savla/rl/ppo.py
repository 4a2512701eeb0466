"""PPO over the denoising chain: its hyper-parameters, the loss and the minibatch update.

One iteration (rollout -> advantages -> update -> log -> checkpoint) reads top to bottom in
:mod:`savla.rl.trainer`; this module owns the update step. The "action" of one PPO decision is a
whole chain (x_1 ... x_0) whose first ``n_exec`` actions the env executes; its log-prob comes from
:mod:`savla.rl.chain`, the advantages from :mod:`savla.rl.advantages` (chunk-level GAE). Only the
action expert, the noise head and the value head train; the frozen prefix is cached in the buffer,
so an update never re-runs the encoders.

Loss (per minibatch), with r = exp(log pi_new(chain) - log pi_old(chain)):
    pg   = max(-A r, -A clip(r, 1 - eps, 1 + eps)); dual clip caps it at -A * c for A < 0
(``ratio_level`` step|dim: one ratio per denoising step or per Gaussian dimension instead, each
clipped on its own and averaged per decision, like per-token PPO; approx-KL stays chunk-level;
``proximal`` update_start: pi_old is the learner at the update's start and each factor's surrogate
is weighted by pi_old / pi_behaviour, for buffers played by an older policy)
    v    = 0.5 * max((V - R)^2, (V_old + clip(V - V_old, -eps_v, eps_v) - R)^2)
    loss = pg - ent_coef * H + vf_coef * v
The policy (expert + noise head) and the critic have separate optimisers and learning rates.

Several learners (``engine.num_learners`` >= 2, :mod:`savla.rl.engines.learners`) run this same
update as torch.distributed ranks: every rank draws the same minibatch, normalises its advantages
over the whole minibatch, and scores a 1/world share of it; the loss is wrapped in
``DistributedDataParallel``, whose gradient all-reduce makes every rank take the step one learner
would have taken on the whole minibatch.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from savla import config as config_lib
from savla.errors import SavlaError
from savla.models.noise import ExplorationNoise
from savla.models.value import ValueHead
from savla.rl.advantages import normalize
from savla.rl.buffer import Transitions
from savla.rl.chain import chain_log_prob
from savla.rl.trained_copy import trained_parts_copy

log = logging.getLogger(__name__)


@dataclass
class PPOConfig:
    """PPO hyper-parameters (names as in the PPO paper and CleanRL)."""

    gamma: float = 0.99
    """Discount per chunk (one decision = n_exec env steps)."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    clip_coef: float = 0.2
    """Surrogate clipping epsilon."""
    dual_clip: float | None = None
    """Dual-clip constant c > 1 (caps the loss of negative-advantage samples at -c A); None disables."""
    clip_vloss: bool = True
    """Clip the value loss around the rollout's values."""
    vf_clip: float = 0.2
    """Value clipping range (in return units)."""
    vf_coef: float = 0.5
    """Weight of the value loss."""
    ent_coef: float = 0.0
    """Entropy bonus weight (only moves learned noise heads; sde's entropy is a constant). The
    entropy is on the scale of the ratio's factor: per decision for ``chunk``, per denoising step
    for ``step``, per Gaussian dimension for ``dim``, so the bonus weighs the same against the
    policy loss at every ``ratio_level``."""
    norm_adv: bool = True
    """Normalise advantages per minibatch."""
    lr_policy: float = 1e-5
    """Adam learning rate of the action expert."""
    lr_noise: float = 1e-4
    """Adam learning rate of the learned noise head (flow_noise, scan)."""
    lr_value: float = 3e-4
    """Adam learning rate of the value head."""
    max_grad_norm: float = 1.0
    """Gradient clipping (global norm, per optimiser)."""
    update_epochs: int = 4
    """Passes over the rollout per iteration."""
    num_minibatches: int = 4
    """Minibatches per epoch."""
    target_kl: float | None = None
    """Hard stop: end the update before a minibatch step whose minibatch already shows an approx-KL
    (per decision, against the rollout's policy) above this; None never stops early."""
    lr_schedule: Literal["constant", "adaptive_kl"] = "constant"
    """``constant``: the policy and noise heads step at ``lr_policy`` / ``lr_noise`` throughout.
    ``adaptive_kl``: both are scaled by one factor that follows the measured approx-KL after every
    minibatch step (divided by ``lr_adapt_factor`` when the KL is above twice ``desired_kl``, multiplied
    when it is below half of it, kept within ``[lr_scale_min, lr_scale_max]``). The size of an update then
    depends on how far it moves the chain, not on the starting policy: a fixed lr that is right for one
    SFT policy moved another by approx-KL 23 in its first update and undid its gains."""
    desired_kl: float = 0.2
    """``adaptive_kl``: the approx-KL per decision (chunk log-ratio) an update aims at."""
    desired_kl_end: float | None = None
    """``adaptive_kl``: anneal the KL target linearly from ``desired_kl`` to this over
    ``desired_kl_iterations`` iterations (then hold it); None keeps ``desired_kl`` throughout. Large early
    steps find the gain quickly; smaller late ones stop a policy near its best from being stepped past it."""
    desired_kl_iterations: int = 0
    """``adaptive_kl``: the iterations over which the KL target anneals (with ``desired_kl_end``)."""
    lr_adapt_factor: float = 1.5
    """``adaptive_kl``: the factor the lr scale moves by after each minibatch step."""
    lr_scale_min: float = 0.01
    """``adaptive_kl``: the lr scale's lower bound (times ``lr_policy`` / ``lr_noise``)."""
    lr_scale_max: float = 10.0
    """``adaptive_kl``: the lr scale's upper bound."""
    ratio_level: Literal["chunk", "step", "dim"] = "chunk"
    """Where the importance ratio is formed and clipped: ``chunk`` (one ratio of the joint chain
    log-prob per decision), ``step`` (one per stochastic denoising step) or ``dim`` (one per
    Gaussian dimension). The chain sums K x n_exec x A log-densities (140 in the default policy),
    so a joint ratio leaves the clip range for a large share of decisions even at small updates
    and their signal is cut; finer levels clip each factor on its own."""
    advantage: Literal["gae", "group"] = "gae"
    """``gae``: chunk-level GAE on the value head. ``group``: return of each worker's first episode
    minus the mean of the other plays of the same start in the iteration (leave-one-out, every chunk
    of the episode gets it; needs ``rollout.grouped_starts``); the value head still trains, as a monitor."""
    critic_warmup_iterations: int = 0
    """Train only the value head for this many first iterations: a fresh critic's advantages are
    noise, and PPO steps on them move a pretrained expert away from its demos for nothing."""
    ref_kl_coef: float = 0.0
    """Weight of an anchor to the policy the run started from (the SFT policy): the KL of each
    stochastic step's Gaussian from the same step of the frozen starting expert (same x_t, t and
    std, so it is the squared mean gap over 2 std^2, summed over the executed dimensions, per
    decision). One shared expert serves every task; without an anchor the steps that help some
    tasks can undo a task whose starts already succeed (their advantages are near zero). 0 = off."""

    proximal: Literal["auto", "behaviour", "update_start"] = "auto"
    """What the ratio, its clip and the approx-KL are taken against. ``behaviour``: the log-probs the
    rollout stored (the policy that acted), as in PPO. ``update_start``: the learner's own weights at
    the start of the update (the buffer re-scored once), each factor's advantage weighted by
    pi_update_start / pi_behaviour (truncated at ``behaviour_weight_max``): decoupled PPO. Under a
    policy lag (``engine.overlap_update``) the policy that acted is one update older than the learner,
    so a ratio against it already holds the previous update's step, and the KL-adaptive step reads
    that as its own and shrinks. ``auto``: ``update_start`` when the update has a lag, else ``behaviour``."""
    behaviour_weight_max: float = 2.0
    """``update_start``: the truncation of the importance weight pi_update_start / pi_behaviour of each
    ratio factor (a lagged factor can weigh at most this many times its unlagged self)."""
    replay_rollouts: int = config_lib.added_setting(0)
    """How many earlier rollouts each update learns from beside the newest (0: the newest only, as in
    PPO). Their rows keep the log-probs of the weights that played them, so the ratio is taken against
    the learner at the update's start and each factor weighted by pi_update_start / pi_behaviour
    (decoupled PPO, as ``proximal=update_start``, which this implies); their advantages and value
    targets stay those of their own iteration. Why: with one play per start an update's gradient is a
    noisy estimate, and the KL-adaptive step spends each update's movement on it; twice the rows per
    minibatch point the same movement better at no env cost (the update's compute grows with them).
    The rows travel in the checkpoint's trainer state, so a resumed run replays what it would have.
    Measured in the quickstart (one seed): +13.9 points against +25.0 without, so off (docs/results/rl.md)."""

    def __post_init__(self) -> None:
        if not 0 < self.gamma <= 1 or not 0 <= self.gae_lambda <= 1:
            raise ValueError("need 0 < gamma <= 1 and 0 <= gae_lambda <= 1")
        if self.clip_coef <= 0 or self.vf_clip <= 0:
            raise ValueError("clip_coef and vf_clip must be positive")
        if self.dual_clip is not None and self.dual_clip <= 1:
            raise ValueError("dual_clip must be > 1 (or null)")
        for name in ("lr_policy", "lr_noise", "lr_value", "max_grad_norm"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive")
        if self.update_epochs < 1 or self.num_minibatches < 1:
            raise ValueError("update_epochs and num_minibatches must be >= 1")
        if self.target_kl is not None and self.target_kl <= 0:
            raise ValueError("target_kl must be positive (or null)")
        if self.lr_schedule not in ("constant", "adaptive_kl"):
            raise ValueError(f"ppo.lr_schedule must be constant or adaptive_kl, got {self.lr_schedule!r}")
        if self.desired_kl <= 0 or self.lr_adapt_factor <= 1:
            raise ValueError("ppo.desired_kl must be positive and ppo.lr_adapt_factor > 1")
        if self.replay_rollouts < 0:
            raise ValueError(f"ppo.replay_rollouts must be >= 0, got {self.replay_rollouts}")
        if self.replay_rollouts and self.proximal == "behaviour":
            raise ValueError("ppo.replay_rollouts needs ppo.proximal=auto or update_start: replayed rows were played by "
                             "older weights, and a ratio against them would count those weights' steps as this update's")
        if self.desired_kl_end is not None and (self.desired_kl_end <= 0 or self.desired_kl_iterations < 1):
            raise ValueError("ppo.desired_kl_end must be positive and needs ppo.desired_kl_iterations >= 1 "
                             "(or set desired_kl_end: null for a constant target)")
        if not 0 < self.lr_scale_min <= 1 <= self.lr_scale_max:
            raise ValueError("need 0 < ppo.lr_scale_min <= 1 <= ppo.lr_scale_max")
        if self.ratio_level not in ("chunk", "step", "dim"):
            raise ValueError(f"ppo.ratio_level must be chunk, step or dim, got {self.ratio_level!r}")
        if self.advantage not in ("gae", "group"):
            raise ValueError(f"ppo.advantage must be gae or group, got {self.advantage!r}")
        if self.critic_warmup_iterations < 0:
            raise ValueError("critic_warmup_iterations must be >= 0")
        if self.ref_kl_coef < 0:
            raise ValueError("ppo.ref_kl_coef must be >= 0 (0 = no anchor to the starting policy)")
        if self.proximal not in ("auto", "behaviour", "update_start"):
            raise ValueError(f"ppo.proximal must be auto, behaviour or update_start, got {self.proximal!r}")
        if self.behaviour_weight_max < 1:
            raise ValueError("ppo.behaviour_weight_max must be >= 1 (the weight of an unlagged factor)")


def desired_kl_at(cfg: PPOConfig, train_step: int) -> float:
    """The KL target of iteration ``train_step``: ``desired_kl``, or its linear anneal to ``desired_kl_end``."""
    if cfg.desired_kl_end is None:
        return cfg.desired_kl
    frac = min(max(train_step, 0) / cfg.desired_kl_iterations, 1.0)
    return cfg.desired_kl + frac * (cfg.desired_kl_end - cfg.desired_kl)


# ====================================================================== loss
def ppo_loss(
    new_log_prob: torch.Tensor,  # (M,) or (M, N)
    old_log_prob: torch.Tensor,  # (M,) or (M, N)
    advantages: torch.Tensor,  # (M,)
    new_values: torch.Tensor,  # (M,)
    old_values: torch.Tensor,  # (M,)
    returns: torch.Tensor,  # (M,)
    entropy: torch.Tensor,  # (M,)
    cfg: PPOConfig,
    normalize_advantages: bool | None = None,
    mask: torch.Tensor | None = None,  # (M, N) bool: which factors exist
    weights: torch.Tensor | None = None,  # like new_log_prob: importance weights >= 0 of each ratio factor
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The clipped PPO objective and its monitors (approx-KL, clip fraction, ratio).

    Log-probs of shape (M,) give one ratio per decision; (M, N) give N factor ratios per decision
    (those where ``mask`` holds), each clipped on its own, their losses averaged per decision and
    then over decisions. approx-KL is always that of the decision (the factors' log-ratios summed).
    ``normalize_advantages`` (default ``cfg.norm_adv``): False when the caller normalised them
    already, over a larger minibatch than these rows (the distributed update). ``weights`` scale each
    factor's clipped surrogate (decoupled PPO: the old log-probs are then the proximal policy's and
    the weights pi_proximal / pi_behaviour).
    """
    logratio = new_log_prob - old_log_prob
    factored = logratio.dim() == 2
    if factored and mask is None:
        mask = torch.ones_like(logratio, dtype=torch.bool)
    if factored:
        logratio = torch.where(mask, logratio, torch.zeros_like(logratio))
    ratio = logratio.exp()
    with torch.no_grad():
        chunk_logratio = logratio.sum(-1) if factored else logratio
        approx_kl = (chunk_logratio.exp() - 1 - chunk_logratio).mean()  # the k3 estimator: unbiased and >= 0
        clipped = ((ratio - 1.0).abs() > cfg.clip_coef).float()
        clipfrac = clipped[mask].mean() if factored else clipped.mean()
        live_ratio = (ratio[mask] if factored else ratio).detach()

    if cfg.norm_adv if normalize_advantages is None else normalize_advantages:
        advantages = normalize(advantages)
    adv = advantages[:, None] if factored else advantages
    pg_loss1 = -adv * ratio
    pg_loss2 = -adv * torch.clamp(ratio, 1 - cfg.clip_coef, 1 + cfg.clip_coef)
    pg_loss = torch.max(pg_loss1, pg_loss2)
    if cfg.dual_clip is not None:
        pg_loss = torch.where(adv < 0, torch.min(pg_loss, -cfg.dual_clip * adv), pg_loss)
    if weights is not None:
        pg_loss = pg_loss * weights.detach()
    if factored:
        m = mask.float()
        pg_loss = (pg_loss * m).sum(-1) / m.sum(-1).clamp(min=1.0)  # (M,) mean over the decision's factors
    pg_loss = pg_loss.mean()

    if cfg.clip_vloss:
        v_clipped = old_values + torch.clamp(new_values - old_values, -cfg.vf_clip, cfg.vf_clip)
        v_loss = 0.5 * torch.max((new_values - returns) ** 2, (v_clipped - returns) ** 2).mean()
    else:
        v_loss = 0.5 * ((new_values - returns) ** 2).mean()

    ent = entropy.mean()
    loss = pg_loss - cfg.ent_coef * ent + cfg.vf_coef * v_loss
    stats = {
        "pg_loss": pg_loss.detach(), "v_loss": v_loss.detach(), "entropy": ent.detach(),
        "approx_kl": approx_kl, "clipfrac": clipfrac,
        "ratio_mean": live_ratio.mean(), "ratio_max_dev": (live_ratio - 1).abs().max(),
    }
    return loss, stats


# ====================================================================== update
class PPOObjective(nn.Module):
    """The PPO loss of (a share of) one minibatch as a module's forward, so DDP can wrap it."""

    def __init__(self, policy: nn.Module, noise: ExplorationNoise, value: ValueHead, cfg: PPOConfig, n_exec: int,
                 reference: nn.Module | None = None) -> None:
        super().__init__()
        self.policy, self.noise, self.value, self.cfg, self.n_exec = policy, noise, value, cfg, n_exec
        self.reference = reference  # the frozen starting policy of ``ppo.ref_kl_coef`` (None: no anchor)

    def forward(self, prefix: Any, chain: torch.Tensor, stochastic: torch.Tensor, old_terms: torch.Tensor,
                advantages: torch.Tensor, old_values: torch.Tensor, returns: torch.Tensor,
                train_step: int, proximal_terms: torch.Tensor | None = None,
                elapsed: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``old_terms``: the rollout's per-dimension chain log-densities (M, K, n_exec, A);
        ``proximal_terms``: the same under the learner's weights at the update's start (``ppo.proximal``
        update_start), then the ratio is taken against them and weighted by proximal / behaviour;
        ``elapsed``: the fraction of the time limit used at each decision (a value head with ``time_input``)."""
        ev = chain_log_prob(self.policy, self.noise, prefix, chain, stochastic, n_exec=self.n_exec, train_step=train_step)
        new_values = self.value(prefix.pooled, elapsed)  # (M,)
        level = self.cfg.ratio_level
        if level == "chunk":
            new_lp, mask = ev.log_prob, None
            factors = lambda terms: terms.sum(dim=(1, 2, 3))  # noqa: E731
        else:
            new_lp, mask = ratio_factors(ev.terms, stochastic, level)
            factors = lambda terms: ratio_factors(terms, stochastic, level)[0]  # noqa: E731
        old_lp = factors(old_terms if proximal_terms is None else proximal_terms)
        weights = None
        if proximal_terms is not None:  # decoupled PPO: pi_proximal / pi_behaviour per factor, truncated
            weights = (old_lp - factors(old_terms)).exp().clamp(max=self.cfg.behaviour_weight_max)
        entropy = ev.entropy  # (M,) summed over the decision's Gaussian dimensions: the chunk ratio's scale
        if mask is not None:  # factored ratios average the policy loss over factors: the entropy too
            entropy = entropy / mask.float().sum(-1).clamp(min=1.0)
        loss, stats = ppo_loss(new_lp, old_lp, advantages, new_values, old_values, returns, entropy,
                               self.cfg, normalize_advantages=False, mask=mask, weights=weights)
        if weights is not None:
            stats["behaviour_weight_mean"] = (weights[mask] if mask is not None else weights).mean().detach()
        stats["std_mean"] = ev.std[stochastic].mean().detach() if stochastic.any() else torch.tensor(0.0)
        if self.reference is not None and self.cfg.ref_kl_coef > 0:
            with torch.no_grad():
                ref = chain_log_prob(self.reference, self.noise, prefix, chain, stochastic, n_exec=self.n_exec, train_step=train_step)
            ref_kl = reference_kl(ev.mean, ref.mean, ev.std, stochastic, self.n_exec)  # (M,)
            loss = loss + self.cfg.ref_kl_coef * ref_kl.mean()
            stats["ref_kl"] = ref_kl.mean().detach()
        return loss, stats


def reference_kl(mean: torch.Tensor, ref_mean: torch.Tensor, std: torch.Tensor, stochastic: torch.Tensor, n_exec: int) -> torch.Tensor:
    """Per decision KL(N(mean, std^2) || N(ref_mean, std^2)) over the executed part of the stochastic
    steps: (M,). The std is the policy's own and is held fixed, so the anchor pulls the mean back and
    cannot be met by widening the noise."""
    live = stochastic[:, :, None, None]  # (M, K, 1, 1)
    safe_std = torch.where(live, std, torch.ones_like(std)).detach()
    gap = ((mean - ref_mean) / safe_std)[:, :, :n_exec] * live  # (M, K, n_exec, A)
    return 0.5 * (gap**2).sum(dim=(1, 2, 3))


def reference_policy(policy: nn.Module) -> nn.Module:
    """A frozen copy of the policy as RL trains it (after ``freeze_for_rl``: the action expert) behind
    the policy's own interface (prefix, keys, velocity): the starting point that ``ppo.ref_kl_coef``
    anchors to. Frozen encoders are shared, not copied (:func:`trained_parts_copy`); checkpoints keep
    its ``expert``, so a policy without that module cannot be anchored."""
    if not isinstance(getattr(policy, "expert", None), nn.Module):
        raise SavlaError(f"ppo.ref_kl_coef needs a policy whose RL-trained part is its `expert` module; "
                         f"{type(policy).__name__} has none: set ppo.ref_kl_coef=0")
    ref = trained_parts_copy(policy)
    ref.expert.requires_grad_(False).eval()
    return ref


def ratio_factors(terms: torch.Tensor, stochastic: torch.Tensor, level: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-dimension chain log-densities (M, K, n_exec, A) grouped into the ratio's factors:
    ``step`` -> (M, K) with the stochastic steps as mask, ``dim`` -> (M, K * n_exec * A)."""
    if level == "step":
        return terms.sum(dim=(2, 3)), stochastic
    if level == "dim":
        return terms.flatten(1), stochastic[:, :, None, None].expand_as(terms).flatten(1)
    raise ValueError(f"no factors for ratio level {level!r}")


def _distributed_world() -> tuple[int, int]:
    """(rank, world size) of this process's torch.distributed group; (0, 1) without one."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


class PPO:
    """Optimisers and the minibatch update of the expert, the noise head and the critic."""

    _MAX_STATS = ("ratio_max_dev",)  # monitors combined over ranks by max, not by mean

    def __init__(self, policy: nn.Module, noise: ExplorationNoise, value: ValueHead, cfg: PPOConfig, n_exec: int,
                 reference: nn.Module | None = None, lagged: bool = False,
                 demo_loss: Callable[[torch.Generator], torch.Tensor] | None = None) -> None:
        """``lagged``: the buffers this PPO updates on were played by weights one update older than
        the learner's (``engine.overlap_update``); ``ppo.proximal=auto`` then re-scores them first.
        ``demo_loss``: a weighted behaviour-cloning loss (:class:`~savla.rl.demo_loss.DemoFlowLoss`)
        added to every policy step's loss, its demo batch drawn from the update's generator."""
        self.policy, self.noise, self.value, self.cfg, self.n_exec = policy, noise, value, cfg, n_exec
        self.demo_loss = demo_loss
        self.use_proximal = cfg.proximal == "update_start" or (cfg.proximal == "auto" and (lagged or cfg.replay_rollouts > 0))
        self.replay: list[Transitions] = []  # the newest earlier rollouts (``ppo.replay_rollouts``), newest first
        self.policy_params = [p for p in policy.parameters() if p.requires_grad]
        if not self.policy_params:
            raise ValueError("the policy has no trainable parameters; call freeze_for_rl() first")
        groups: list[dict[str, Any]] = [{"params": self.policy_params, "lr": cfg.lr_policy}]
        self.noise_params = list(noise.parameters())
        if self.noise_params:
            groups.append({"params": self.noise_params, "lr": cfg.lr_noise})
        self.policy_opt = torch.optim.Adam(groups, eps=1e-5)
        self._base_lrs = [g["lr"] for g in groups]
        self.lr_scale = 1.0  # adaptive_kl's factor on every policy-side lr; 1 under the constant schedule
        self.value_opt = torch.optim.Adam(value.parameters(), lr=cfg.lr_value, eps=1e-5)
        self.rank, self.world = _distributed_world()
        objective = PPOObjective(policy, noise, value, cfg, n_exec, reference)
        self.objective: nn.Module = objective if self.world == 1 else _ddp(objective)

    def update(self, data: Transitions, train_step: int, generator: torch.Generator) -> dict[str, float]:
        """Several epochs of shuffled minibatches; returns mean monitors (and the first ratio)."""
        cfg = self.cfg
        data = data.to(self.policy_params[0].device)  # advantages and returns come from the CPU side of the rollout
        fresh = data
        if self.replay:
            data = Transitions.cat([fresh, *self.replay])
        n = len(data)
        mb_size = max(1, n // cfg.num_minibatches)
        if mb_size < self.world:
            raise ValueError(f"minibatches of {mb_size} rows cannot be shared by {self.world} learners; "
                             "collect more per iteration or lower ppo.num_minibatches / engine.num_learners")
        sums: dict[str, float] = {}
        count, first_ratio_dev, stopped, skipped = 0, None, False, 0
        critic_only = train_step < cfg.critic_warmup_iterations
        desired_kl = desired_kl_at(cfg, train_step)  # adaptive_kl's target for this update
        proximal = self.proximal_terms(data, train_step, mb_size) if self.use_proximal else None
        for epoch in range(cfg.update_epochs):
            perm = torch.randperm(n, generator=generator, device=generator.device)
            for start in range(0, n - mb_size + 1, mb_size):
                idx = perm[start : start + mb_size]
                adv = normalize(data.advantages[idx]) if cfg.norm_adv else data.advantages[idx]
                mine = slice(self.rank, None, self.world)  # this learner's share of the minibatch
                idx, adv = idx[mine], adv[mine]
                loss, stats = self.objective(
                    data.prefix.index(idx), data.chain[idx], data.stochastic[idx], data.log_prob_terms[idx], adv,
                    data.values[idx], data.returns[idx], train_step,
                    proximal_terms=None if proximal is None else proximal[idx],
                    elapsed=None if data.elapsed is None else data.elapsed[idx],
                )
                share = len(idx) * self.world / mb_size  # DDP averages over ranks: weight by rows held
                loss = loss * share
                if self.demo_loss is not None and not critic_only:
                    demo = self.demo_loss(generator)
                    stats["demo_loss"] = demo.detach()  # the term as added: coef x the demo flow-matching loss
                    loss = loss + demo
                self.policy_opt.zero_grad(set_to_none=True)
                self.value_opt.zero_grad(set_to_none=True)
                loss.backward()
                gn_pi = nn.utils.clip_grad_norm_(self.policy_params + self.noise_params, cfg.max_grad_norm)
                gn_v = nn.utils.clip_grad_norm_(list(self.value.parameters()), cfg.max_grad_norm)
                if self._nonfinite(loss, gn_pi, gn_v):  # one NaN step would poison the weights and Adam's moments
                    self.policy_opt.zero_grad(set_to_none=True)
                    self.value_opt.zero_grad(set_to_none=True)
                    skipped += 1
                    continue
                # every rank sees the whole minibatch's monitors, so all take the same stop / lr decisions
                stats = self._combine({k: float(v) for k, v in stats.items()}, len(idx) / mb_size)
                kl = stats["approx_kl"]  # how far the steps so far moved the chain on this minibatch
                if not critic_only and cfg.target_kl is not None and kl > cfg.target_kl:
                    log.info("early stop at epoch %d: approx_kl %.4f > %.4f", epoch, kl, cfg.target_kl)
                    self.policy_opt.zero_grad(set_to_none=True)
                    self.value_opt.zero_grad(set_to_none=True)
                    stopped = True
                    break
                if not critic_only:
                    if cfg.lr_schedule == "adaptive_kl":
                        self._adapt_lr(kl, desired_kl)
                    self.policy_opt.step()
                self.value_opt.step()
                if first_ratio_dev is None:
                    first_ratio_dev = stats["ratio_max_dev"]
                stats["grad_norm_policy"], stats["grad_norm_value"] = float(gn_pi), float(gn_v)
                for k, v in stats.items():
                    sums[k] = sums.get(k, 0.0) + v
                count += 1
            if stopped:
                break
        if skipped:
            log.warning("iteration %d: skipped %d of %d minibatch updates (non-finite loss or gradient)",
                        train_step, skipped, skipped + count)
        out = {f"train/{k}": v / max(count, 1) for k, v in sums.items()}
        with torch.no_grad():  # of the critic that played the newest rollout, on it
            var_y = fresh.returns.var()
            out["train/explained_variance"] = float(1 - (fresh.returns - fresh.values).var() / var_y) if var_y > 0 else float("nan")
        out["train/first_ratio_max_dev"] = float(first_ratio_dev or 0.0)
        out["train/minibatches"] = float(count)  # updates applied
        out["train/nonfinite_skipped"] = float(skipped)
        out["train/early_stop"] = float(stopped)
        out["train/critic_only"] = float(critic_only)
        out["train/lr_policy"] = float(self.policy_opt.param_groups[0]["lr"])
        out["train/lr_scale"] = float(self.lr_scale)
        if cfg.lr_schedule == "adaptive_kl":
            out["train/desired_kl"] = desired_kl
        if proximal is not None:  # how far the learner already was from the policy that played the buffer
            lag = proximal.sum(dim=(1, 2, 3)) - data.log_prob_terms.sum(dim=(1, 2, 3))
            out["train/lag_kl"] = float((lag.exp() - 1 - lag).mean())  # k3 of KL(behaviour || learner), per decision
        if cfg.replay_rollouts:  # (monitored only when on: a default run logs what it always logged)
            out["train/replayed_rows"] = float(n - len(fresh))
            self.replay = [fresh, *self.replay][: cfg.replay_rollouts]
        return out

    @torch.no_grad()
    def proximal_terms(self, data: Transitions, train_step: int, rows: int) -> torch.Tensor:
        """The buffer's per-dimension chain log-densities under the learner's current weights
        (M, K, n_exec, A), scored ``rows`` at a time: ``ppo.proximal=update_start``'s anchor."""
        parts = []
        for start in range(0, len(data), rows):
            idx = torch.arange(start, min(start + rows, len(data)), device=data.chain.device)
            ev = chain_log_prob(self.policy, self.noise, data.prefix.index(idx), data.chain[idx], data.stochastic[idx],
                                n_exec=self.n_exec, train_step=train_step)
            parts.append(ev.terms)
        return torch.cat(parts)

    def _adapt_lr(self, kl: float, desired: float) -> None:
        """``adaptive_kl``: move every policy-side lr by one factor towards the KL band around ``desired``."""
        cfg = self.cfg
        if kl > 2.0 * desired:
            self.lr_scale = max(self.lr_scale / cfg.lr_adapt_factor, cfg.lr_scale_min)
        elif kl < 0.5 * desired:
            self.lr_scale = min(self.lr_scale * cfg.lr_adapt_factor, cfg.lr_scale_max)
        self._apply_lr_scale()

    def _apply_lr_scale(self) -> None:
        for group, base in zip(self.policy_opt.param_groups, self._base_lrs):
            group["lr"] = base * self.lr_scale

    def _nonfinite(self, *values: torch.Tensor) -> bool:
        """Whether any of ``values`` is NaN or infinite on any rank (all ranks skip the same minibatches)."""
        # a host flag: the learners' process group is gloo (see savla.rl.engines.learners)
        bad = torch.tensor([0.0 if all(bool(torch.isfinite(v).all()) for v in values) else 1.0], device="cpu")
        if self.world > 1:
            dist.all_reduce(bad, op=dist.ReduceOp.MAX)
        return bool(bad.item())

    def _combine(self, stats: dict[str, float], weight: float) -> dict[str, float]:
        """Monitors of the whole minibatch: row-weighted means (max for deviations) over the ranks,
        so every rank sees the same numbers (and takes the same early-stop decision)."""
        if self.world == 1:
            return stats
        keys = sorted(stats)
        mean_keys = [k for k in keys if k not in self._MAX_STATS]
        means = torch.tensor([stats[k] * weight for k in mean_keys], dtype=torch.float64)
        maxes = torch.tensor([stats[k] for k in self._MAX_STATS if k in stats], dtype=torch.float64)
        dist.all_reduce(means, op=dist.ReduceOp.SUM)
        if len(maxes):
            dist.all_reduce(maxes, op=dist.ReduceOp.MAX)
        out = dict(zip(mean_keys, means.tolist()))
        out.update(zip([k for k in self._MAX_STATS if k in stats], maxes.tolist()))
        return out

    def state_dict(self) -> dict[str, Any]:
        state = {"policy_opt": self.policy_opt.state_dict(), "value_opt": self.value_opt.state_dict(),
                 "lr_scale": self.lr_scale}
        if self.replay:  # ``replay_rollouts``: the rows the next update learns from beside its own
            state["replay"] = [t.to("cpu") for t in self.replay]
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy_opt.load_state_dict(state["policy_opt"])
        self.value_opt.load_state_dict(state["value_opt"])
        self.lr_scale = float(state.get("lr_scale", 1.0))  # checkpoints from before the schedule: constant
        device = self.policy_params[0].device
        self.replay = [t.to(device) for t in state.get("replay", [])][: self.cfg.replay_rollouts]
        self._apply_lr_scale()  # the config's base lrs times the saved scale (a resumed run may change lr_policy)


def _ddp(objective: PPOObjective) -> nn.Module:
    """``objective`` under DistributedDataParallel: gradients of the trainable weights all-reduced.

    Frozen weights and buffers are left out of DDP's start-up broadcast (every rank built them from
    the same checkpoint; they are large and never change); an unused head (a step the mask skipped)
    must not stall the reducer.
    """
    skip = [n for n, p in objective.named_parameters() if not p.requires_grad] + [n for n, _ in objective.named_buffers()]
    DistributedDataParallel._set_params_and_buffers_to_ignore_for_model(objective, skip)
    return DistributedDataParallel(objective, broadcast_buffers=False, find_unused_parameters=True)

