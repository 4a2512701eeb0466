"""Chunk-level rollout storage: one row per (chunk step t, env n), cached prefix features included.

The prefix of every observation is stored (detached), so the PPO update re-runs only the action
expert and the heads, never the frozen encoders. ``next_values`` is filled in as the rollout goes:
V of the next chunk's observation, V of the final observation on truncation, 0 on termination.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from savla.rl.advantages import gae, group_relative


@dataclass
class Transitions:
    """A flat (T*N, ...) view of one rollout, t-major, for minibatching."""

    prefix: Any  # Prefix with batch T*N
    chain: torch.Tensor  # (T*N, K+1, H, A)
    stochastic: torch.Tensor  # (T*N, K) bool
    log_prob_terms: torch.Tensor  # (T*N, K, n_exec, A) the rollout's per-dimension chain log-densities
    values: torch.Tensor  # (T*N,)
    advantages: torch.Tensor  # (T*N,)
    returns: torch.Tensor  # (T*N,)
    elapsed: torch.Tensor | None = None  # (T*N,) the fraction of the time limit used at each decision (value.time_input)

    def __len__(self) -> int:
        return int(self.values.shape[0])

    def to(self, device: torch.device | str) -> Transitions:
        """Every row on ``device``: the rollout keeps values and rewards on the CPU, the update
        scores them beside the model."""
        return Transitions(self.prefix.to(device), self.chain.to(device), self.stochastic.to(device),
                           self.log_prob_terms.to(device), self.values.to(device), self.advantages.to(device),
                           self.returns.to(device), None if self.elapsed is None else self.elapsed.to(device))

    @classmethod
    def cat(cls, parts: list[Transitions]) -> Transitions:
        """The rows of several rollouts as one (``ppo.replay_rollouts``); all from one policy's prefix type."""
        if not parts:
            raise ValueError("Transitions.cat needs at least one part")
        elapsed = None if any(p.elapsed is None for p in parts) else torch.cat([p.elapsed for p in parts])
        return cls(type(parts[0].prefix).cat([p.prefix for p in parts]), torch.cat([p.chain for p in parts]),
                   torch.cat([p.stochastic for p in parts]), torch.cat([p.log_prob_terms for p in parts]),
                   torch.cat([p.values for p in parts]), torch.cat([p.advantages for p in parts]),
                   torch.cat([p.returns for p in parts]), elapsed)

    def select(self, idx: torch.Tensor) -> Transitions:
        """The rows ``idx`` only."""
        return Transitions(self.prefix.index(idx), self.chain[idx], self.stochastic[idx], self.log_prob_terms[idx],
                           self.values[idx], self.advantages[idx], self.returns[idx],
                           None if self.elapsed is None else self.elapsed[idx])


class RolloutBuffer:
    """Collects T chunk steps of N envs; :meth:`finish` computes GAE and flattens."""

    def __init__(self, num_envs: int, group_ids: torch.Tensor | None = None) -> None:
        self.num_envs = num_envs
        self.group_ids = torch.arange(num_envs, device="cpu") if group_ids is None else torch.as_tensor(group_ids)
        """(N,) the start of each env's first episode (``ppo.advantage=group``); default: all distinct."""
        if self.group_ids.shape != (num_envs,):
            raise ValueError(f"group_ids must have one entry per env ({num_envs})")
        self._prefix: list[Any] = []
        self._chain: list[torch.Tensor] = []
        self._stochastic: list[torch.Tensor] = []
        self._log_prob_terms: list[torch.Tensor] = []
        self._values: list[torch.Tensor] = []
        self._rewards: list[torch.Tensor] = []
        self._terminated: list[torch.Tensor] = []
        self._episode_end: list[torch.Tensor] = []
        self._next_values: list[torch.Tensor] = []
        self._elapsed: list[torch.Tensor] = []

    def __len__(self) -> int:
        return len(self._chain)

    def add(
        self,
        prefix: Any,
        chain: torch.Tensor,  # (N, K+1, H, A)
        stochastic: torch.Tensor,  # (N, K)
        log_prob_terms: torch.Tensor,  # (N, K, n_exec, A) ``ChainSample.terms``
        values: torch.Tensor,  # (N,)
        rewards: torch.Tensor,  # (N,) sum of the chunk's executed step rewards
        terminated: torch.Tensor,  # (N,) bool
        episode_end: torch.Tensor,  # (N,) bool: terminated, truncated, or cut by the rollout end
        bootstrap: torch.Tensor,  # (N,) V(final obs) where truncated, else ignored
        elapsed: torch.Tensor | None = None,  # (N,) the fraction of the time limit used when deciding (default 0)
    ) -> None:
        """Store one chunk step; the previous step's next-value becomes this step's value."""
        if self._values:
            prev_end = self._episode_end[-1]
            self._next_values[-1] = torch.where(prev_end, self._next_values[-1], values)
        self._prefix.append(prefix.detach())
        self._chain.append(chain)
        self._stochastic.append(stochastic)
        self._log_prob_terms.append(log_prob_terms)
        self._values.append(values)
        self._rewards.append(rewards)
        self._terminated.append(terminated)
        self._episode_end.append(episode_end)
        self._next_values.append(torch.where(terminated, torch.zeros_like(bootstrap), bootstrap))
        self._elapsed.append(torch.zeros_like(values) if elapsed is None else elapsed.to(values))

    @classmethod
    def concat_envs(cls, buffers: list[RolloutBuffer]) -> RolloutBuffer:
        """Rollouts of disjoint envs over the same chunk steps as one rollout of all their envs."""
        if not buffers or len({len(b) for b in buffers}) != 1:
            raise ValueError("need buffers of the same number of chunk steps")
        out = cls(sum(b.num_envs for b in buffers), group_ids=torch.cat([b.group_ids for b in buffers]))
        prefix_cls = type(buffers[0]._prefix[0])
        out._prefix = [prefix_cls.cat([b._prefix[t] for b in buffers]) for t in range(len(buffers[0]))]
        for name in ("_chain", "_stochastic", "_log_prob_terms", "_values", "_rewards", "_terminated", "_episode_end", "_next_values", "_elapsed"):
            setattr(out, name, [torch.cat([getattr(b, name)[t] for b in buffers]) for t in range(len(buffers[0]))])
        return out

    def finish(self, gamma: float, gae_lambda: float, advantage: str = "gae") -> Transitions:
        """GAE over the (T, N) grid, then flatten t-major.

        ``advantage="group"``: the policy's advantages are :func:`group_relative` instead and only
        the rows of each env's first episode are kept; the value head still learns the GAE returns.
        """
        if not self._chain:
            raise ValueError("empty rollout buffer")
        if not bool(self._episode_end[-1].all()):
            raise ValueError("the last chunk step must end every episode (mark the rollout end as truncation)")
        stack = lambda xs: torch.stack(xs)  # noqa: E731  (T, N, ...)
        adv, ret = gae(
            stack(self._rewards), stack(self._values), stack(self._next_values),
            stack(self._terminated), stack(self._episode_end), gamma, gae_lambda,
        )
        prefix_cls = type(self._prefix[0])
        data = Transitions(
            prefix=prefix_cls.cat(self._prefix),
            chain=torch.cat(self._chain),
            stochastic=torch.cat(self._stochastic),
            log_prob_terms=torch.cat(self._log_prob_terms),
            values=torch.cat(self._values),
            advantages=adv.reshape(-1),
            returns=ret.reshape(-1),
            elapsed=torch.cat(self._elapsed),
        )
        if advantage == "gae":
            return data
        if advantage != "group":
            raise ValueError(f"unknown advantage {advantage!r}; use gae or group")
        group_adv, first = group_relative(stack(self._rewards), stack(self._episode_end), self.group_ids)
        data.advantages = group_adv.reshape(-1)
        return data.select(torch.nonzero(first.reshape(-1)).squeeze(1))

    def raw(self) -> dict[str, torch.Tensor]:
        """The (T, N) reward/flag grids, for tests and logging."""
        return {
            "rewards": torch.stack(self._rewards),
            "values": torch.stack(self._values),
            "next_values": torch.stack(self._next_values),
            "terminated": torch.stack(self._terminated),
            "episode_end": torch.stack(self._episode_end),
        }
