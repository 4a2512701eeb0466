"""The tiny pi0.5 through the commands on the tabletop suite: `savla train sft` -> `savla train rl`
-> `savla eval`, resumed pi0.5 SFT and RL runs that replay the uninterrupted ones, and a learner actor
(what `engine.num_learners` starts) rebuilding pi0.5 and its heads from the trainer's pack."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from pi05_required import require_pi05

require_pi05()

from safetensors.torch import load_file  # noqa: E402

from savla.config import resolve  # noqa: E402
from savla.data.episode import Episode  # noqa: E402
from savla.data.hdf5 import write_demos  # noqa: E402
from savla.models.checkpoint import PI05_FORMAT, load_policy  # noqa: E402
from savla.models.noise import ExplorationNoise  # noqa: E402
from savla.models.pi05 import Pi05FlowPolicy  # noqa: E402
from savla.models.value import ValueHead  # noqa: E402
from savla.rl.engines.learners import LearnerActor  # noqa: E402  (ray: installed beside lerobot)
from savla.rl.engines.transfer import pack_heads, pack_policy  # noqa: E402
from savla.rl.trainer import RLConfig, train_rl  # noqa: E402
from savla.train.sft import SFTConfig, run_sft  # noqa: E402
from savla.utils.run_dir import read_metrics  # noqa: E402

ROOT = Path(__file__).resolve().parents[3]
IMG = 32  # env and SigLIP image side
SFT = ["policy_kind=pi05", f"pi05.image_size={IMG}", "batch_size=4", "warmup_steps=1", "log_every=1", "val_every=0",
       "final_eval_episodes=0", "feature_cache_dir=null"]
RL = ["iterations=1", "rollout.num_envs=2", "rollout.max_steps=10", "rollout.asynchronous=false"]  # 2 chunks of 5: episodes end


def _savla(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    r = subprocess.run([sys.executable, "-m", "savla.cli.main", *args], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


def _summary(r: subprocess.CompletedProcess) -> dict:
    return json.loads(r.stdout.strip().splitlines()[-1])  # every command ends with a JSON line


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rng = np.random.default_rng(0)
    eps = [Episode(agentview=rng.integers(0, 256, (12, IMG, IMG, 3), dtype=np.uint8),
                   wrist=rng.integers(0, 256, (12, IMG, IMG, 3), dtype=np.uint8),
                   proprio=rng.standard_normal((12, 7)).astype(np.float32),
                   actions=np.clip(rng.standard_normal((12, 7)) * 0.3, -1, 1).astype(np.float32),
                   rewards=np.zeros(12, np.float32), dones=np.arange(12) == 11,
                   task="left-cube-plate", instruction="pick up the left red cube") for _ in range(3)]
    return write_demos(tmp_path_factory.mktemp("demos") / "tiny.hdf5", eps)


@pytest.fixture(scope="module")
def sft_policy(demos: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A pi0.5 checkpoint of 2 SFT steps (the train function; the CLI is the next test's)."""
    summary = run_sft(resolve(SFTConfig, None, [*SFT, "steps=2"]), [str(demos)], tmp_path_factory.mktemp("sft") / "run")
    return Path(summary["checkpoint"])


def test_sft_rl_eval_commands_run_pi05(demos: Path, tmp_path: Path) -> None:
    # ---- SFT, 2 steps
    sft = _summary(_savla("train", "sft", "--config", "configs/sft/quick.yaml", "--data", str(demos), "--out",
                          str(tmp_path / "sft"), *SFT, "steps=2"))
    assert sft["steps"] == 2 and np.isfinite(sft["final_loss"])
    ckpt = Path(sft["checkpoint"])
    meta = json.loads((ckpt / "config.json").read_text())
    assert meta["format"] == PI05_FORMAT and meta["env"]["image_size"] == IMG
    policy = load_policy(ckpt)
    assert isinstance(policy, Pi05FlowPolicy) and policy.pooled_width != policy.feature_width  # the tiny layout: 32 vs 16

    # ---- RL, 1 iteration of 2 envs
    rl = _summary(_savla("train", "rl", "--config", "configs/rl/smoke.yaml", "--init", str(ckpt), "--out", str(tmp_path / "rl"),
                         *RL))
    assert rl["iterations"] == 1 and rl["rollout/episodes"] == 2 and np.isfinite(rl["train/approx_kl"])
    rl_ckpt = Path(rl["checkpoint"])
    heads = load_file(str(rl_ckpt / "heads.safetensors"))
    assert heads["value.net.0.weight"].shape == (policy.pooled_width,)  # LayerNorm over the pooled VLM tokens
    assert heads["noise.head.net.0.weight"].shape[1] == policy.feature_width  # SCAN's head reads the expert's features
    trained = load_policy(rl_ckpt)
    moved = [n for n, p in trained.state_dict().items() if not torch.equal(p, policy.state_dict()[n])]
    assert moved and all(".gemma_expert." in n or "action_" in n or "time_mlp" in n for n in moved)  # RL trains the expert only

    # ---- eval, 2 episodes: the deterministic chain, and the RL run's own noise
    for noise in ("ode", "policy"):
        ev = _summary(_savla("eval", "--checkpoint", str(rl_ckpt), "--perturb", "none", "--out", str(tmp_path / f"eval_{noise}"),
                             "tasks=[left-cube-plate]", "samples_per_cell=2", "max_steps=10", f"noise={noise}"))
        assert ev["episodes"] == 2 and 0.0 <= ev["success_rate"] <= 1.0
    assert json.loads((tmp_path / "eval_policy" / "eval.json").read_text())["summary"]["noise"]["mode"] != "ode"


def test_resumed_pi05_rl_run_replays_the_uninterrupted_one(sft_policy: Path, tmp_path: Path) -> None:
    cfg = resolve(RLConfig, ROOT / "configs" / "rl" / "smoke.yaml", [*RL, "iterations=2", "checkpoint_every=1", "keep_checkpoints=2"])
    full = train_rl(cfg, sft_policy, tmp_path / "full")
    # the same run stopped after its first checkpoint: the folder as a kill after iteration 1 leaves it
    cut = tmp_path / "cut"
    shutil.copytree(tmp_path / "full", cut)
    shutil.rmtree(cut / "checkpoints" / "iter_000002")
    (cut / "checkpoints" / "latest").write_text("iter_000001")
    resumed = train_rl(cfg, None, cut, resume=True)
    assert Path(resumed["checkpoint"]).name == Path(full["checkpoint"]).name == "iter_000002"
    untimed = lambda run: [{k: v for k, v in m.items() if not k.startswith("time/")} for m in read_metrics(run)]  # noqa: E731
    assert [m["step"] for m in untimed(cut)] == [0, 1] and untimed(cut) == untimed(tmp_path / "full")
    a, b = load_policy(full["checkpoint"]).state_dict(), load_policy(resumed["checkpoint"]).state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    ha = load_file(str(Path(full["checkpoint"]) / "heads.safetensors"))
    hb = load_file(str(Path(resumed["checkpoint"]) / "heads.safetensors"))
    assert ha.keys() == hb.keys() and all(torch.equal(ha[k], hb[k]) for k in ha)


def test_pi05_sft_resume_continues_exactly(demos: Path, tmp_path: Path) -> None:
    cfg = resolve(SFTConfig, None, [*SFT, "steps=4", "ckpt_every=2", "lr=0.003"])
    straight = run_sft(cfg, [str(demos)], tmp_path / "a")
    assert run_sft(cfg, [str(demos)], tmp_path / "b", stop_at=2)["steps"] == 2
    resumed = run_sft(cfg, [str(demos)], tmp_path / "b", resume=True)
    wa = load_file(str(Path(straight["checkpoint"]) / "model.safetensors"))
    wb = load_file(str(Path(resumed["checkpoint"]) / "model.safetensors"))
    assert resumed["steps"] == 4 and wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    untimed = lambda run: [{k: v for k, v in m.items() if not k.startswith("time/")} for m in read_metrics(run)]  # noqa: E731
    assert untimed(tmp_path / "a") == untimed(tmp_path / "b")


def test_a_learner_actor_rebuilds_pi05_from_its_pack_with_its_head_widths(sft_policy: Path) -> None:
    cfg = resolve(RLConfig, ROOT / "configs" / "rl" / "smoke.yaml", ["device=cpu"])  # as the trainer resolves it
    policy = load_policy(sft_policy)
    noise = ExplorationNoise(cfg.noise, policy.feature_width, 7)
    value = ValueHead(policy.pooled_width, cfg.value)
    actor = LearnerActor(0, 1, cfg, pack_policy(policy), pack_heads(noise, value))  # the class itself, in this process
    assert isinstance(actor.policy, Pi05FlowPolicy)
    a, b = policy.saved_state_dict(), actor.policy.saved_state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k].cpu()) for k in a)
    for mine, theirs in ((noise, actor.noise), (value, actor.value)):
        ours = mine.state_dict()
        assert all(torch.equal(ours[k], v) for k, v in theirs.state_dict().items())  # same shapes, loaded strictly
