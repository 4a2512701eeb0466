"""The anchor to the starting policy (``ppo.ref_kl_coef``): its KL, the frozen copy it is measured
against, and a run that carries that copy through checkpoints and resumes exactly."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from savla.errors import SavlaError
from savla.rl.ppo import PPOConfig, reference_kl, reference_policy
from savla.utils.run_dir import read_metrics

SMOKE = Path(__file__).resolve().parents[2] / "configs" / "rl" / "smoke.yaml"


def test_reference_kl_is_the_gaussian_kl_of_the_executed_stochastic_part() -> None:
    m, k, h, a, n_exec = 3, 4, 8, 7, 5
    mean = torch.zeros(m, k, h, a)
    ref = torch.zeros(m, k, h, a)
    std = torch.full((m, k, h, a), 0.1)
    stochastic = torch.zeros(m, k, dtype=torch.bool)
    stochastic[:, -1] = True
    ref[:, -1, :n_exec] = 0.02  # a gap of 0.2 std on every executed dimension of the stochastic step
    ref[:, -1, n_exec:] = 5.0  # actions never executed do not count
    ref[:, 0] = 5.0  # nor do deterministic steps
    kl = reference_kl(mean, ref, std, stochastic, n_exec)
    assert torch.allclose(kl, torch.full((m,), 0.5 * 0.2**2 * n_exec * a))
    assert torch.equal(reference_kl(ref, ref, std, stochastic, n_exec), torch.zeros(m))

    std = std.clone().requires_grad_(True)
    mean = mean.clone().requires_grad_(True)
    reference_kl(mean, ref, std, stochastic, n_exec).sum().backward()
    assert std.grad is None or not std.grad.any()  # widening the noise cannot meet the anchor
    assert mean.grad[:, -1, :n_exec].abs().min() > 0


def test_reference_policy_is_a_frozen_copy_of_the_expert_sharing_the_rest(tiny_policy: Path) -> None:
    from savla.models.checkpoint import load_policy

    policy = load_policy(tiny_policy)
    policy.freeze_for_rl()  # as train_rl builds it: the expert is what RL trains
    ref = reference_policy(policy)
    assert ref.expert is not policy.expert and policy._modules["expert"] is policy.expert
    assert ref.backbone is policy.backbone and ref.prefix_blocks is policy.prefix_blocks  # frozen parts shared, not copied
    assert not any(p.requires_grad for p in ref.expert.parameters())
    before = [p.detach().clone() for p in ref.expert.parameters()]
    with torch.no_grad():
        for p in policy.expert.parameters():
            p.add_(1.0)
    assert all(torch.equal(a, b) for a, b in zip(before, ref.expert.parameters()))  # training the policy leaves it


def test_reference_policy_needs_an_expert_module() -> None:
    with pytest.raises(SavlaError, match="ref_kl_coef"):
        reference_policy(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="ref_kl_coef"):
        PPOConfig(ref_kl_coef=-0.1)


def _cfg(tmp_path: Path, *overrides: str):  # noqa: ANN202
    from savla.rl.trainer import resolve_config

    return resolve_config(SMOKE, ["rollout.asynchronous=false", "ppo.ref_kl_coef=1.0", *overrides], tmp_path, resume=False)


def test_anchored_run_logs_its_kl_and_resumes_exactly(tiny_policy: Path, tmp_path: Path) -> None:
    from savla.rl.checkpoint import load_rl_checkpoint
    from savla.rl.trainer import train_rl

    full, part = tmp_path / "full", tmp_path / "part"
    train_rl(_cfg(full, "iterations=3"), tiny_policy, full)
    train_rl(_cfg(part, "iterations=2"), tiny_policy, part)
    lines = read_metrics(full)
    kls = [m["train/ref_kl"] for m in lines]
    # measured against the starting expert: 0 until the first step moves the policy, then > 0
    assert all(math.isfinite(x) and x >= 0 for x in kls) and max(kls) > 0

    # the saved anchor is the starting expert, not the trained one
    from savla.models.checkpoint import load_policy

    start = load_policy(tiny_policy).expert.state_dict()
    _, heads, _, _ = load_rl_checkpoint(full / "checkpoints" / "iter_000003")
    saved = {k[len("reference."):]: v for k, v in heads.items() if k.startswith("reference.")}
    assert saved.keys() == start.keys() and all(torch.equal(saved[k], start[k]) for k in start)

    from savla.rl.trainer import resolve_config

    resumed_cfg = resolve_config(None, [], part, resume=True)
    resumed_cfg.iterations = 3
    train_rl(resumed_cfg, None, part, resume=True)
    clean = lambda ms: [{k: v for k, v in m.items() if not k.startswith("time/")} for m in ms]  # noqa: E731
    assert clean(read_metrics(part)) == clean(lines)


def test_resuming_an_unanchored_checkpoint_with_the_anchor_is_a_one_line_error(tiny_policy: Path, tmp_path: Path) -> None:
    from savla.rl.trainer import resolve_config, train_rl

    out = tmp_path / "run"
    train_rl(resolve_config(SMOKE, ["rollout.asynchronous=false", "iterations=1"], out, resume=False), tiny_policy, out)
    cfg = resolve_config(None, [], out, resume=True)
    cfg.iterations, cfg.ppo.ref_kl_coef = 2, 1.0
    with pytest.raises(SavlaError, match="without ppo.ref_kl_coef") as err:
        train_rl(cfg, None, out, resume=True)
    assert "\n" not in str(err.value)
