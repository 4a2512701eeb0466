"""SFT: a tiny run trains, checkpoints, evaluates, and --resume continues exactly."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from savla.config import resolve
from savla.data.episode import Episode
from savla.data.hdf5 import write_demos
from savla.errors import SavlaError
from savla.models.checkpoint import load_policy
from savla.train.schedule import lr_factor
from savla.train.sft import SFTConfig, run_sft

TINY = [
    "policy.image_size=32", "policy.vision=vit", "policy.vit_patch=16", "policy.vit_width=32", "policy.vit_depth=1",
    "policy.width=32", "policy.heads=2", "policy.prefix_depth=1", "policy.expert_depth=1", "policy.max_lang_tokens=12",
    "policy.fusion_heads=2", "batch_size=8", "warmup_steps=2", "log_every=1", "val_every=3", "val_fraction=0.25",
    "final_eval_episodes=0", "ema_decay=0.9", "feature_cache_dir=null",
]


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rng = np.random.default_rng(0)
    eps = []
    for i in range(4):
        t = 12
        eps.append(
            Episode(
                agentview=rng.integers(0, 256, (t, 32, 32, 3), dtype=np.uint8),
                wrist=rng.integers(0, 256, (t, 32, 32, 3), dtype=np.uint8),
                proprio=rng.standard_normal((t, 7)).astype(np.float32),
                actions=np.clip(rng.standard_normal((t, 7)) * 0.3, -1, 1).astype(np.float32),
                rewards=np.zeros(t, np.float32),
                dones=np.arange(t) == t - 1,
                task="left-cube-plate" if i % 2 == 0 else "right-cube-tray",
                instruction="pick up the left red cube" if i % 2 == 0 else "put the cube in the tray",
            )
        )
    return write_demos(tmp_path_factory.mktemp("demos") / "tiny.hdf5", eps)


def _cfg(*extra: str) -> SFTConfig:
    return resolve(SFTConfig, None, [*TINY, *extra])


def _lines(run: Path) -> list[dict]:
    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]


def _untimed(run: Path) -> list[dict]:
    """Logged metrics without wall-clock rates (those legitimately differ between runs)."""
    return [{k: v for k, v in x.items() if not k.startswith("time/")} for x in _lines(run)]


def test_schedule_warms_up_then_decays() -> None:
    f = lr_factor(_cfg("steps=100", "warmup_steps=10", "min_lr_ratio=0.1"))
    assert f(0) == pytest.approx(0.1) and f(9) == pytest.approx(1.0)
    assert f(55) < f(20) and f(100) == pytest.approx(0.1)


def test_tiny_run_trains_and_saves_a_loadable_policy(demo_file: Path, tmp_path: Path) -> None:
    summary = run_sft(_cfg("steps=6", "lr=0.003"), [str(demo_file)], tmp_path / "run")
    assert summary["steps"] == 6 and np.isfinite(summary["final_loss"]) and "val_loss" in summary
    policy = load_policy(summary["checkpoint"])
    assert policy.norm_stats.num_samples == 48
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines if "train/loss" in x] == [1, 2, 3, 4, 5, 6]
    val_steps = [x["step"] for x in lines if "val/loss" in x]
    assert val_steps == [3, 6]  # val_every=3; the final validation is step 6's, logged once
    assert summary["val_loss"] == [x["val/loss"] for x in lines if "val/loss" in x][-1]
    assert (tmp_path / "run" / "config.yaml").is_file() and (tmp_path / "run" / "tb").is_dir()


def test_resume_continues_exactly(demo_file: Path, tmp_path: Path) -> None:
    cfg = _cfg("steps=6", "ckpt_every=2", "lr=0.003")
    straight = run_sft(cfg, [str(demo_file)], tmp_path / "a")
    part = run_sft(cfg, [str(demo_file)], tmp_path / "b", stop_at=3)
    assert part["steps"] == 3
    with pytest.raises(SavlaError, match="--resume"):
        run_sft(cfg, [str(demo_file)], tmp_path / "b")
    resumed = run_sft(cfg, [str(demo_file)], tmp_path / "b", resume=True)
    assert resumed["steps"] == 6
    wa = load_file(str(Path(straight["checkpoint"]) / "model.safetensors"))
    wb = load_file(str(Path(resumed["checkpoint"]) / "model.safetensors"))
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    la, lb = _untimed(tmp_path / "a"), _untimed(tmp_path / "b")
    assert la == lb
    assert all(x["time/steps_per_s"] > 0 for x in _lines(tmp_path / "a") if "train/loss" in x)


def test_bf16_steps_train_close_to_fp32_and_resume_exactly(demo_file: Path, tmp_path: Path) -> None:
    cfg = _cfg("steps=6", "ckpt_every=2", "lr=0.003", "precision=bf16", "val_every=0")
    straight = run_sft(cfg, [str(demo_file)], tmp_path / "a")
    run_sft(cfg, [str(demo_file)], tmp_path / "b", stop_at=3)
    resumed = run_sft(cfg, [str(demo_file)], tmp_path / "b", resume=True)
    wa = load_file(str(Path(straight["checkpoint"]) / "model.safetensors"))
    wb = load_file(str(Path(resumed["checkpoint"]) / "model.safetensors"))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert all(v.dtype == torch.float32 for v in wa.values())  # weights stay float32
    fp32 = run_sft(_cfg("steps=6", "lr=0.003", "precision=fp32", "val_every=0"), [str(demo_file)], tmp_path / "c")
    assert straight["final_loss"] != fp32["final_loss"]  # bf16 did run ...
    assert straight["final_loss"] == pytest.approx(fp32["final_loss"], rel=0.05)  # ... close to fp32


def test_bf16_run_fills_the_instruction_cache_in_fp32(demo_file: Path, tmp_path: Path) -> None:
    from savla.models.policy import _shared_minilm

    run_sft(_cfg("steps=1", "precision=bf16", "val_every=0", "policy.max_lang_tokens=11"), [str(demo_file)], tmp_path / "run")
    encoder = _shared_minilm(11)  # the process-wide encoder the run used (a fresh one: no other test uses 11 tokens)
    for text, cached in encoder._cache.items():
        assert cached.dtype == torch.float32 and torch.equal(cached, encoder._embed_one(text))


def test_precision_auto_is_fp32_off_cpu_and_explicit_values_stay() -> None:
    from savla.train.sft import step_precision

    cpu, cuda, meta = torch.device("cpu"), torch.device("cuda"), torch.device("meta")
    assert step_precision(_cfg("precision=auto"), meta) == "fp32"
    if not torch.cuda.is_available():
        assert step_precision(_cfg("precision=auto"), cuda) == "fp32"  # no GPU to ask: the safe choice
    assert step_precision(_cfg("precision=bf16"), cpu) == "bf16" and step_precision(_cfg("precision=fp32"), cuda) == "fp32"
    assert step_precision(_cfg("precision=auto"), cpu) in ("fp32", "bf16")
    with pytest.raises(SavlaError, match="precision"):
        _cfg("precision=fp16")


def test_stop_after_ends_with_the_final_policy_of_a_longer_schedule(demo_file: Path, tmp_path: Path) -> None:
    """A run stopped after N of S steps writes its final EMA policy at step N, on the same path a
    full S-step run takes (same learning rates up to N), not a short schedule's."""
    full = run_sft(_cfg("steps=8", "lr=0.003", "val_every=0"), [str(demo_file)], tmp_path / "full")
    short = run_sft(_cfg("steps=8", "stop_after=5", "lr=0.003", "val_every=0"), [str(demo_file)], tmp_path / "short")
    assert short["steps"] == 5 and Path(short["checkpoint"]).name == "final"
    lr = lambda run: [x["train/lr"] for x in map(json.loads, (tmp_path / run / "metrics.jsonl").read_text().splitlines()) if "train/lr" in x]  # noqa: E731
    assert lr("short") == lr("full")[:5]
    other = run_sft(_cfg("steps=5", "lr=0.003", "val_every=0"), [str(demo_file)], tmp_path / "five")
    assert lr("five") != lr("short")  # a 5-step schedule decays differently
    wa = load_file(str(Path(short["checkpoint"]) / "model.safetensors"))
    wb = load_file(str(Path(other["checkpoint"]) / "model.safetensors"))
    assert any(not torch.equal(wa[k], wb[k]) for k in wa)


def test_resume_without_checkpoint_is_a_savla_error(demo_file: Path, tmp_path: Path) -> None:
    with pytest.raises(SavlaError, match="cannot resume"):
        run_sft(_cfg("steps=2"), [str(demo_file)], tmp_path / "empty", resume=True)


def test_cached_efficientnet_features_train_and_are_reused(demo_file: Path, tmp_path: Path) -> None:
    cfg = _cfg("steps=2", "policy.vision=efficientnet", "val_every=0", f"feature_cache_dir={tmp_path / 'cache'}")
    first = run_sft(cfg, [str(demo_file)], tmp_path / "run1")
    (entry,) = (tmp_path / "cache").iterdir()
    assert entry.name.startswith("vision-")
    stamp = entry.stat().st_mtime_ns
    second = run_sft(cfg, [str(demo_file)], tmp_path / "run2")
    assert entry.stat().st_mtime_ns == stamp  # loaded, not recomputed
    assert first["final_loss"] == second["final_loss"]


def test_an_edit_of_the_feature_code_computes_the_features_again(demo_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import savla.data.demo_batches as demo_batches

    cfg = _cfg("steps=2", "policy.vision=efficientnet", "val_every=0", f"feature_cache_dir={tmp_path / 'cache'}")
    run_sft(cfg, [str(demo_file)], tmp_path / "run1")
    (old,) = (tmp_path / "cache").iterdir()
    monkeypatch.setattr(demo_batches, "code_version", lambda *parts: "edited")
    run_sft(cfg, [str(demo_file)], tmp_path / "run2")
    entries = sorted((tmp_path / "cache").iterdir())
    assert len(entries) == 2 and old in entries  # a new entry beside the old one, which another checkout may still use


def test_cli_smoke_prints_one_json_line(demo_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "cli"
    cmd = [sys.executable, "-m", "savla.cli.main", "train", "sft", "--config", "configs/sft/quick.yaml",
           "--data", str(demo_file), "--out", str(out), *TINY, "steps=2", "val_every=0"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    root = Path(__file__).resolve().parents[2]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=root, env=env, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    last = json.loads(res.stdout.strip().splitlines()[-1])
    assert last["steps"] == 2 and Path(last["checkpoint"]).is_dir()


def test_corrupt_demo_file_is_one_line_and_leaves_no_run_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from savla.cli.main import main

    bad = tmp_path / "corrupt.hdf5"
    bad.write_bytes(b"not an hdf5 file" * 64)
    out = tmp_path / "run"
    rc = main(["train", "sft", "--config", "configs/sft/quick.yaml", "--data", str(bad), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "corrupt" in err
    assert not out.exists()


def test_cli_missing_demo_file_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from savla.cli.main import main

    rc = main(["train", "sft", "--config", "configs/sft/quick.yaml", "--data", str(tmp_path / "missing.hdf5")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "does not exist" in err


def test_init_checkpoint_adds_fusion_to_a_trained_policy(demo_file: Path, tmp_path: Path) -> None:
    from savla.models.spatial import SpatialEncoder, SpatialEncoderConfig, save_spatial

    base = run_sft(_cfg("steps=2", "val_every=0"), [str(demo_file)], tmp_path / "plain")
    enc = SpatialEncoder(SpatialEncoderConfig(image_size=32, patch=8, dim=16, depth=1, heads=2, num_registers=1))
    spatial = save_spatial(enc, tmp_path / "spatial")
    fused_cfg = _cfg("steps=1", "val_every=0", "lr=1e-12", "ema_decay=0", "policy.fusion=on",
                     f"policy.spatial_checkpoint={spatial}", f"init_checkpoint={base['checkpoint']}")
    fused = run_sft(fused_cfg, [str(demo_file)], tmp_path / "fused")
    wa = load_file(str(Path(base["checkpoint"]) / "model.safetensors"))
    wb = load_file(str(Path(fused["checkpoint"]) / "model.safetensors"))
    assert set(wa) < set(wb) and all(k.startswith("fusion.") for k in set(wb) - set(wa))
    # lr ~ 0: every inherited weight is (numerically) the checkpoint's
    assert all(torch.allclose(wa[k], wb[k], atol=1e-6) for k in wa)
    narrow = _cfg("steps=1", "policy.width=16", "policy.vit_width=16", f"init_checkpoint={base['checkpoint']}")
    with pytest.raises(SavlaError, match="does not fit"):
        run_sft(narrow, [str(demo_file)], tmp_path / "narrow")


def test_demos_from_another_env_version_are_flagged(tmp_path: Path) -> None:
    import h5py

    from savla.data.collect import collect_demos
    from savla.data.layout import ATTR_ENV_ARGS
    from savla.train.sft import stale_demo_tasks

    out = tmp_path / "d.hdf5"
    collect_demos(["left-cube-plate"], 1, out, progress=False, max_steps=5, keep_failures=True)
    assert stale_demo_tasks(out) == []
    with h5py.File(out, "r+") as f:
        args = json.loads(f["data"].attrs[ATTR_ENV_ARGS])
        assert set(args["env_fingerprints"]) == {"left-cube-plate"}
        args["env_fingerprints"]["left-cube-plate"] = "0" * 16  # as if the scene had changed since
        f["data"].attrs[ATTR_ENV_ARGS] = json.dumps(args)
    assert stale_demo_tasks(out) == ["left-cube-plate"]


def test_fused_resume_after_the_encoder_was_retrained_in_place_is_an_error(demo_file: Path, tmp_path: Path) -> None:
    from savla.models.spatial import SpatialEncoder, SpatialEncoderConfig, save_spatial

    def encoder(seed: int) -> SpatialEncoder:
        torch.manual_seed(seed)
        return SpatialEncoder(SpatialEncoderConfig(image_size=32, patch=8, dim=16, depth=1, heads=2, num_registers=1))

    spatial = save_spatial(encoder(0), tmp_path / "spatial")
    cfg = _cfg("steps=4", "ckpt_every=2", "val_every=0", "policy.fusion=on", f"policy.spatial_checkpoint={spatial}")
    run_sft(cfg, [str(demo_file)], tmp_path / "run", stop_at=2)
    assert (tmp_path / "run" / "checkpoints" / "last" / "spatial" / "model.safetensors").is_file()
    save_spatial(encoder(1), spatial)
    with pytest.raises(SavlaError, match="is not the one") as err:
        run_sft(cfg, [str(demo_file)], tmp_path / "run", resume=True)
    assert "\n" not in str(err.value)
    save_spatial(encoder(0), spatial)  # the original back: the run goes on
    assert run_sft(cfg, [str(demo_file)], tmp_path / "run", resume=True)["steps"] == 4



def _weights(summary: dict) -> dict[str, torch.Tensor]:
    return load_file(str(Path(summary["checkpoint"]) / "model.safetensors"))


@pytest.mark.parametrize("vision", ["vit", "efficientnet"])  # images through a trained ViT; cached frozen features
def test_two_step_threads_train_like_one(demo_file: Path, tmp_path: Path, vision: str) -> None:
    """Same noise, flow times and batches, so only float rounding differs: the split sums of the
    gradients. Logged losses and gradient norms agreed to <= 4e-7 relative here (rtol 1e-4: 250x
    margin; a mis-weighted shard moves the norm by %). AdamW divides each gradient entry by its
    own scale, so an entry near 0 can turn a rounding difference into part of a step: the weights
    differed by <= 1% of one step's move (lr) after 4 steps; the bound is 10%."""
    common = ("steps=4", "lr=0.003", "val_every=2", "precision=fp32", f"policy.vision={vision}", f"feature_cache_dir={tmp_path / 'cache'}")
    one = run_sft(_cfg(*common), [str(demo_file)], tmp_path / "one")
    two = run_sft(_cfg(*common, "step_threads=2"), [str(demo_file)], tmp_path / "two")
    la, lb = _untimed(tmp_path / "one"), _untimed(tmp_path / "two")
    assert [sorted(x) for x in la] == [sorted(x) for x in lb] and any("train/loss" in x for x in la)
    for a, b in zip(la, lb):
        assert a == pytest.approx(b, rel=1e-4)  # train/loss (the whole batch's), train/grad_norm, val/loss, lr
    wa, wb = _weights(one), _weights(two)
    assert wa.keys() == wb.keys()
    assert all(torch.allclose(wa[k], wb[k], rtol=0.0, atol=0.1 * 0.003) for k in wa)


def test_step_threads_runs_are_deterministic_and_resume_exactly(demo_file: Path, tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    from savla.train.sft_parallel import ShardedStep
    from savla.utils.threads import torch_threads

    counts: list[tuple[str, int]] = []  # intra-op threads of the caller during the step, and of each worker
    gradients, shard = ShardedStep.gradients, ShardedStep._shard
    monkeypatch.setattr(ShardedStep, "gradients", lambda self, b: counts.append(("main", torch.get_num_threads())) or gradients(self, b))
    monkeypatch.setattr(ShardedStep, "_shard", lambda self, *a: counts.append(("worker", torch.get_num_threads())) or shard(self, *a))
    cfg = _cfg("steps=4", "ckpt_every=2", "lr=0.003", "val_every=0", "step_threads=2")
    with torch_threads(2):
        first = run_sft(cfg, [str(demo_file)], tmp_path / "a")
        assert torch.get_num_threads() == 2  # the run leaves the process's count as it was
    assert sorted(set(counts)) == [("main", 1), ("worker", 1)] and len(counts) == 4 * 3
    second = run_sft(cfg, [str(demo_file)], tmp_path / "b")
    run_sft(cfg, [str(demo_file)], tmp_path / "c", stop_at=2)
    resumed = run_sft(cfg, [str(demo_file)], tmp_path / "c", resume=True)
    wa = _weights(first)
    for other in (second, resumed):
        wb = _weights(other)
        assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    assert _untimed(tmp_path / "a") == _untimed(tmp_path / "b") == _untimed(tmp_path / "c")


def test_bad_step_threads_is_one_line(demo_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from savla.cli.main import main

    with pytest.raises(SavlaError, match="step_threads must be positive, got 0") as err:
        _cfg("step_threads=0")
    assert "\n" not in str(err.value)
    rc = main(["train", "sft", "--config", "configs/sft/quick.yaml", "--data", str(demo_file), "--out", str(tmp_path / "run"), "step_threads=0"])
    err_text = capsys.readouterr().err
    assert rc == 2 and err_text.count("\n") == 1 and "step_threads must be positive" in err_text
    assert not (tmp_path / "run").exists()

def test_pi05_keeps_the_whole_step_whatever_step_threads_says() -> None:
    from savla.train.sft import step_shards

    cfg = _cfg("policy_kind=pi05", "step_threads=2")  # a preset's setting for the small policy is no error
    assert step_shards(cfg, None, {}, "fp32", torch.device("cpu")) is None  # type: ignore[arg-type]
