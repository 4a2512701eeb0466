"""Table 1's training seeds: ``run.sft_per_seed`` trains the SFT policies once per seed (with that
seed), every arm of a seed plays the same episodes, and later arms are paired against the first."""

import json
from pathlib import Path
from typing import Any

import pytest
import torch

from savla.eval.stats import paired_comparison
from savla.experiments import pipeline
from savla.experiments.config import load_experiment
from savla.models.checkpoint import save_policy
from savla.models.policy import FlowMatchingPolicy, PolicyConfig

ROOT = Path(__file__).resolve().parents[2]
RQ1 = str(ROOT / "configs" / "experiments" / "rq1_fusion_zero_shot.yaml")


def _rec(task: str, family: str, sample: int, success: bool) -> dict[str, Any]:
    return {"task": task, "family": family, "level": 1, "sample": sample, "success": success, "steps": 5}


def test_later_arms_are_paired_against_the_first_per_family_and_pooled_over_seeds():
    base = {"0": {"zero_shot": [_rec("t", "camera", 0, False), _rec("t", "robot_init", 0, True)]},
            "1": {"zero_shot": [_rec("t", "camera", 0, False), _rec("t", "robot_init", 0, False)]}}
    fused = {"0": {"zero_shot": [_rec("t", "camera", 0, True), _rec("t", "robot_init", 0, True)]},
             "1": {"zero_shot": [_rec("t", "camera", 0, True), _rec("t", "robot_init", 0, False)]}}
    out = pipeline.against_first_arm([{"name": "plain", "seeds": base}, {"name": "fused", "seeds": fused}], ["camera", "robot_init"])
    assert set(out) == {"fused"} and set(out["fused"]) == {"all", "camera", "robot_init"}
    cam = out["fused"]["camera"]
    assert (cam["success_before"], cam["success_after"], cam["better"], cam["worse"], cam["episodes"]) == (0.0, 1.0, 2, 0, 2)
    init = out["fused"]["robot_init"]
    assert (init["success_before"], init["success_after"], init["better"], init["worse"]) == (0.5, 0.5, 0, 0)
    assert out["fused"]["all"]["episodes"] == 4 and out["fused"]["all"]["better"] == 2
    assert pipeline.against_first_arm([{"name": "plain", "seeds": base}], ["camera"]) == {}
    with pytest.raises(ValueError, match="differs"):  # episodes that do not pair up are an error, not a table
        paired_comparison(base["0"]["zero_shot"], list(reversed(fused["0"]["zero_shot"])))


def test_a_given_checkpoint_and_per_seed_training_do_not_mix():
    with pytest.raises(Exception, match="sft_per_seed"):
        load_experiment(RQ1, "smoke", ["run.sft_per_seed=true", "sft_checkpoint=some/ckpt"])


def test_each_seed_trains_its_own_sft_policies_and_both_arms_play_its_episodes(tmp_path, monkeypatch):
    trained: list[tuple[str, int]] = []

    def fake_sft(cfg: Any, data: list[str], out_dir: Any, resume: bool = False) -> dict[str, Any]:
        torch.manual_seed(cfg.seed)  # a policy of its own per SFT seed, as a real run would give
        pcfg = PolicyConfig(vision="vit", vit_width=32, vit_depth=1, width=32, heads=2, prefix_depth=1, expert_depth=1,
                            max_lang_tokens=8, fusion_heads=2)
        trained.append((cfg.policy.fusion, cfg.seed))
        return {"checkpoint": str(save_policy(FlowMatchingPolicy(pcfg), Path(out_dir) / "policy")), "steps": cfg.steps}

    def fake_demos(tasks: Any, episodes: int, out: Any, **kw: Any) -> dict[str, Any]:
        Path(out).write_bytes(b"")
        return {"success_rate": 1.0}

    monkeypatch.setattr(pipeline, "run_sft", fake_sft)
    monkeypatch.setattr(pipeline, "collect_demos", fake_demos)
    cfg = load_experiment(RQ1, "smoke", [
        f"out_dir={tmp_path / 'run'}", f"stage_root={tmp_path / 'stages'}", f"spatial_checkpoint={tmp_path / 'encoder'}",
        "run.sft_per_seed=true", "run.seeds=[3, 4]",
        'run.eval={perturb: "camera:1", samples_per_cell: 2, num_envs: 1, max_steps: 4, videos: 0}',
    ])
    closing = pipeline.run_experiment(cfg)
    assert sorted(trained) == [("off", 3), ("off", 4), ("on", 3), ("on", 4)]
    results = json.loads((tmp_path / "run" / "results.json").read_text())
    plain, fused = results["arms"]
    assert plain["sft_checkpoints"]["3"] != plain["sft_checkpoints"]["4"] != fused["sft_checkpoints"]["4"]
    for seed in ("3", "4"):
        assert plain["seeds"][seed]["checkpoint"] == plain["sft_checkpoints"][seed]
        ids = [[(r["task"], r["family"], r["level"], r["sample"]) for r in arm["seeds"][seed]["zero_shot"]] for arm in (plain, fused)]
        assert ids[0] == ids[1] and len(ids[0]) == 2
    paired = closing["against_first_arm"]["SFT + fusion"]
    assert paired["all"]["episodes"] == 4 and paired["camera"]["episodes"] == 4
    report = (tmp_path / "run" / "report.md").read_text()
    assert "## Paired against SFT (no fusion)" in report and "| SFT + fusion | camera |" in report

    trained.clear()  # a second run reuses every seed's SFT stages
    pipeline.run_experiment(cfg)
    assert trained == []


def test_demo_noise_keys_its_own_demos_and_clean_demos_keep_their_key():
    clean = pipeline.sft_demo_payload(load_experiment(RQ1, "long"))
    assert clean == {"tasks": ["left-cube-plate", "right-cube-tray", "between-cube-plate", "can-left-plate"],
                     "episodes": 480, "seed": 0, "image_size": 64}  # the key every earlier run's demos have
    assert pipeline.sft_demo_payload(load_experiment(RQ1, "long", ["run.demo_noise.hold=3"])) == clean  # std 0: off
    noisy = pipeline.sft_demo_payload(load_experiment(RQ1, "long", ["run.demo_noise.std=0.5", "run.demo_noise.steps=6"]))
    assert noisy == {**clean, "noise": {"std": 0.5, "hold": 1, "fraction": 1.0, "steps": 6}}
    dropped = pipeline.sft_demo_payload(load_experiment(RQ1, "long", ["run.demo_noise.std=0.5", "run.demo_noise.steps=6",
                                                                      "run.demo_noise.drop_pushed=true"]))
    assert dropped["noise"] == {**noisy["noise"], "drop_pushed": True}
