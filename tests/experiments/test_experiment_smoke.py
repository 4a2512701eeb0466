"""`savla experiment` end to end at a seconds scale with a tiny random policy, then `savla report`.

Checks the stages run, a second run reuses every one, evaluation never touches the RL training
subset, and the report rebuilds from the run folder alone.
"""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

TINY = [
    # the tiny policy has fusion off, so both arms start from it as the plain SFT policy
    (
        'arms=[{name: "SDE + sparse", policy: plain, rl_preset: configs/rl/sde_sparse.yaml}, '
        '{name: "SDE + dense", policy: plain, rl_preset: configs/rl/sde_dense.yaml}]'
    ),
    "run.seeds=[0, 1]",
    "run.tasks=[left-cube-plate]",
    "run.rl.iterations=2",
    'run.rl.rollout={num_envs: 2, chunks_per_iter: 2, max_steps: 10, train_subset: 1, perturb: ["camera:3"], asynchronous: false}',
    "run.rl.ppo.update_epochs=1",
    "run.rl.ppo.num_minibatches=2",
    "run.curve_every=2",
    'run.eval={perturb: "camera:1,camera:3", curve_perturb: "camera:3", samples_per_cell: 2, num_envs: 1, max_steps: 8, videos: 1, few_shot_repeats: 2}',
]


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from savla.models.checkpoint import save_policy
    from savla.models.policy import FlowMatchingPolicy, PolicyConfig

    cfg = PolicyConfig(vision="vit", vit_width=32, vit_depth=1, width=32, heads=2, prefix_depth=1,
                       expert_depth=1, max_lang_tokens=8, fusion_heads=2)
    return save_policy(FlowMatchingPolicy(cfg), tmp_path_factory.mktemp("sft") / "policy")


def _savla(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.run([sys.executable, "-m", "savla.cli.main", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def test_experiment_runs_reuses_and_reports(tiny_policy: Path, tmp_path: Path) -> None:
    out, stages = tmp_path / "run", tmp_path / "stages"
    args = ["experiment", "rq2_reward_density", "--scale", "quick", "--out", str(out), f"stage_root={stages}",
            f"sft_checkpoint={tiny_policy}", *TINY]
    first = _savla(*args)
    summary = json.loads(first.stdout.strip().splitlines()[-1])
    assert summary["report"] == str(out / "report.md")
    assert summary["zero_shot_episodes"] == {"SDE + sparse": 8, "SDE + dense": 8}  # 2 cells x 2 samples x 2 seeds
    # the first RL arm's few-shot before/after, paired on the same episodes (1 start x 2 plays x 2 seeds)
    assert summary["episodes"] == 4 and 0.0 <= summary["p_value"] <= 1.0
    assert {"success_before", "success_after"} <= set(summary)
    for arm in ("SDE + sparse", "SDE + dense"):
        zs = summary["before_after"][arm]["zero_shot"]
        assert zs["episodes"] == 8 and zs["better"] + zs["worse"] <= 8 and len(zs["ci95_after"]) == 2
        # per training cell (few-shot) and per family (zero-shot): here one of each, so the whole set
        assert summary["before_after"][arm]["few_shot_by_cell"] == {"camera:3": summary["before_after"][arm]["few_shot"]}
        assert summary["before_after"][arm]["zero_shot_by_cell"] == {"camera": zs}
    report = (out / "report.md").read_text()
    assert "| SDE + sparse |" in report and "Few-shot" in report and "![curves](curves.png)" in report
    assert "## Before and after RL, paired" in report and "| SDE + dense | few-shot camera:3 |" in report
    noisy = sorted(json.loads(p.read_text())["summary"]["noise"].get("train_step", -1)
                   for p in stages.glob("eval/*/eval.json") if json.loads(p.read_text())["summary"]["noise"]["mode"] == "policy")
    assert noisy and set(noisy) == {0, 2}  # the SFT start with the run's initial noise, and the checkpoint at iteration 2
    assert (out / "curves.png").stat().st_size > 0 and list(out.glob("media/*/*.mp4")) and list(out.glob("media/*/*.png"))

    # every arm and seed: evaluated on the same held-out episodes, none from the training subset
    from savla.rl.rollout import RolloutConfig
    from savla.rl.trainer import training_specs

    train = {(s.task, s.family, s.level, s.sample) for s in training_specs(
        RolloutConfig(tasks=["left-cube-plate"], perturb=["camera:3"], train_subset=1))}
    results = json.loads((out / "results.json").read_text())
    seen = {}
    for arm in results["arms"]:
        assert [p["step"] for p in arm["seeds"]["0"]["eval_curve"]] == [0, 2]
        for seed, res in arm["seeds"].items():
            eps = {(r["task"], r["family"], r["level"], r["sample"]) for r in res["zero_shot"]}
            assert eps and not eps & train
            assert {(r["task"], r["family"], r["level"], r["sample"]) for r in res["few_shot"]} == train
            assert len(res["few_shot"]) == 2 * len(train)  # few_shot_repeats: every start played twice
            assert all(p["few_shot"]["episodes"] == 2 * len(train) for p in res["eval_curve"])
            for p in res["eval_curve"]:  # both chains at every point, on the same episodes
                assert p["zero_shot_noisy"]["episodes"] == p["zero_shot"]["episodes"] > 0
                assert p["few_shot_noisy"]["episodes"] == p["few_shot"]["episodes"]
            assert seen.setdefault(seed, eps) == eps

    # the evaluations that do not wait on each other were played side by side (eval.workers=2)
    assert "[eval_final] done side by side" in first.stderr and "[eval_curve] done side by side" in first.stderr
    second = _savla(*args)
    for stage in ("rl:SDE + sparse", "rl:SDE + dense", "eval_final", "eval_curve"):
        assert f"[{stage}] reused" in second.stderr and f"[{stage}] done" not in second.stderr
    # ... and none was played that the experiment does not read: the lookups of a rerun cover every folder
    looked_up = set(re.findall(r"\[eval_\w+\] reused in [\d.]+s -> (\S+)", second.stderr))
    assert looked_up == {str(p) for p in (stages / "eval").iterdir()}
    assert json.loads(second.stdout.strip().splitlines()[-1])["success"] == summary["success"]
    report = (out / "report.md").read_text()

    (out / "report.md").unlink()
    (out / "curves.png").unlink()
    rebuilt = _savla("report", str(out))
    assert rebuilt.stdout.strip().endswith(str(out / "report.md"))
    assert (out / "report.md").read_text() == report and (out / "curves.png").is_file()


def test_a_checkpoint_of_the_wrong_kind_is_refused(tiny_policy: Path, tmp_path: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "savla.cli.main", "experiment", "rq2_reward_density", "--out", str(tmp_path / "r"),
                           f"stage_root={tmp_path / 's'}", f"fused_sft_checkpoint={tiny_policy}"],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 2 and "is a policy with fusion off" in proc.stderr
    assert not (tmp_path / "s").exists()  # refused before any stage ran
