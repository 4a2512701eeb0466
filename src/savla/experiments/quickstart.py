"""The main job: the SA-VLA method end to end on the built-in tabletop suite, in minutes.

A fused SFT policy (the one shipped in ``assets/quickstart/policy``, or with ``--from-scratch``:
collect demos -> pretrain the spatial encoder -> SFT with fusion -> that encoder distilled to depth 2
and swapped in) -> SA-VLA RL (SCAN noise on the
last denoising step + dense phase reward) on pinned starts -> the SFT and the RL policy evaluated
on the very same episodes (the training starts, several plays each, and held-out starts of the same
cells) -> a report (paired before/after tables, RL curve, dense reward of one episode, the
same starts before and after RL). Every stage is cached by its config
(:mod:`savla.experiments.cache`), so a second run reuses what it can.

The shipped policy is the project's own: the fused SFT policy of this module's from-scratch path
(``savla quickstart --from-scratch --export-policy DIR``), its spatial encoder then distilled to
depth 2 on the same demos (``savla train spatial-distill ... --export-policy assets/quickstart/policy``,
what the from-scratch path now does itself); ``PROVENANCE.json`` beside it records both commands,
configs, seeds, the demos' content hash and the hash of every file, checked before it is used.
"""

from __future__ import annotations

import functools
import json
import logging
import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from savla import config as config_lib
from savla.data.collect import collect_demos
from savla.errors import SavlaError
from savla.eval import quickstart_report as qr
from savla.eval.paired import PairedSet
from savla.eval.runner import EvalConfig
from savla.eval.stats import paired_comparison
from savla.eval.summary import paired_sentence
from savla.experiments.cache import REUSE_MODES, Reuse, StageCall, Stages
from savla.experiments.config import distill_class, rl_class, sft_class, spatial_class
from savla.experiments.pipeline import checkpoint_id, evaluate_into
from savla.models.spatial.source import file_sha256
from savla.rl.checkpoint import latest_checkpoint
from savla.rl.trainer import train_rl, training_specs
from savla.train.sft import run_sft
from savla.train.spatial import pretrain
from savla.train.spatial_distill import SpatialDistillConfig, distill
from savla.utils.code_version import code_version

log = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parents[3]
PROVENANCE = "PROVENANCE.json"


@dataclass
class QuickstartConfig:
    """Sizes of each stage; the defaults fit the main job in about 10 minutes on 2 CPU cores."""

    out_dir: str = "runs/quickstart"  # report and stage folders go here
    reuse: Reuse = "same_code"
    """Which finished stages a rerun takes: ``same_code`` (those computed by this code; one computed by other
    code is computed again and its old folder kept beside it) or ``any_code`` (every stage whose config and
    inputs match, e.g. after an edit known not to change results). ``savla.experiments.cache``."""
    tasks: list[str] = field(default_factory=lambda: ["left-cube-plate", "right-cube-tray", "between-cube-plate", "can-left-plate"])
    image_size: int = 64
    sft_policy: str = "assets/quickstart/policy"
    """SFT policy RL starts from: a folder with PROVENANCE.json (relative paths: from the working
    directory, else from the repository); empty = train it here (``--from-scratch``)."""
    demo_episodes: int = 240  # from scratch: scripted-expert episodes, spread evenly over the tasks
    demo_seed: int = 0
    spatial_preset: str = "configs/spatial/quick.yaml"
    spatial: dict[str, Any] = config_lib.diff_field(spatial_class)
    """From scratch: diff over ``spatial_preset`` (a SpatialPretrainConfig mapping, e.g. ``spatial.steps=2``)."""
    sft_preset: str = "configs/sft/fusion.yaml"
    sft: dict[str, Any] = config_lib.diff_field(sft_class, lambda: {
        "steps": 3000, "stop_after": 1000, "warmup_steps": 200, "val_every": 500, "ckpt_every": 500, "final_eval_episodes": 0,
    })
    """From scratch: diff over ``sft_preset`` (an SFTConfig mapping): a fused SFT run stopped at a third of its
    schedule, a policy that solves some starts, not all."""
    distill_spatial: bool = True
    """From scratch: distil the SFT policy's depth-4 spatial encoder to depth 2 on the demo frames and swap it
    in before RL (``savla train spatial-distill``), as the shipped policy was made; ``--export-policy`` then
    exports that policy. An RL decision costs about 30% less (docs/results/performance.md). False: RL starts
    from the SFT policy as it is."""
    distill_preset: str = "configs/spatial_distill/default.yaml"
    distill: dict[str, Any] = config_lib.diff_field(distill_class)
    """From scratch: diff over ``distill_preset`` (a SpatialDistillConfig mapping, e.g. ``distill.steps=200``)."""
    rl_preset: str = "configs/rl/scan_dense.yaml"
    rl: dict[str, Any] = config_lib.diff_field(rl_class, lambda: {
        "iterations": 30, "rollout": {"num_envs": 48, "max_steps": 100}, "engine": {"overlap_update": True},
        "ppo": {"update_epochs": 8},
    })
    """Diff over ``rl_preset`` (an RLConfig mapping, e.g. ``rl.iterations=35``): 30 iterations of 48 envs x 100 steps
    with the preset's KL-adaptive step, each update beside the next rollout (its lag handled by the proximal
    ratio; about 16-17 s per iteration on 2 quiet AMD EPYC AVX2 cores; docs/results/performance.md), and 8 PPO epochs
    per update instead of the preset's 4. Measured on the AVX2 kind (docs/results/rl.md): from the shipped policy
    +30.6 / +22.2 / +31.9 points at 30 iterations in RL seeds 0 / 1 / 2 (+29.2 / +31.2 / +29.9 at 35), from scratch
    +22.9 / +25.0 / +22.9 (+16.7 / +27.8 / +22.2 at 35): the same mean, every seed above +20, and about 100 s less.
    A YAML preset's ``rl`` merges into this diff key by key (configs/quickstart/long_rl.yaml and rl_480.yaml set
    their own length and 4 epochs, as their recipes were measured)."""
    n_exec: int = 0
    """Actions of each chunk executed before the next decision, in RL and in both evaluations alike;
    0 = the SFT checkpoint's own (5 of 8). All 8 make a third fewer decisions and the RL stage about a
    quarter cheaper, but RL gained less in the measured run (+16.7 against +26.4: docs/results/rl.md)."""
    rl_checkpoint: str = "last"
    """The RL policy evaluated "after": ``last`` (the run's last checkpoint), ``best`` (its best one by the
    training plays of each checkpoint's window of iterations, ``rollout/start_success_rate``; never by an
    evaluation) or a kept checkpoint by name, e.g. ``iter_000240`` (a finished quickstart run again with it
    reuses its RL stage and evaluates that checkpoint)."""
    rl_perturb: list[str] = field(default_factory=lambda: ["none"])  # training cells of the RL starts
    train_starts: int = 12  # pinned RL starts per task and cell
    plays: int = 3  # evaluation plays of every training start (each with its own flow noise)
    heldout_starts: int = 6  # held-out starts per task and cell, evaluated once each
    eval_num_envs: int = 4
    eval_max_steps: int = 100
    eval_workers: int = 2
    """Evaluations played side by side, each in its own process on one torch thread (the outcomes of
    playing them in turn; the four evaluations 1.3x faster on 2 cores); 1 = in turn, in this process."""
    videos: int = 6
    """Episodes recorded per evaluation (the same starts before and after, spread evenly over the set); the
    report shows up to three per set, those RL changed first (`savla.eval.quickstart_report.shown_pairs`)."""
    video_size: int = 192  # recorded episodes' agentview rendered at this size for the report (the policy sees image_size)

    def __post_init__(self) -> None:
        config_lib.check_diffs(self)
        config_lib.check_choice("reuse", self.reuse, REUSE_MODES)
        if self.demo_episodes < len(self.tasks):
            raise ValueError("demo_episodes must give every task at least one episode")
        if not self.tasks:
            raise ValueError("tasks must name at least one task")
        for name in ("train_starts", "plays", "heldout_starts", "eval_num_envs", "eval_max_steps", "eval_workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.videos < 0:
            raise ValueError("videos must be >= 0")
        if self.n_exec < 0:
            raise ValueError("n_exec must be >= 0 (0 = the policy checkpoint's)")
        if not self.rl_perturb:
            raise ValueError("rl_perturb must name at least one cell (e.g. [none])")
        if not re.fullmatch(r"last|best|iter_\d{6}", self.rl_checkpoint):
            raise ValueError(f"rl_checkpoint must be last, best or a checkpoint name like iter_000240, got {self.rl_checkpoint!r}")
        config_lib.check_choices(self)


# ----------------------------------------------------------------------------- stage configs
def spatial_config(cfg: QuickstartConfig) -> Any:
    """The spatial encoder's SpatialPretrainConfig: ``spatial_preset`` <- ``spatial``."""
    return config_lib.resolve(spatial_class(), cfg.spatial_preset, diffs=[cfg.spatial])


def sft_config(cfg: QuickstartConfig, spatial_checkpoint: str) -> Any:
    """The fused SFT policy's SFTConfig: ``sft_preset`` <- ``sft`` <- fusion on over the given encoder."""
    policy = {"fusion": "on", "spatial_checkpoint": spatial_checkpoint, "image_size": cfg.image_size}
    return config_lib.resolve(sft_class(), cfg.sft_preset, diffs=[cfg.sft, {"policy": policy}])


def distill_config(cfg: QuickstartConfig, policy: str, demos: str) -> SpatialDistillConfig:
    """The distillation's SpatialDistillConfig: ``distill_preset`` <- ``distill`` <- the SFT policy and its demos."""
    return config_lib.resolve(SpatialDistillConfig, cfg.distill_preset, diffs=[cfg.distill, {"checkpoint": policy, "demos": demos}])


def rl_config(cfg: QuickstartConfig) -> Any:
    """The RLConfig: ``rl_preset`` <- the pinned starts <- ``rl`` (the image size is the policy's own)."""
    rollout = {"tasks": list(cfg.tasks), "perturb": list(cfg.rl_perturb), "train_subset": cfg.train_starts, "n_exec": cfg.n_exec}
    return config_lib.resolve(rl_class(), cfg.rl_preset, diffs=[{"rollout": rollout}, cfg.rl])


def eval_config(cfg: QuickstartConfig, checkpoint: str, samples: int) -> EvalConfig:
    """One evaluation arm's EvalConfig (the stage fills in ``out_dir``): every arm plays alike."""
    return EvalConfig(
        checkpoint=checkpoint, tasks=list(cfg.tasks), perturb=",".join(cfg.rl_perturb), samples_per_cell=samples,
        num_envs=cfg.eval_num_envs, max_steps=cfg.eval_max_steps, n_exec=cfg.n_exec, videos=cfg.videos,
        video_size=cfg.video_size, out_dir="(stage)",
    )


# ----------------------------------------------------------------------------- the SFT policy
def file_hashes(folder: Path) -> dict[str, str]:
    """sha256 of every file under ``folder`` (but the provenance record), by relative path."""
    out = {}
    for f in sorted(p for p in folder.rglob("*") if p.is_file() and p.name != PROVENANCE):
        out[str(f.relative_to(folder))] = file_sha256(f)
    return out


def resolve_policy_dir(path: str) -> Path:
    """A policy folder given relative to the working directory, else to the repository."""
    p = Path(path)
    if p.is_dir() or p.is_absolute():
        return p
    return REPO_ROOT / p


def shipped_policy(path: str) -> tuple[str, dict[str, Any]]:
    """The shipped SFT policy and its provenance, after checking every file against its hash."""
    folder = resolve_policy_dir(path)
    record = folder / PROVENANCE
    if not record.is_file():
        raise SavlaError(f"no SFT policy at '{folder}' (no {PROVENANCE}); run `savla quickstart --from-scratch` to train one")
    prov = json.loads(record.read_text())
    if file_hashes(folder) != prov.get("files"):
        raise SavlaError(f"the policy files in '{folder}' do not match their hashes in {PROVENANCE}; restore them "
                         "(git checkout assets/) or rebuild with `savla quickstart --from-scratch --export-policy DIR`")
    return str(folder), prov


def trained_policy(cfg: QuickstartConfig, stages: Stages) -> tuple[str, dict[str, Any]]:
    """demos -> spatial encoder -> fused SFT, each a cached stage; returns the checkpoint and its provenance."""
    demo_payload = {"tasks": cfg.tasks, "episodes": cfg.demo_episodes, "seed": cfg.demo_seed, "image_size": cfg.image_size}
    demo_dir, demos = stages("demos", "demos", demo_payload, lambda d: collect_demos(
        cfg.tasks, cfg.demo_episodes, d / "demos.hdf5", seed=cfg.demo_seed, image_size=cfg.image_size))
    demo_file = demo_dir / "demos.hdf5"
    sp_cfg = spatial_config(cfg)
    _, spatial = stages("spatial", "spatial", config_lib.cache_dict(sp_cfg), lambda d: pretrain(sp_cfg, d))
    sft_cfg = sft_config(cfg, str(spatial["checkpoint"]))
    _, sft = stages("sft", "sft", {"cfg": config_lib.cache_dict(sft_cfg), "demos": demo_payload},
                    lambda d: run_sft(sft_cfg, [str(demo_file)], d))
    prov = {
        "produced_by": "savla quickstart --from-scratch",
        "code": source_revision(),
        "code_fingerprint": code_version(),  # the package's modules (savla.utils.code_version), where git is not at hand
        "quickstart": config_lib.to_dict(cfg),
        "sft": config_lib.to_dict(sft_cfg),
        "spatial": config_lib.to_dict(sp_cfg),
        "seed": sft_cfg.seed,
        "demos": {**demo_payload, "sha256": file_sha256(demo_file),
                  "expert_success_rate": demos.get("success_rate")},
        "spatial_encoder": {k: spatial.get(k) for k in ("abs_rel", "abs_rel_baseline") if k in spatial},
        "sft_result": {k: sft.get(k) for k in ("final_loss", "val_loss", "steps") if k in sft},
    }
    if not cfg.distill_spatial:
        return str(sft["checkpoint"]), prov
    d_cfg = distill_config(cfg, str(sft["checkpoint"]), str(demo_file))
    _, distilled = stages("distill", "distill", {"cfg": config_lib.cache_dict(d_cfg), "sft": checkpoint_id(str(sft["checkpoint"]))},
                          lambda d: distill(d_cfg, d))
    prov["distill"] = config_lib.to_dict(d_cfg)
    prov["distill_result"] = {k: distilled.get(k) for k in DISTILL_KEYS if k in distilled}
    return str(distilled["policy"]), prov


DISTILL_KEYS = ("token_rel_mse", "token_rel_mse_init", "token_cosine", "action_rmse", "action_rel_rmse")


def distill_provenance(cfg: SpatialDistillConfig, result: dict[str, Any]) -> dict[str, Any]:
    """The PROVENANCE record of a policy whose spatial encoder ``savla train spatial-distill`` replaced:
    the distillation (config, seed, demos' hash, agreement) and the teacher policy's own record."""
    teacher = Path(cfg.checkpoint)
    record = teacher / PROVENANCE
    return {
        "produced_by": "savla train spatial-distill",
        "code": source_revision(),
        "code_fingerprint": code_version(),
        "distill": config_lib.to_dict(cfg),
        "seed": cfg.seed,
        "demos": {"path": cfg.demos, "sha256": file_sha256(Path(cfg.demos))},
        "distill_result": {k: result.get(k) for k in DISTILL_KEYS if k in result},
        "teacher": {"files": file_hashes(teacher), "provenance": json.loads(record.read_text()) if record.is_file() else None},
    }


def source_revision() -> str:
    """The git commit of the code that trains (with ``+dirty`` for uncommitted changes), or ``unknown``."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=10, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO_ROOT, capture_output=True,
                               text=True, timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def export_policy(checkpoint: str, dest: str | Path, provenance: dict[str, Any], command: str) -> Path:
    """Copy a self-contained SFT checkpoint to ``dest`` with its provenance and file hashes."""
    dest = Path(dest)
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(checkpoint, dest, ignore=shutil.ignore_patterns("train_state.pt"))
    record = {**provenance, "command": command, "files": file_hashes(dest)}
    (dest / PROVENANCE).write_text(json.dumps(record, indent=1, default=str))
    return dest


# ----------------------------------------------------------------------------- the main job
def run_quickstart(cfg: QuickstartConfig, export: str | Path | None = None) -> dict[str, Any]:
    """Run (or reuse) every stage and write ``OUT/report.md``; returns the closing summary."""
    t0 = time.time()
    root = Path(cfg.out_dir)
    root.mkdir(parents=True, exist_ok=True)
    config_lib.save(cfg, root / "config.yaml")
    stages = Stages(root / "stages", reuse=cfg.reuse)  # a reused stage reports the wall time it was computed in
    try:
        return _run_stages(cfg, stages, root, export, t0)
    finally:
        stages.close()


def _run_stages(cfg: QuickstartConfig, stages: Stages, root: Path, export: str | Path | None, t0: float) -> dict[str, Any]:
    """:func:`run_quickstart`'s stages, in order (``stages`` closed by the caller)."""

    # 1. the fused SFT policy: shipped (hash-checked) or trained here ---------------------------
    if cfg.sft_policy and export is None:
        sft_ckpt, provenance = shipped_policy(cfg.sft_policy)
    else:
        sft_ckpt, provenance = trained_policy(cfg, stages)
        if export is not None:
            exported = export_policy(sft_ckpt, export, provenance, "savla " + " ".join(sys.argv[1:]))
            log.info("exported the SFT policy to %s", exported)

    # 2. SA-VLA RL (SCAN + dense reward, fused policy) on pinned starts -------------------------
    rl_cfg = rl_config(cfg)
    rl_dir, rl = stages("rl", "rl", {"cfg": config_lib.cache_dict(rl_cfg), "init": checkpoint_id(sft_ckpt)},
                        lambda d: _train_or_resume(rl_cfg, sft_ckpt, d / "run"))
    rl_ckpt = chosen_rl_checkpoint(rl, cfg.rl_checkpoint)

    # 3. both policies on the very same episodes ------------------------------------------------
    train_set = training_specs(rl_cfg.rollout)
    sets: dict[str, dict[str, Any]] = {
        "training starts": {"specs": train_set * cfg.plays, "exclude": [], "samples": cfg.train_starts},
        "held-out starts": {"specs": None, "exclude": train_set, "samples": cfg.heldout_starts},
    }
    calls, keys = [], []
    for set_name, spec in sets.items():
        for arm, ckpt in (("before", sft_ckpt), ("after", rl_ckpt)):
            ev_cfg = eval_config(cfg, ckpt, spec["samples"])
            payload = {"eval": config_lib.cache_dict(ev_cfg), "policy": checkpoint_id(ckpt), "set": set_name,
                       "rl": config_lib.cache_dict(rl_cfg.rollout)}
            stage = f"eval_{set_name.split()[0].replace('-', '')}_{arm}"
            calls.append(StageCall(stage, stage, payload, functools.partial(evaluate_into, ev_cfg, exclude=spec["exclude"], specs=spec["specs"])))
            keys.append((set_name, arm))
    evals: dict[str, dict[str, Any]] = {name: {} for name in sets}
    for (set_name, arm), (_, result) in zip(keys, stages.side_by_side(calls, cfg.eval_workers), strict=True):
        evals[set_name][arm] = result
    for set_name in sets:
        records = {arm: json.loads((Path(evals[set_name][arm]["out_dir"]) / "eval.json").read_text())["episodes"]["0"]
                   for arm in ("before", "after")}
        evals[set_name]["paired"] = paired_comparison(records["before"], records["after"]).to_dict()

    shown = {k: provenance[k] for k in ("command", "produced_by", "seed", "demos", "spatial_encoder", "sft_result", "distill_result")
             if k in provenance}
    report = write_report(root, cfg, evals, rl_dir / "run", stages, {"checkpoint": sft_ckpt, **shown})
    main = evals["training starts"]["paired"]
    return {
        "wall_s": round(time.time() - t0, 1),
        "report": str(report),
        **main,
        "gain": main["success_after"] - main["success_before"],
        "held_out": evals["held-out starts"]["paired"],
        "policy": sft_ckpt,
    }


def _train_or_resume(rl_cfg: Any, sft_ckpt: str, run: Path) -> dict[str, Any]:
    """The RL stage: a run interrupted before it finished (killed, machine lost) goes on from its
    newest checkpoint when the quickstart is started again, instead of starting over."""
    if latest_checkpoint(run / "checkpoints") is not None:
        log.info("resuming the interrupted RL stage from %s", run)
        return train_rl(rl_cfg, None, run, resume=True)
    return train_rl(rl_cfg, sft_ckpt, run)


def chosen_rl_checkpoint(rl: dict[str, Any], which: str) -> str:
    """The RL stage's checkpoint that ``rl_checkpoint`` names (``last``, ``best`` or ``iter_NNNNNN``)."""
    if which == "last":
        return str(rl["checkpoint"])
    if which.startswith("iter_"):
        folder = Path(rl["checkpoint"]).parent
        if not (folder / which).is_dir():
            kept = sorted(p.name for p in folder.glob("iter_*") if p.is_dir())
            raise SavlaError(f"the RL stage keeps no checkpoint '{which}' (kept: {', '.join(kept) or 'none'}); "
                             "pick one of those, or rl_checkpoint=last / best")
        log.info("evaluating the RL checkpoint %s", which)
        return str(folder / which)
    if not rl.get("best_checkpoint"):
        raise SavlaError("this RL stage records no best checkpoint (computed by an older savla); delete its folder "
                         "under OUT/stages/rl to rerun it, or set rl_checkpoint=last")
    log.info("evaluating the best RL checkpoint: iteration %s (training-play success %s)",
             rl.get("best_iteration"), rl.get("best_play_success"))
    return str(rl["best_checkpoint"])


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
