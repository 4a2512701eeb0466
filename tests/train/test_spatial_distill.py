"""Spatial-encoder distillation: the student starts as the teacher's first blocks, gets closer to the
teacher's tokens, is swapped into the policy (nothing else of it changes), and a resumed run ends
where an uninterrupted one does."""

from __future__ import annotations

import json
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
from savla.models.spatial import SpatialEncoder, SpatialEncoderConfig, load_spatial_encoder, save_spatial
from savla.train.sft import SFTConfig, run_sft
from savla.train.spatial_distill import SpatialDistillConfig, distill, student_of

SFT_TINY = [
    "policy.image_size=32", "policy.vision=vit", "policy.vit_patch=16", "policy.vit_width=32", "policy.vit_depth=1",
    "policy.width=32", "policy.heads=2", "policy.prefix_depth=1", "policy.expert_depth=1", "policy.max_lang_tokens=12",
    "policy.fusion_heads=2", "batch_size=8", "warmup_steps=1", "log_every=1", "val_every=0", "final_eval_episodes=0",
    "feature_cache_dir=null", "steps=2", "ckpt_every=2",
]


def _episodes(size: int, seed: int = 0) -> list[Episode]:
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(4):
        t = 10
        # smooth images (a colour gradient per frame), so tokens carry structure a student can learn
        ramp = np.linspace(0, 1, size, dtype=np.float32)
        base = (ramp[None, :, None, None] * rng.uniform(60, 255, (t, 1, 1, 3))).astype(np.uint8)
        img = np.broadcast_to(base, (t, size, size, 3)).copy()
        eps.append(Episode(agentview=img, wrist=img[:, ::-1].copy(), proprio=rng.standard_normal((t, 7)).astype(np.float32),
                           actions=np.clip(rng.standard_normal((t, 7)) * 0.3, -1, 1).astype(np.float32),
                           rewards=np.zeros(t, np.float32), dones=np.arange(t) == t - 1,
                           task="left-cube-plate", instruction="pick up the left red cube"))
    return eps


@pytest.fixture(scope="module")
def fused(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(a tiny fused policy with a depth-2 spatial encoder, its demo file)."""
    root = tmp_path_factory.mktemp("distill")
    demos = write_demos(root / "demos.hdf5", _episodes(32))
    torch.manual_seed(0)
    enc = SpatialEncoder(SpatialEncoderConfig(image_size=32, patch=8, dim=16, depth=2, heads=2, num_registers=1))
    spatial = save_spatial(enc, root / "spatial")
    sft = run_sft(resolve(SFTConfig, None, [*SFT_TINY, "policy.fusion=on", f"policy.spatial_checkpoint={spatial}"]),
                  [str(demos)], root / "sft")
    return Path(sft["checkpoint"]), demos


def _cfg(fused: tuple[Path, Path], *extra: str) -> SpatialDistillConfig:
    policy, demos = fused
    return resolve(SpatialDistillConfig, None, [f"checkpoint={policy}", f"demos={demos}", "depth=1", "steps=30", "batch_size=8",
                                                "lr=3e-3", "warmup_steps=2", "val_frames=8", "num_threads=1", "log_every=5",
                                                "ckpt_every=10", *extra])


def test_the_student_starts_as_the_teachers_first_blocks() -> None:
    torch.manual_seed(0)
    teacher = SpatialEncoder(SpatialEncoderConfig(image_size=32, patch=8, dim=16, depth=3, heads=2, num_registers=1))
    student = student_of(teacher, 2)
    assert student.cfg.depth == 2 and len(student.frame_blocks) == 2
    theirs = teacher.state_dict()
    for k, v in student.state_dict().items():
        assert torch.equal(v, theirs[k]), k
    assert not any(k.startswith(("frame_blocks.2", "global_blocks.2")) for k in student.state_dict())
    with pytest.raises(SavlaError, match="not shallower"):
        student_of(teacher, 3)


def test_distill_gets_closer_and_swaps_only_the_encoder(fused: tuple[Path, Path], tmp_path: Path) -> None:
    result = distill(_cfg(fused), tmp_path / "run", progress=False)
    assert result["token_rel_mse"] < 0.5 * result["token_rel_mse_init"]
    assert np.isfinite(result["action_rmse"]) and result["action_rmse"] >= 0.0
    saved = json.loads((tmp_path / "run" / "eval.json").read_text())
    assert saved["token_rel_mse"] == result["token_rel_mse"] and saved["frames"] == {"train": 32, "val": 8}
    assert (tmp_path / "run" / "config.yaml").is_file() and (tmp_path / "run" / "metrics.jsonl").is_file()

    student = load_spatial_encoder(result["checkpoint"])
    assert student.cfg.depth == 1
    swapped = load_policy(result["policy"])  # the strict loader, hash-checked
    assert swapped.spatial.cfg.depth == 1 and swapped.cfg.spatial_checkpoint == result["checkpoint"]
    assert all(torch.equal(a, b) for a, b in zip(swapped.spatial.state_dict().values(), student.state_dict().values(), strict=True))
    # every other weight is the teacher policy's own
    before = load_file(str(fused[0] / "model.safetensors"))
    after = load_file(str(Path(result["policy"]) / "model.safetensors"))
    assert before.keys() == after.keys() and all(torch.equal(before[k], after[k]) for k in before)
    assert load_policy(fused[0]).spatial.cfg.depth == 2  # the teacher's checkpoint is untouched


def test_a_resumed_run_ends_where_an_uninterrupted_one_does(fused: tuple[Path, Path], tmp_path: Path) -> None:
    whole = distill(_cfg(fused), tmp_path / "whole", progress=False)
    assert distill(_cfg(fused), tmp_path / "cut", progress=False, stop_after=10) == {"step": 10}
    with pytest.raises(SavlaError, match="already holds a run"):
        distill(_cfg(fused), tmp_path / "cut", progress=False)
    cut = distill(_cfg(fused), tmp_path / "cut", resume=True, progress=False)
    a = load_file(str(Path(whole["checkpoint"]) / "model.safetensors"))
    b = load_file(str(Path(cut["checkpoint"]) / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    steps = [json.loads(x)["step"] for x in (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(steps) and steps.count(10) == 1  # the resumed log does not repeat steps


def test_bad_inputs_are_one_line_errors(fused: tuple[Path, Path], tmp_path: Path) -> None:
    cases = [
        (_cfg(fused, f"demos={tmp_path / 'none.hdf5'}"), "does not exist"),
        (_cfg(fused, "depth=2"), "not shallower"),
        (_cfg(fused, "checkpoint="), "names no policy"),
    ]
    small = write_demos(tmp_path / "small.hdf5", _episodes(16))
    cases.append((_cfg(fused, f"demos={small}"), "16x16 images"))
    for cfg, text in cases:
        with pytest.raises(SavlaError, match=text) as err:
            distill(cfg, tmp_path / "bad", progress=False)
        assert "\n" not in str(err.value)
    assert not (tmp_path / "bad").exists()  # nothing written for a run that could not start
    plain = run_sft(resolve(SFTConfig, None, SFT_TINY), [str(fused[1])], tmp_path / "plain")
    with pytest.raises(SavlaError, match="no spatial encoder"):
        distill(_cfg(fused, f"checkpoint={plain['checkpoint']}"), tmp_path / "bad", progress=False)


def test_the_command_prints_the_agreement_and_exports_a_quickstart_policy(fused: tuple[Path, Path], tmp_path: Path) -> None:
    from savla.experiments.quickstart import file_hashes, shipped_policy

    policy, demos = fused
    ship = tmp_path / "ship"
    out = subprocess.run([sys.executable, "-m", "savla.cli.main", "train", "spatial-distill", "--config", "configs/spatial_distill/default.yaml",
                          "--out", str(tmp_path / "cli"), "--no-progress", "--export-policy", str(ship), f"checkpoint={policy}",
                          f"demos={demos}", "depth=1", "steps=2", "batch_size=4", "val_frames=4", "num_threads=1"],
                         capture_output=True, text=True, cwd=Path(__file__).resolve().parents[2], timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    last = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(last) >= {"token_rel_mse", "action_rmse", "policy"} and Path(last["policy"]).is_dir()
    # the export is what `savla quickstart sft_policy=DIR` accepts: every file hash-checked, the chain recorded
    folder, prov = shipped_policy(str(ship))
    assert prov["produced_by"] == "savla train spatial-distill" and "--export-policy" in prov["command"]
    assert len(prov["code_fingerprint"]) == 12  # the code that distilled, also where git is not at hand
    assert prov["distill"]["depth"] == 1 and prov["seed"] == 0 and len(prov["demos"]["sha256"]) == 64
    assert prov["teacher"]["files"] == file_hashes(policy)
    assert load_policy(folder).spatial.cfg.depth == 1
