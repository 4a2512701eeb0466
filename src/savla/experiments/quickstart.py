"""The main job: the whole SA-VLA method end to end on the built-in tabletop suite, in minutes.

collect demos -> pretrain the spatial encoder -> SFT with fusion -> a short SA-VLA RL run
(SCAN noise + dense reward) -> evaluate before and after under camera and robot_init
perturbations -> a report (paired before/after tables, RL curve, dense reward of one episode, the
same starts before and after RL). Every stage is cached by its config
(:mod:`savla.experiments.cache`), so a second run reuses what it can.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from savla import config as config_lib
from savla.experiments.cache import Stages

log = logging.getLogger(__name__)


@dataclass
class QuickstartConfig:
    """Sizes of each stage; the defaults fit the main job in about 15 minutes on 2 CPU cores."""

    out_dir: str = "runs/quickstart"  # report and stage folders go here
    tasks: list[str] = field(default_factory=lambda: ["left-cube-plate", "right-cube-tray", "between-cube-plate", "can-left-plate"])
    demo_episodes: int = 120  # scripted-expert episodes, spread evenly over the tasks
    demo_seed: int = 0
    image_size: int = 64
    spatial_preset: str = "configs/spatial/quick.yaml"
    spatial_overrides: list[str] = field(default_factory=list)
    sft_preset: str = "configs/sft/quick.yaml"
    sft_overrides: list[str] = field(default_factory=lambda: ["policy.fusion=on", "steps=1500", "final_eval_episodes=0"])
    rl_preset: str = "configs/rl/scan_dense.yaml"
    rl_overrides: list[str] = field(default_factory=lambda: ["iterations=4"])
    eval_perturb: str = "camera:1-5,robot_init:1-5"  # the method's spatial-perturbation families
    eval_samples_per_cell: int = 1
    eval_num_envs: int = 2
    videos: int = 1

    def __post_init__(self) -> None:
        if self.demo_episodes < len(self.tasks):
            raise ValueError("demo_episodes must give every task at least one episode")
        if not self.tasks:
            raise ValueError("tasks must name at least one task")


def _overrides_with_tasks(cfg: QuickstartConfig, overrides: list[str], key: str) -> list[str]:
    return [f"{key}=[{', '.join(cfg.tasks)}]", *overrides]


def run_quickstart(cfg: QuickstartConfig) -> dict[str, Any]:
    """Run (or reuse) every stage and write ``OUT/report.md``; returns the closing summary."""
    from savla.data.collect import collect_demos
    from savla.eval.runner import EvalConfig, run_evaluation
    from savla.rl.trainer import resolve_config, train_rl, training_specs
    from savla.train.sft import SFTConfig, run_sft
    from savla.train.spatial import SpatialPretrainConfig, pretrain

    t0 = time.time()
    root = Path(cfg.out_dir)
    root.mkdir(parents=True, exist_ok=True)
    config_lib.save(cfg, root / "config.yaml")
    stages = Stages(root / "stages")  # a reused stage reports the wall time it was computed in

    def timed(name: str, *args: Any) -> tuple[Path, dict[str, Any]]:
        return stages(name, name, *args)

    # 1. demonstrations from the scripted expert ------------------------------------------------
    demo_payload = {"tasks": cfg.tasks, "episodes": cfg.demo_episodes, "seed": cfg.demo_seed, "image_size": cfg.image_size}
    demo_dir, demos = timed("demos", demo_payload, lambda d: collect_demos(
        cfg.tasks, cfg.demo_episodes, d / "demos.hdf5", seed=cfg.demo_seed, image_size=cfg.image_size))
    demo_file = str(demo_dir / "demos.hdf5")

    # 2. the spatial encoder, pretrained on simulator geometry ----------------------------------
    sp_cfg = config_lib.resolve(SpatialPretrainConfig, cfg.spatial_preset, cfg.spatial_overrides)
    sp_dir, spatial = timed("spatial", config_lib.to_dict(sp_cfg), lambda d: pretrain(sp_cfg, d))
    spatial_ckpt = spatial["checkpoint"]

    # 3. SFT with spatial token fusion -----------------------------------------------------------
    sft_over = [*cfg.sft_overrides, f"policy.spatial_checkpoint={spatial_ckpt}", f"policy.image_size={cfg.image_size}"]
    sft_cfg = config_lib.resolve(SFTConfig, cfg.sft_preset, sft_over)
    sft_dir, sft = timed("sft", {"cfg": config_lib.to_dict(sft_cfg), "demos": demo_payload},
                         lambda d: run_sft(sft_cfg, [demo_file], d))
    sft_ckpt = sft["checkpoint"]

    # 4. a short SA-VLA RL run (SCAN + dense reward) ---------------------------------------------
    rl_over = _overrides_with_tasks(cfg, cfg.rl_overrides, "rollout.tasks")
    rl_cfg = resolve_config(cfg.rl_preset, rl_over, Path("unused"), resume=False)
    rl_dir, rl = timed("rl", {"cfg": config_lib.to_dict(rl_cfg), "init": sft_ckpt},
                       lambda d: train_rl(rl_cfg, sft_ckpt, d / "run"))
    rl_ckpt = rl["checkpoint"]

    # 5. evaluation before and after RL, on disjoint perturbed episodes --------------------------
    results: dict[str, dict[str, Any]] = {}
    for name, ckpt in (("before", sft_ckpt), ("after", rl_ckpt)):
        ev_cfg = EvalConfig(
            checkpoint=ckpt, tasks=list(cfg.tasks), perturb=cfg.eval_perturb, samples_per_cell=cfg.eval_samples_per_cell,
            num_envs=cfg.eval_num_envs, image_size=cfg.image_size, videos=cfg.videos, out_dir="(stage)",
        )
        payload = {"eval": config_lib.to_dict(ev_cfg), "exclude": config_lib.to_dict(rl_cfg.rollout)}
        train_set = training_specs(rl_cfg.rollout)
        _, results[name] = timed(f"eval_{name}", payload, lambda d, c=ev_cfg: _eval_into(c, d, run_evaluation, train_set))

    report = write_report(root, cfg, {"held-out starts": results}, rl_dir / "run", stages, {"SFT checkpoint": sft_ckpt, "demos": f"{demos['saved']} scripted-expert episodes (expert success {100 * demos['success_rate']:.0f}%)", "spatial encoder": spatial_ckpt})
    return {
        "wall_s": round(time.time() - t0, 1),
        "report": str(report),
        "success_before": results["before"]["success_rate"],
        "success_after": results["after"]["success_rate"],
        "episodes_per_eval": results["after"]["episodes"],
    }


def _eval_into(ev_cfg: Any, folder: Path, run_evaluation: Any, exclude: list[Any]) -> dict[str, Any]:
    ev_cfg.out_dir = str(folder)
    summary = run_evaluation(ev_cfg, exclude=exclude)
    return {**summary, "out_dir": str(folder)}


def write_report(
    root: Path,
    cfg: QuickstartConfig,
    evals: dict[str, dict[str, Any]],
    rl_run: Path,
    stages: Stages,
    provenance: dict[str, Any],
) -> Path:
    """``report.md``: the paired before/after result in words and per cell, the RL curve, the dense
    reward of one episode, the same starts before and after RL, and the stage wall times.

    ``evals[set name]`` holds the ``before`` and ``after`` summaries of one evaluation set (each
    with its ``out_dir``), evaluated on the same episodes; an optional ``curve`` lists
    ``{"step", "success_rate"}`` evaluation points along the RL run.
    """
    from savla.eval import quickstart_report as qr
    from savla.eval.paired import PairedSet
    from savla.eval.summary import paired_sentence

    sets = {name: PairedSet.load(name, ev["before"]["out_dir"], ev["after"]["out_dir"]) for name, ev in evals.items()}
    lines = [
        "# savla quickstart report",
        "",
        f"Tasks: {', '.join(cfg.tasks)}. RL: {qr.rl_text(rl_run)}.",
        "",
        "## Result",
        "",
        *[f"- {paired_sentence(name, s.overall)}" for name, s in sets.items()],
        "",
        "## Policy",
        "",
        *qr.provenance_lines(provenance),
        "",
        *qr.tables_section(sets),
        "## RL learning curve",
        "",
        *qr.rl_curve_lines(rl_run, sets, {n: ev.get("curve") for n, ev in evals.items()}, root / "rl_curve.png"),
        "## Dense reward along one episode",
        "",
        *qr.phase_lines(rl_run, sets, cfg.tasks[0], root / "phases.png"),
        "## The same start before and after RL",
        "",
        *qr.media_section(sets, root, root / "media"),
        "## Stage wall times (s, when each stage was computed; reused ones are marked)",
        "",
        "| stage | s |",
        "|---|---|",
        *[f"| {k} | {v}{' (reused)' if k in stages.reused else ''} |" for k, v in stages.computed.items()],
        "",
    ]
    path = root / "report.md"
    path.write_text("\n".join(lines))
    summary = {"timings": stages.computed, "reused": stages.reused, "this_run_s": stages.timings, "provenance": provenance,
               "evals": {n: {**evals[n], "paired": s.to_dict()} for n, s in sets.items()}}
    (root / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    return path
