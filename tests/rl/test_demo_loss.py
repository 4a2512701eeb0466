"""The behaviour-cloning term beside PPO (``rl.demo_loss``): config errors, the loss it adds, and a
run that logs it, pulls the expert toward the demos and resumes exactly."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from savla.data.episode import Episode
from savla.data.hdf5 import write_demos
from savla.errors import SavlaError
from savla.rl.demo_loss import DemoFlowLoss, DemoLossConfig
from savla.utils.run_dir import read_metrics

SMOKE = Path(__file__).resolve().parents[2] / "configs" / "rl" / "smoke.yaml"


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four short demos at the tiny policy's 64 px, with actions far from what an untrained expert predicts."""
    rng = np.random.default_rng(0)
    eps = []
    for i in range(4):
        t = 10
        eps.append(Episode(
            agentview=rng.integers(0, 256, (t, 64, 64, 3), dtype=np.uint8),
            wrist=rng.integers(0, 256, (t, 64, 64, 3), dtype=np.uint8),
            proprio=rng.standard_normal((t, 7)).astype(np.float32),
            actions=np.clip(0.8 + 0.05 * rng.standard_normal((t, 7)), -1, 1).astype(np.float32),
            rewards=np.zeros(t, np.float32), dones=np.arange(t) == t - 1,
            task="left-cube-plate", instruction="pick up the left red cube",
        ))
    return write_demos(tmp_path_factory.mktemp("demos") / "demos.hdf5", eps)


def test_config_errors_say_what_to_set() -> None:
    from savla.config import resolve
    from savla.rl.config import RLConfig

    with pytest.raises(ValueError, match=">= 0"):
        DemoLossConfig(coef=-1.0, demos=["x.hdf5"])
    with pytest.raises(ValueError, match="batch_size"):
        DemoLossConfig(batch_size=0)
    assert not DemoLossConfig().enabled and DemoLossConfig(coef=0.1, demos=["x.hdf5"]).enabled
    with pytest.raises(SavlaError, match="engine.num_learners=0"):
        resolve(RLConfig, None, ["demo_loss.coef=0.1", "demo_loss.demos=[x.hdf5]", "engine.kind=ray", "engine.num_learners=1"])


def test_missing_demo_files_are_one_line_errors(tiny_policy: Path, tmp_path: Path) -> None:
    from savla.models.checkpoint import load_policy

    with pytest.raises(SavlaError, match="needs demo files"):
        DemoFlowLoss(DemoLossConfig(coef=0.1), load_policy(tiny_policy))
    with pytest.raises(SavlaError, match="no such file .*savla demos collect") as err:
        DemoFlowLoss(DemoLossConfig(coef=0.1, demos=[str(tmp_path / "none.hdf5")], feature_cache_dir=None), load_policy(tiny_policy))
    assert "\n" not in str(err.value)


def test_the_loss_is_coef_times_the_sft_loss_and_trains_only_the_expert(tiny_policy: Path, demo_file: Path) -> None:
    from savla.models.checkpoint import load_policy

    policy = load_policy(tiny_policy)
    policy.freeze_for_rl()
    cfg = DemoLossConfig(coef=0.5, demos=[str(demo_file)], batch_size=6, feature_cache_dir=None)
    demo = DemoFlowLoss(cfg, policy)
    a = demo(torch.Generator().manual_seed(3))  # differentiable: .item() below reads its value only
    b = demo(torch.Generator().manual_seed(3))
    assert torch.equal(a, b) and math.isfinite(a.item()) and a.item() > 0  # the generator decides the batch and the draws

    gen = torch.Generator().manual_seed(3)  # the same batch and draws, through the policy's own SFT loss
    pick = torch.randint(len(demo.data.train_idx), (6,), generator=gen).numpy()
    batch = demo.data.batch(demo.data.train_idx[pick])
    sft, _ = policy.loss(batch, demo.draws(batch, gen))
    assert torch.allclose(a, 0.5 * sft)

    a.backward()
    trained = {id(p) for p in policy.trainable_expert_parameters()}
    grads = {id(p): p.grad for p in policy.parameters()}
    assert any(g is not None and g.abs().sum() > 0 for i, g in grads.items() if i in trained)
    assert all(g is None for i, g in grads.items() if i not in trained)  # frozen encoders and prefix untouched


def test_the_frozen_prefix_of_the_demos_is_encoded_once_and_gives_the_uncached_loss(tiny_policy: Path, demo_file: Path) -> None:
    from savla.models.checkpoint import load_policy

    policy = load_policy(tiny_policy)
    policy.freeze_for_rl()
    calls = []
    encode = policy.encode_prefix
    policy.encode_prefix = lambda batch, **kw: (calls.append(len(batch["proprio"])), encode(batch, **kw))[1]
    cached = DemoFlowLoss(DemoLossConfig(coef=0.5, demos=[str(demo_file)], batch_size=6, feature_cache_dir=None), policy)
    first = [cached(torch.Generator().manual_seed(s)) for s in range(3)]
    assert sum(calls) == len(cached.data.train_idx)  # every chunk once, at the first call; none after
    plain = DemoFlowLoss(DemoLossConfig(coef=0.5, demos=[str(demo_file)], batch_size=6, feature_cache_dir=None,
                                        cache_prefix=False), policy)
    again = [plain(torch.Generator().manual_seed(s)) for s in range(3)]
    assert sum(calls) == len(cached.data.train_idx) + 3 * 6  # uncached: one encoding per batch
    for a, b in zip(first, again):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)
    first[0].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.trainable_expert_parameters())


def _cfg(out: Path, demos: Path, *overrides: str):  # noqa: ANN202
    from savla.rl.trainer import resolve_config

    return resolve_config(SMOKE, ["rollout.asynchronous=false", "demo_loss.coef=5.0", f"demo_loss.demos=[{demos}]",
                                  "demo_loss.batch_size=8", "demo_loss.feature_cache_dir=null", *overrides], out, resume=False)


def test_a_run_logs_the_demo_loss_lowers_it_and_resumes_exactly(tiny_policy: Path, demo_file: Path, tmp_path: Path) -> None:
    from savla.rl.trainer import resolve_config, train_rl

    full, part = tmp_path / "full", tmp_path / "part"
    train_rl(_cfg(full, demo_file, "iterations=4", "ppo.lr_policy=3e-3", "ppo.update_epochs=2"), tiny_policy, full)
    lines = read_metrics(full)
    demo = [m["train/demo_loss"] for m in lines]
    assert all(math.isfinite(x) and x > 0 for x in demo)
    assert demo[-1] < demo[0]  # the expert moves toward the demos' actions

    train_rl(_cfg(part, demo_file, "iterations=2", "ppo.lr_policy=3e-3", "ppo.update_epochs=2"), tiny_policy, part)
    resumed = resolve_config(None, [], part, resume=True)
    resumed.iterations = 4
    train_rl(resumed, None, part, resume=True)
    clean = lambda ms: [{k: v for k, v in m.items() if not k.startswith("time/")} for m in ms]  # noqa: E731
    assert clean(read_metrics(part)) == clean(lines)


def test_a_shipped_fused_policy_caches_its_demo_features_by_its_embedded_encoder(demo_file: Path, tmp_path: Path) -> None:
    """The quickstart policy carries its spatial encoder; the path it was trained from no longer exists,
    so the cached spatial tokens are keyed by the encoder's weights: computed once, then loaded."""
    from savla.models.checkpoint import load_policy

    policy = load_policy(Path(__file__).resolve().parents[2] / "assets" / "quickstart" / "policy")
    policy.cfg.spatial_checkpoint = str(tmp_path / "moved-away")  # where it was trained from is gone (or never here)
    policy.freeze_for_rl()
    cfg = DemoLossConfig(coef=0.1, demos=[str(demo_file)], batch_size=4, feature_cache_dir=str(tmp_path / "cache"))
    first = DemoFlowLoss(cfg, policy)
    cached = list((tmp_path / "cache").glob("spatial-*.pt"))
    assert not first.data.need_images and len(cached) == 1
    stamp = cached[0].stat().st_mtime_ns
    again = DemoFlowLoss(cfg, policy)
    assert cached[0].stat().st_mtime_ns == stamp  # loaded, not written again
    assert torch.equal(again.data.cache["spatial_grid"], first.data.cache["spatial_grid"])
    assert math.isfinite(again(torch.Generator().manual_seed(0)).item())
