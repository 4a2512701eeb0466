"""engine=ray against engine=local: same rollouts, a killed env worker, resume, eval fan-out.

Every scenario runs in ONE script (``scenario.py``) inside a fresh loopback-only network
namespace, because Ray must never reach beyond loopback on these machines; one Ray start
serves them all. Skipped only when Ray is not installed or namespaces cannot be created.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path
from typing import Any

import pytest

from savla.rl.engines.netns import netns_available, run_in_netns

pytest.importorskip("ray", reason="Ray is not installed: pip install 'savla[ray]'")
if not netns_available():
    pytest.skip("Ray tests need `ip netns` (root) to keep Ray on loopback", allow_module_level=True)

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = Path(__file__).with_name("scenario.py")


@pytest.fixture(scope="module")
def runs() -> dict[str, Any]:
    # Ray runs its workers at nice +15 by default (starved on a busy machine); +0 keeps them at the test's own niceness
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "RAY_worker_niceness": "0"}
    r = run_in_netns([sys.executable, str(SCENARIO)], timeout=1500, env=env, cwd=str(ROOT))
    assert r.returncode == 0, r.stderr[-4000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def _no_dropped(metrics: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in m.items() if k != "rollout/dropped_episodes"} for m in metrics]


def test_ray_is_confined_to_loopback(runs: dict[str, Any]) -> None:
    assert runs["ray_address"].startswith("127.0.0.1:")


def test_ray_colocated_replays_the_local_engine_across_a_resume(runs: dict[str, Any]) -> None:
    """Same seed, same envs, same policy batch: the env workers' processes change nothing, and a
    learner that stopped after iteration 2 resumes from its checkpoint into the same iteration 3."""
    local, ray_run = runs["local"]["metrics"], runs["ray"]["metrics"]
    assert Path(runs["ray"]["result"]["checkpoint"]).name == "iter_000003"
    assert [m["step"] for m in ray_run] == [0, 1, 2]
    assert all(m["rollout/dropped_episodes"] == 0 for m in ray_run)
    assert ray_run == local
    assert runs["ray"]["result"]["rollout/episodes"] == runs["local"]["result"]["rollout/episodes"]


def test_ray_disaggregated_matches_local_in_distribution(runs: dict[str, Any]) -> None:
    """Inference in a rollout actor on broadcast weights: the same episodes and steps, and every
    metric within float tolerance of the local run (another process, a rebuilt policy copy)."""
    local, dis = runs["local"]["metrics"], runs["ray_disaggregated"]["metrics"]
    assert len(dis) == len(local) == 3
    for a, b in zip(local, dis):
        assert b.keys() == a.keys()
        assert b["rollout/episodes"] == a["rollout/episodes"] > 0 and b["rollout/env_steps"] == a["rollout/env_steps"]
        assert b["rollout/dropped_episodes"] == 0
        for key, va in a.items():
            if isinstance(va, float):
                assert math.isfinite(b[key]), key
                assert b[key] == pytest.approx(va, rel=1e-3, abs=1e-5), key
            else:
                assert b[key] == va, key


def test_killed_env_worker_is_replaced_and_its_episodes_counted(runs: dict[str, Any]) -> None:
    """Worker 1 (one env) is killed while it steps iteration 1's first chunk (5-step episodes)."""
    killed, ref = runs["ray_killed"]["metrics"], runs["ray"]["metrics"]
    assert [m["step"] for m in killed] == [0, 1, 2]  # the run went on
    assert killed[0] == ref[0]  # before the kill nothing differs
    assert [m["rollout/dropped_episodes"] for m in killed] == [0, 1, 0]  # one episode lost, and counted
    # the lost episode is neither scored nor stepped: one episode and one chunk of steps fewer
    assert killed[1]["rollout/episodes"] == ref[1]["rollout/episodes"] - 1
    assert killed[1]["rollout/env_steps"] == ref[1]["rollout/env_steps"] - 5
    assert killed[2]["rollout/episodes"] == ref[2]["rollout/episodes"]  # the replacement worker plays on
    assert killed[2]["rollout/env_steps"] == ref[2]["rollout/env_steps"]
    assert all(math.isfinite(m["train/approx_kl"]) for m in killed)
    assert runs["ray_killed"]["result"]["rollout/dropped_episodes"] == 0  # the summary is the last iteration's


def test_eval_fans_out_with_the_local_format(runs: dict[str, Any]) -> None:
    local, ray_eval = runs["eval_local"], runs["eval_ray"]
    ident = lambda eps: [(e["task"], e["family"], e["level"], e["sample"]) for e in eps]
    assert ray_eval["json"].keys() == local["json"].keys()
    assert ray_eval["json"]["summary"].keys() == local["json"]["summary"].keys()
    for seed, eps in local["json"]["episodes"].items():
        assert ident(ray_eval["json"]["episodes"][seed]) == ident(eps)
        assert [e.keys() for e in ray_eval["json"]["episodes"][seed]] == [e.keys() for e in eps]
    stem = lambda name: name.rsplit("_", 1)[0]  # drop the _ok / _fail outcome
    assert [stem(v) for v in ray_eval["videos"]] == [stem(v) for v in local["videos"]]  # the same episodes recorded
    structure = lambda md: [line.split("|")[1] if "|" in line else line for line in md.splitlines()]
    assert structure(ray_eval["md"]) == structure(local["md"])


def _assert_close_to(reference: list[dict[str, Any]], run: list[dict[str, Any]], abs_tol: float) -> None:
    assert len(run) == len(reference) == 3
    for a, b in zip(reference, run):
        assert b.keys() == a.keys()
        for key, va in a.items():
            if isinstance(va, float):
                assert math.isfinite(b[key]), key
                # a gradient norm sums the squares of every weight's gradient, each rounded differently when
                # scored in half batches, and its iteration-3 value follows two updated policies: seen
                # 1.05e-3 apart in one of several runs; the explained variance divides the values' error by
                # the returns' variance, small in 5-step smoke episodes (EV about -2.7), so it magnifies the
                # same rounding: seen 1.6e-3 apart; the losses, KL and ratios keep 1e-3.
                rel = 1e-2 if key.startswith("train/grad_norm") or key == "train/explained_variance" else 1e-3
                assert b[key] == pytest.approx(va, rel=rel, abs=abs_tol), key
            else:
                assert b[key] == va, key


def test_inference_in_env_workers_plays_every_env(runs: dict[str, Any]) -> None:
    """placement=env_worker: each worker samples its own env's chunks (its own seed), so the
    episodes differ from the local run's, but every env plays, nothing is dropped, and the
    merged rollout has the local run's shape and metrics."""
    local, shard = runs["local"]["metrics"], runs["ray_env_worker"]["metrics"]
    assert [m["step"] for m in shard] == [0, 1, 2]
    per_cell = lambda m: {k for k in m if not k.startswith("rollout/start_success/")}  # noqa: E731 (which cells start differs)
    for a, b in zip(local, shard):
        assert per_cell(b) == per_cell(a)
        assert any(k.startswith("rollout/start_success/") for k in b)
        assert b["rollout/episodes"] == a["rollout/episodes"] > 0  # 5-step episodes: every env finishes each chunk
        assert b["rollout/env_steps"] == a["rollout/env_steps"] and b["rollout/dropped_episodes"] == 0
        assert b["train/minibatches"] == a["train/minibatches"]
        assert all(math.isfinite(b[k]) for k in ("train/approx_kl", "train/v_loss", "noise/std_mean"))
    differs = lambda a, b: [k for k, v in a.items() if isinstance(v, float) and not k.startswith("rollout/") and b[k] != v]  # noqa: E731
    assert any(differs(a, b) for a, b in zip(local, shard))  # other chains were sampled


def test_two_ddp_learners_match_the_single_learner(runs: dict[str, Any]) -> None:
    """engine.num_learners=2: the update on two torch.distributed ranks gives the local run's
    metrics within float tolerance (the all-reduced gradient is one learner's; log-probs scored
    in half batches round differently, hence ratio deviations of ~1e-5 where one learner has 0)."""
    _assert_close_to(runs["local"]["metrics"], runs["ray_ddp"]["metrics"], abs_tol=1e-4)


def test_a_killed_learner_rewinds_to_the_checkpoint_and_replays(runs: dict[str, Any]) -> None:
    """Learner 1 dies in iteration 2's update: the run rewinds to iter_000002, restarts both
    learners, and ends with exactly the metrics of the run that never lost one."""
    killed, ref = runs["ray_ddp_killed"], runs["ray_ddp"]
    assert Path(killed["result"]["checkpoint"]).name == "iter_000003"
    assert killed["metrics"] == ref["metrics"]


def test_noisy_eval_on_ray_replays_the_local_one_exactly(runs: dict[str, Any]) -> None:
    """noise=policy: every episode draws from its own generator, so sharding changes nothing at all."""
    local, ray_eval = runs["eval_noisy_local"], runs["eval_noisy_ray"]
    assert local["json"]["summary"]["noise"]["mode"] == "policy" and local["json"]["summary"]["noise"]["noise"] == "scan"
    assert ray_eval["json"] == local["json"]
    assert ray_eval["strips"] == local["strips"] and local["strips"]
