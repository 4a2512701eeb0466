"""``engine.overlap_update``: the update of iteration k beside rollout k+1, played by an acting copy.

The copy shares the frozen encoders and owns what PPO trains; the buffer played beside update k
stores the log-probs of the weights of before it; seeded runs repeat exactly; kill -9 then
``--resume`` replays the uninterrupted run; other engines are refused.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest
import torch

from savla.utils.run_dir import read_metrics
from test_train_rl import ROOT, SMOKE, _cmd, _comparable, _env, kill_at_checkpoint

OVERLAP = ["engine.overlap_update=true", "rollout.asynchronous=false"]


def _cfg(tmp_path: Path, *overrides: str):  # noqa: ANN202
    from savla.rl.trainer import resolve_config

    return resolve_config(SMOKE, ["device=cpu", *OVERLAP, *overrides], tmp_path, resume=False)


def _frozen_rl_policy():  # noqa: ANN202
    from savla.models.policy import FlowMatchingPolicy, PolicyConfig

    torch.manual_seed(0)
    policy = FlowMatchingPolicy(PolicyConfig(vision="vit", vit_width=32, vit_depth=1, width=32, heads=2, prefix_depth=1,
                                             expert_depth=1, max_lang_tokens=8, fusion_heads=2))
    policy.freeze_for_rl()
    return policy.eval()


def test_acting_copy_shares_the_frozen_parts_and_owns_the_trained_ones() -> None:
    from savla.models.value import ValueHead, ValueHeadConfig
    from savla.rl.overlap import ActingCopy

    policy = _frozen_rl_policy()
    value = ValueHead(policy.pooled_width, ValueHeadConfig(hidden=8, layers=1))
    copy = ActingCopy(policy, torch.nn.Identity(), value)
    mine = dict(copy.policy.named_parameters())
    trained = [n for n, p in policy.named_parameters() if p.requires_grad]
    assert trained and all(n.startswith("expert.") for n in trained)
    for name, p in policy.named_parameters():
        if p.requires_grad:  # its own storage, the same values
            assert mine[name].data_ptr() != p.data_ptr() and torch.equal(mine[name], p)
        else:
            assert mine[name] is p
    assert copy.policy.backbone is policy.backbone and copy.policy.language is policy.language
    assert copy.policy.expert is not policy.expert

    w = trained[0]
    with torch.no_grad():
        policy.get_parameter(w).add_(1.0)
        next(value.parameters()).add_(1.0)
    assert not torch.equal(mine[w], policy.get_parameter(w))  # the learner's step leaves the acting copy alone
    assert not all(torch.equal(a, b) for a, b in zip(copy.value.parameters(), value.parameters()))
    copy.sync()
    assert torch.equal(mine[w], policy.get_parameter(w))
    assert all(torch.equal(a, b) for a, b in zip(copy.value.parameters(), value.parameters()))


def test_rollout_beside_an_update_stores_the_log_probs_of_the_weights_before_it(tiny_policy: Path, tmp_path: Path) -> None:
    from savla.rl.chain import chain_log_prob
    from savla.rl.overlap import ActingCopy
    from savla.rl.trainer import build, close_parts, overlapped_iteration, start_run
    from savla.utils.threads import torch_threads

    cfg = _cfg(tmp_path, "ppo.lr_policy=1e-3", "ppo.lr_noise=1e-2", "ppo.update_epochs=2")
    run = start_run(cfg, cfg, tiny_policy, tmp_path / "run", resume=False)
    parts = build(cfg, run.policy, run.specs, run.steps_per_episode, run.env)
    try:
        assert parts.collector.policy is parts.overlap.acting.policy and parts.collector.policy is not parts.policy
        # one thread count on both sides (MKL's count is process-wide): auto = every core, as without the overlap
        assert parts.overlap.update_threads == parts.collector.inference_threads == len(os.sched_getaffinity(0))
        assert torch.get_num_threads() == parts.overlap.update_threads  # this thread too, between rollouts
        before = ActingCopy(parts.policy, parts.noise, parts.value)  # a snapshot of the weights before update 0
        metrics, ahead = overlapped_iteration(parts.collector, parts.ppo, 0, parts.update_gen, parts.overlap, None,
                                              play_next=True)
        assert ahead is not None and metrics["time/rollout_ahead"] == 0.0 and metrics["train/minibatches"] > 0
        data = ahead[0].finish(cfg.ppo.gamma, cfg.ppo.gae_lambda, cfg.ppo.advantage)

        def rescored(policy, noise) -> torch.Tensor:  # noqa: ANN001
            with torch.no_grad(), torch_threads(1):
                ev = chain_log_prob(policy, noise, data.prefix, data.chain, data.stochastic,
                                    n_exec=int(policy.cfg.n_exec), train_step=1)
            return ev.terms  # (M, K, n_exec, A)

        stored = data.log_prob_terms
        assert torch.allclose(rescored(before.policy, before.noise), stored, atol=1e-5)  # the policy that acted
        learner = rescored(parts.policy, parts.noise)
        assert (learner - stored).abs().max() > 1e-3  # not the just-updated learner's
        assert torch.equal(rescored(parts.overlap.acting.policy, parts.overlap.acting.noise), learner)  # synced after
    finally:
        close_parts(parts)


def test_without_the_switch_the_collector_plays_the_learners_own_parts(tiny_policy: Path, tmp_path: Path) -> None:
    from savla.rl.trainer import build, close_parts, start_run, resolve_config

    cfg = resolve_config(SMOKE, ["device=cpu", "rollout.asynchronous=false"], tmp_path, resume=False)
    run = start_run(cfg, cfg, tiny_policy, tmp_path / "run", resume=False)
    parts = build(cfg, run.policy, run.specs, run.steps_per_episode, run.env)
    try:
        assert parts.overlap is None
        assert parts.collector.policy is parts.policy and parts.collector.value is parts.value
        assert parts.collector.inference_threads == len(os.sched_getaffinity(0))
    finally:
        close_parts(parts)


def test_overlapped_runs_repeat_exactly_and_differ_from_the_sequential_run(tiny_policy: Path, tmp_path: Path) -> None:
    from savla.rl.bench_train import summarize
    from savla.rl.trainer import train_rl

    def run(name: str, *overrides: str) -> list[dict]:
        train_rl(_cfg(tmp_path, "iterations=3", "checkpoint_every=10", *overrides), tiny_policy, tmp_path / name)
        return read_metrics(tmp_path / name)

    a, b = run("a"), run("b")
    assert _comparable(tmp_path / "a") == _comparable(tmp_path / "b")
    assert [m["time/rollout_ahead"] for m in a] == [0.0, 1.0, 1.0]  # rollouts 1 and 2 played beside updates 0 and 1
    assert all(m["time/update_overlap_s"] > 0 for m in a[:2]) and a[2]["time/update_overlap_s"] == 0.0  # the last drains
    for m in a:  # the wall holds this iteration's own stretches: rollout (unless ahead), update and the next rollout
        assert 0 < m["time/other_s"] < m["time/iteration_s"]
        assert m["time/update_overlap_s"] <= min(m["time/update_s"], m["time/next_rollout_s"]) + 1e-9
    row = summarize(a)
    assert row["all_iterations_s"] == pytest.approx(sum(m["time/iteration_s"] for m in a))
    assert row["update_overlap_s"] == pytest.approx((a[1]["time/update_overlap_s"] + 0.0) / 2)  # iterations 1-2
    seq = run("seq", "engine.overlap_update=false")
    rollout = lambda m: {k: v for k, v in m.items() if k.startswith("rollout/")}  # noqa: E731
    assert rollout(seq[0]) == rollout(a[0])  # the first rollout plays the same weights
    assert seq[1]["train/approx_kl"] != a[1]["train/approx_kl"]  # the lag: buffer 1 came from the weights before update 0
    # ppo.proximal=auto: the lagged buffers are re-scored by the learner, the lag logged on its own
    assert a[0]["train/lag_kl"] == pytest.approx(0.0, abs=1e-6)  # rollout 0 played the learner's own weights
    assert all("train/lag_kl" in m for m in a) and not any("train/lag_kl" in m for m in seq)


def test_kill_then_resume_with_overlap_replays_the_uninterrupted_run(tiny_policy: Path, tmp_path: Path) -> None:
    full, killed = tmp_path / "full", tmp_path / "killed"
    kill_at_checkpoint(["--config", str(SMOKE), "--init", str(tiny_policy), "iterations=4", "checkpoint_every=2", *OVERLAP],
                       full, killed, "iter_000002")
    resumed = subprocess.run(_cmd("--out", str(killed), "--resume"), cwd=ROOT, env=_env(),
                             capture_output=True, text=True, timeout=180)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "(iteration 2)" in resumed.stderr
    a, b = _comparable(full), _comparable(killed)
    assert [m["step"] for m in b] == [0, 1, 2, 3]
    assert a == b
    # the resumed stretch overlapped too: rollout 3 played beside update 2
    assert [m["time/rollout_ahead"] for m in read_metrics(killed)] == [0.0, 1.0, 0.0, 1.0]


@pytest.mark.parametrize("engine", [["engine.kind=ray"], ["engine.kind=ray", "engine.num_learners=1"]])
def test_overlap_on_another_engine_is_a_one_line_config_error(tiny_policy: Path, tmp_path: Path, engine: list[str]) -> None:
    r = subprocess.run(_cmd("--config", str(SMOKE), "--init", str(tiny_policy), "--out", str(tmp_path / "run"),
                            "engine.overlap_update=true", *engine),
                       cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("savla: error:") and "engine.overlap_update" in lines[0]
    assert "engine.kind=local" in lines[0]
    assert not (tmp_path / "run" / "config.yaml").exists()
