"""``savla experiment NAME``: run an experiment's arms over its seeds and write its report.

Stages (each cached by its config in ``stage_root``, shared by all experiments, see
:mod:`savla.experiments.cache`): demos -> spatial encoder -> SFT policies (skipped when
``sft_checkpoint`` / ``fused_sft_checkpoint`` name existing ones) -> one RL run per RL arm and
seed -> evaluations (final zero-shot; with ``curve_every`` every saved RL checkpoint, zero-shot
and, with ``few_shot_eval``, on the RL training subset). Every arm is evaluated on the same
episodes for a seed, none of them from any arm's training subset. The final evaluations run the
chain ``eval.noise`` names; curve points are evaluated both ways on the same episodes: the
deterministic ODE (``zero_shot``, ``few_shot``) and the chain sampled with the run's own
exploration noise (``zero_shot_noisy``, ``few_shot_noisy``; step 0 is the SFT policy with the
noise the run started with), since RL improves the sampled policy and the ODE may lag it.

The run folder gets ``results.json`` (every episode record and curve point behind the report, so
``savla report`` can rebuild it from the folder alone), then the report itself.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import os
import platform
import time
from pathlib import Path
from typing import Any

from savla import config as config_lib
from savla.data.collect import collect_demos, collect_start_demos
from savla.errors import SavlaError
from savla.eval.paired import perturbation_text
from savla.eval.report import build_experiment_report
from savla.eval.runner import EvalConfig, run_evaluation
from savla.eval.stats import paired_by_group, paired_comparison
from savla.experiments.cache import StageCall, Stages, config_hash
from savla.experiments.config import ArmConfig, ExperimentConfig, rl_config, sft_class, spatial_class
from savla.models.checkpoint import read_policy_config
from savla.models.spatial.source import file_sha256
from savla.rl.checkpoint import latest_checkpoint
from savla.rl.trainer import train_rl, training_specs
from savla.train.sft import run_sft
from savla.train.spatial import pretrain
from savla.utils.atomic import atomic_write_text
from savla.utils.run_dir import read_metrics

log = logging.getLogger(__name__)

RESULTS_FILE = "results.json"


POLICY_FILES = ("model.safetensors", "config.json", "norm_stats.json")
"""What a policy's behaviour depends on in its folder, with everything under ``spatial/`` (its encoder)."""


def checkpoint_id(path: str | Path) -> dict[str, Any]:
    """A checkpoint's identity in a stage payload: the content hash of the files the policy loads.

    Content, not path or time, so a copied or moved checkpoint is the same input (a copy of a run
    folder reuses its evaluations) and one rewritten in place with other weights is a new one."""
    p = Path(path)
    if not (p / "model.safetensors").is_file():
        raise SavlaError(f"'{p}' is not a policy checkpoint folder (no model.safetensors); pass a checkpoints/final folder")
    files = [p / name for name in POLICY_FILES if (p / name).is_file()]
    files += sorted(f for f in (p / "spatial").rglob("*") if f.is_file()) if (p / "spatial").is_dir() else []
    digest = hashlib.sha256()
    for f in files:
        digest.update(f"{f.relative_to(p)}\0{file_sha256(f)}\n".encode())
    return {"sha256": digest.hexdigest()}


# ----------------------------------------------------------------------------- SFT policies
def check_sft_checkpoint(path: str, kind: str) -> None:
    """A given checkpoint must be what its key says (fusion on for ``fused``), or the table would lie."""
    pc = read_policy_config(path)
    fused = pc.fusion in ("on", True)
    key = "fused_sft_checkpoint" if kind == "fused" else "sft_checkpoint"
    if fused != (kind == "fused"):
        raise SavlaError(f"{key}='{path}' is a policy with fusion {'on' if fused else 'off'}; "
                         f"pass a fusion-{'on' if kind == 'fused' else 'off'} checkpoint")
    checkpoint_id(path)


def sft_demo_payload(cfg: ExperimentConfig) -> dict[str, Any]:
    """What the SFT demos' stage is keyed by: clean demos keep the key they always had; with
    ``run.demo_noise`` on, its settings are part of it."""
    payload: dict[str, Any] = {"tasks": cfg.run.tasks, "episodes": cfg.run.demo_episodes, "seed": cfg.demo_seed,
                               "image_size": cfg.image_size}
    if cfg.run.demo_noise.active:
        payload["noise"] = config_lib.cache_dict(cfg.run.demo_noise)
    return payload


def sft_policies(cfg: ExperimentConfig, stages: Stages, seed: int | None = None) -> dict[str, str]:
    """The checkpoint of each SFT policy the arms need (``plain`` / ``fused``): given, or trained here
    (with ``seed``: trained with that SFT seed, for ``run.sft_per_seed``)."""
    needed = sorted({a.policy for a in cfg.arms})
    given = {"plain": cfg.sft_checkpoint, "fused": cfg.fused_sft_checkpoint}
    out = {k: given[k] for k in needed if given[k]}
    for kind, path in out.items():
        check_sft_checkpoint(path, kind)
    missing = [k for k in needed if k not in out]
    if not missing:
        return out
    tasks = list(cfg.run.tasks) or None
    demo_payload = sft_demo_payload(cfg)
    demo_dir, _ = stages("demos", "demos", demo_payload, lambda d: collect_demos(
        tasks, cfg.run.demo_episodes, d / "demos.hdf5", seed=cfg.demo_seed, image_size=cfg.image_size,
        noise=cfg.run.demo_noise))
    demo_file = str(demo_dir / "demos.hdf5")
    for kind in missing:
        sft_cfg = sft_config(cfg, kind, spatial_encoder(cfg, stages) if kind == "fused" else "", seed)

        def train(d: Path, c: Any = sft_cfg) -> dict[str, Any]:
            resume = (d / "checkpoints" / "last" / "train_state.pt").is_file()  # an interrupted stage goes on
            return run_sft(c, [demo_file], d, resume=resume)

        _, res = stages("sft", f"sft_{kind}", {"cfg": config_lib.cache_dict(sft_cfg), "demos": demo_payload}, train)
        out[kind] = res["checkpoint"]
    return out


def sft_config(cfg: ExperimentConfig, kind: str, spatial_checkpoint: str, seed: int | None = None) -> Any:
    """The SFTConfig of the ``plain`` or ``fused`` policy: its preset <- the scale's ``sft`` <- the
    experiment's image size and the fusion switch (with the spatial encoder when fused) <- ``seed``
    as the SFT seed, when given."""
    policy: dict[str, Any] = {"image_size": cfg.image_size, "fusion": "on" if kind == "fused" else "off"}
    if kind == "fused":
        policy["spatial_checkpoint"] = spatial_checkpoint
    fixed: dict[str, Any] = {"policy": policy} if seed is None else {"policy": policy, "seed": seed}
    return config_lib.resolve(sft_class(), cfg.fused_sft_preset if kind == "fused" else cfg.sft_preset,
                              diffs=[cfg.run.sft, fixed])


def spatial_config(cfg: ExperimentConfig) -> Any:
    """The SpatialPretrainConfig of the encoder pretrained here: ``run.spatial_preset`` <- ``run.spatial``."""
    return config_lib.resolve(spatial_class(), cfg.run.spatial_preset, diffs=[cfg.run.spatial])


def spatial_encoder(cfg: ExperimentConfig, stages: Stages) -> str:
    """The spatial-encoder checkpoint for a fused SFT: given, or pretrained (cached) here."""
    if cfg.spatial_checkpoint:
        return cfg.spatial_checkpoint
    sp_cfg = spatial_config(cfg)
    _, res = stages("spatial", "spatial", config_lib.cache_dict(sp_cfg), lambda d: pretrain(sp_cfg, d))
    return str(res["checkpoint"])


# ----------------------------------------------------------------------------- RL and evaluation
def excluded_specs(cfg: ExperimentConfig) -> list[Any]:
    """Union of every arm's RL training subset: no evaluation episode may come from any of them."""
    seen: dict[tuple[Any, ...], Any] = {}
    for arm in cfg.arms:
        for seed in cfg.run.seeds:
            for s in training_specs(rl_config(cfg, arm, seed).rollout):
                seen.setdefault((s.task, s.family, s.level, s.sample), s)
    return list(seen.values())


def _eval_cfg(cfg: ExperimentConfig, checkpoint: str, seed: int, perturb: str, videos: int, noise: str = "ode") -> Any:
    ev = cfg.run.eval
    return EvalConfig(
        checkpoint=checkpoint, tasks=list(cfg.run.tasks), perturb=perturb, samples_per_cell=ev.samples_per_cell,
        epochs=ev.epochs, seeds=[seed], num_envs=ev.num_envs, max_steps=ev.max_steps, n_exec=ev.n_exec,
        videos=videos, noise=noise, out_dir="(stage)",
    )


def specs_key(specs: list[Any]) -> str:
    """Cache key of a list of episodes: what each one plays, its pinned start included."""
    def one(s: Any) -> tuple[Any, ...]:
        pinned = getattr(s, "env_seed", None)
        return (s.task, s.family, s.level, s.sample) + (() if pinned is None else (int(pinned),))

    return config_hash(sorted(one(s) for s in specs))


def eval_call(
    cfg: ExperimentConfig,
    checkpoint: str,
    seed: int,
    *,
    exclude: list[Any],
    perturb: str,
    videos: int = 0,
    specs: list[Any] | None = None,
    label: str = "eval",
    noise: str = "ode",
    noise_run: str = "",
) -> StageCall:
    """The cached evaluation stage of a checkpoint for one seed.

    ``noise``: ``ode`` or ``policy`` (see :class:`savla.eval.runner.EvalConfig`); ``noise_run``: the RL
    run whose starting noise samples a checkpoint without a noise head (the SFT policy)."""
    ev_cfg = _eval_cfg(cfg, checkpoint, seed, perturb, videos, noise)
    payload = {
        "eval": config_lib.cache_dict(ev_cfg), "policy": checkpoint_id(checkpoint),
        "exclude": specs_key(exclude), "specs": specs_key(specs) if specs is not None else None,
    }
    if noise_run:  # only then, so the keys of every other evaluation stay as they were
        payload["noise_run"] = str(Path(noise_run).resolve())
    return StageCall("eval", label, payload, functools.partial(evaluate_into, ev_cfg, exclude=exclude, specs=specs, noise_run=noise_run))


def evaluate_into(ev_cfg: Any, folder: Path, *, exclude: list[Any], specs: list[Any] | None, noise_run: str = "") -> dict[str, Any]:
    """An evaluation stage's work: ``ev_cfg`` played into the stage ``folder``; its summary and folder."""
    summary = run_evaluation(dataclasses.replace(ev_cfg, out_dir=str(folder)), exclude=exclude, specs=specs, noise_run=noise_run)
    return {**summary, "out_dir": str(folder)}


def _played(stages: Stages, call: StageCall, seed: int) -> dict[str, Any]:
    """Run (or look up) one evaluation stage; its folder and the seed's episode records."""
    folder, _ = stages(call.stage, call.label, call.payload, call.fn)
    records = json.loads((folder / "eval.json").read_text())["episodes"]
    return {"dir": str(folder), "records": records[str(seed)]}


def play_side_by_side(cfg: ExperimentConfig, stages: Stages, calls: list[StageCall]) -> None:
    """Play evaluations that do not wait on each other ``eval.workers`` at a time, each in its own
    process (each pins one torch thread, so the outcomes are those of playing them in turn); reading
    them afterwards (:func:`_played`) finds them finished."""
    stages.side_by_side(calls, cfg.run.eval.workers)


def _rl_checkpoints(run_dir: Path) -> list[tuple[int, str]]:
    """(iteration, folder) of every saved RL checkpoint, oldest first."""
    out = []
    for p in sorted((run_dir / "checkpoints").glob("iter_*")):
        if (p / "model.safetensors").is_file():
            out.append((int(p.name.split("_")[1]), str(p)))
    return out


def train_curve(run_dir: Path) -> list[dict[str, Any]]:
    """The RL run's per-iteration rollout metrics (success rate, return) from metrics.jsonl."""
    keep = ("rollout/success_rate", "rollout/start_success_rate", "rollout/return_mean", "rollout/episodes")
    return [{"step": r["step"], **{k: r[k] for k in keep if k in r}} for r in read_metrics(run_dir)]


def rl_demo_files(cfg: ExperimentConfig, stages: Stages, rl_cfg: Any = None) -> list[str]:
    """The demo files of ``run.rl_demo_perturb`` (one cached stage per cell), for ``rl.demo_loss``.

    ``rl_cfg`` (the arm's RL config) names the training starts ``rl_demo_from: training_starts`` plays."""
    if cfg.run.rl_demo_from == "training_starts":
        return _training_start_demo_files(cfg, stages, rl_cfg)
    tasks = list(cfg.run.tasks) or None
    files = []
    for i, cell in enumerate(cfg.run.rl_demo_perturb):
        seed = cfg.demo_seed + 100_000 * (i + 1)  # other resets than the unperturbed SFT demos'
        payload = {"tasks": cfg.run.tasks, "episodes": cfg.run.rl_demo_episodes, "seed": seed, "image_size": cfg.image_size,
                   "perturb": cell}
        d, _ = stages("demos", f"rl_demos_{cell}", payload, lambda d, c=cell, s=seed: collect_demos(
            tasks, cfg.run.rl_demo_episodes, d / "demos.hdf5", perturb=c, seed=s, image_size=cfg.image_size))
        files.append(str(d / "demos.hdf5"))
    return files


def _training_start_demo_files(cfg: ExperimentConfig, stages: Stages, rl_cfg: Any) -> list[str]:
    """One demo file per ``rl_demo_perturb`` cell: the expert from each of its RL training starts, at each fraction."""
    if rl_cfg is None:
        raise SavlaError("rl_demo_from=training_starts needs the RL arm's config (its training starts)")
    if not rl_cfg.rollout.pin_starts:
        raise SavlaError("rl_demo_from=training_starts needs pinned training starts (rollout.pin_starts=true)")
    starts = training_specs(rl_cfg.rollout)
    files = []
    for cell in cfg.run.rl_demo_perturb:
        own = [s for s in starts if s.perturb == cell]
        if not own:
            raise SavlaError(f"rl_demo_perturb names {cell}, but no RL training start is of that cell "
                             f"(rollout.perturb: {', '.join(rl_cfg.rollout.perturb)})")
        played = [s if f >= 1.0 else dataclasses.replace(s, scale=round(f, 6)) for f in cfg.run.rl_demo_fractions for s in own]
        payload = {"from": "training_starts", "image_size": cfg.image_size,
                   "starts": [[s.task, s.family, s.level, s.sample, s.env_seed, s.scale] for s in played]}
        d, _ = stages("demos", f"rl_demos_{cell}", payload, lambda d, p=played: collect_start_demos(
            p, d / "demos.hdf5", image_size=cfg.image_size))
        files.append(str(d / "demos.hdf5"))
    return files


def run_arm_seed(
    cfg: ExperimentConfig, stages: Stages, arm: ArmConfig, seed: int, init: str, exclude: list[Any]
) -> dict[str, Any]:
    """Train (if an RL arm) and evaluate one arm for one seed."""
    ev = cfg.run.eval
    out: dict[str, Any] = {"init": init}
    final = init
    run_dir = ""
    if arm.rl_preset:
        rl_cfg = rl_config(cfg, arm, seed)
        if cfg.run.rl_demo_perturb and rl_cfg.demo_loss.enabled:  # the cells' expert demos, collected once
            rl_cfg.demo_loss.demos = [*rl_cfg.demo_loss.demos, *rl_demo_files(cfg, stages, rl_cfg)]

        def train(d: Path, c: Any = rl_cfg) -> dict[str, Any]:
            resume = latest_checkpoint(d / "run" / "checkpoints") is not None  # an interrupted stage goes on
            return train_rl(c, None if resume else init, d / "run", resume=resume)

        rl_dir, rl = stages("rl", f"rl:{arm.name}", {"cfg": config_lib.cache_dict(rl_cfg), "init": checkpoint_id(init)}, train)
        final = str(rl["checkpoint"])
        run_dir = str(rl_dir / "run")
        out["rl_run"] = run_dir
        out["train_curve"] = train_curve(rl_dir / "run")
        if cfg.run.curve_every:
            train_set = training_specs(rl_cfg.rollout) * ev.few_shot_repeats
            points = [(0, init), *_rl_checkpoints(rl_dir / "run")]
            curve = [(step, _curve_calls(cfg, ckpt, seed, step, exclude, ev.curve_perturb or ev.perturb, train_set, run_dir))
                     for step, ckpt in points]
            play_side_by_side(cfg, stages, [c for _, calls in curve for c in calls.values()])
            out["eval_curve"] = [{"step": step, **{k: _rate(_played(stages, c, seed)["records"]) for k, c in calls.items()}}
                                 for step, calls in curve]
    finals = _final_calls(cfg, arm, seed, init, final, run_dir, exclude)
    play_side_by_side(cfg, stages, list(finals.values()))
    played = {k: _played(stages, c, seed) for k, c in finals.items()}
    out.update(checkpoint=final, zero_shot_dir=played["zero_shot"]["dir"], eval_noise=ev.noise)
    out.update({k: p["records"] for k, p in played.items()})  # zero_shot (+ zero_shot_before, few_shot, few_shot_before)
    return out


def _curve_calls(cfg: ExperimentConfig, ckpt: str, seed: int, step: int, exclude: list[Any], perturb: str,
                 train_set: list[Any], run_dir: str) -> dict[str, StageCall]:
    """The evaluations of one RL curve point by the key it fills: both chains on the same episodes,
    ``zero_shot`` (held-out) and with ``few_shot_eval`` ``few_shot`` (the training starts); ``_noisy``:
    the chain sampled with the run's noise (the SFT policy at step 0: with the noise the run started with)."""
    ev = cfg.run.eval
    calls = {}
    for noise, suffix in (("ode", ""), ("policy", "_noisy"))[: 2 if ev.curve_noisy else 1]:
        kw: dict[str, Any] = {"perturb": perturb, "label": "eval_curve", "noise": noise,
                              "noise_run": run_dir if noise == "policy" and step == 0 else ""}
        calls["zero_shot" + suffix] = eval_call(cfg, ckpt, seed, exclude=exclude, **kw)
        if cfg.run.few_shot_eval:
            calls["few_shot" + suffix] = eval_call(cfg, ckpt, seed, exclude=[], specs=train_set, **kw)
    return calls


def _final_calls(cfg: ExperimentConfig, arm: ArmConfig, seed: int, init: str, final: str, run_dir: str,
                 exclude: list[Any]) -> dict[str, StageCall]:
    """The final evaluations of one arm and seed by the key they fill: ``zero_shot``; for an RL arm
    also the SFT policy on the very same episodes (``zero_shot_before``, the pairs of the before/after
    test, with the same chain kind) and with ``few_shot_eval`` both on the training starts."""
    ev = cfg.run.eval
    calls = {"zero_shot": eval_call(cfg, final, seed, exclude=exclude, perturb=ev.perturb, videos=ev.videos, label="eval_final",
                                    noise=ev.noise)}
    if not arm.rl_preset:
        return calls
    before_noise = {"noise": ev.noise, "noise_run": run_dir if ev.noise == "policy" else ""}
    calls["zero_shot_before"] = eval_call(cfg, init, seed, exclude=exclude, perturb=ev.perturb, label="eval_final", **before_noise)
    if cfg.run.few_shot_eval:
        # the same payload as the curve's last point (its cells only name the table's families): reused
        perturb = (ev.curve_perturb or ev.perturb) if cfg.run.curve_every else ev.perturb
        specs = training_specs(rl_config(cfg, arm, seed).rollout) * ev.few_shot_repeats
        calls["few_shot"] = eval_call(cfg, final, seed, exclude=[], perturb=perturb, specs=specs, label="eval_final", noise=ev.noise)
        calls["few_shot_before"] = eval_call(cfg, init, seed, exclude=[], perturb=perturb, specs=specs, label="eval_final", **before_noise)
    return calls


def before_after(arms: list[dict[str, Any]]) -> dict[str, Any]:
    """Per RL arm, SFT vs RL on the same episodes (pooled over seeds): rates, 95% intervals, the
    paired sign test; zero-shot (held-out episodes) and, where evaluated, few-shot (training starts)."""
    out: dict[str, Any] = {}
    for arm in arms:
        if not arm["rl_preset"]:
            continue
        seeds = list(arm["seeds"].values())
        entry: dict[str, Any] = {}
        for which in ("zero_shot", "few_shot"):
            if all(f"{which}_before" in r for r in seeds):
                before = [rec for r in seeds for rec in r[f"{which}_before"]]
                after = [rec for r in seeds for rec in r[which]]
                entry[which] = paired_comparison(before, after).to_dict()
                # per training cell (few-shot: none, camera:3, ...) or per perturbation family (zero-shot)
                if which == "few_shot":
                    before, after = ([dict(r, cell=perturbation_text(r)) for r in recs] for recs in (before, after))
                by = paired_by_group(before, after, "cell" if which == "few_shot" else "family")
                entry[f"{which}_by_cell"] = {str(k): c.to_dict() for k, c in by.items()}
        out[arm["name"]] = entry
    return out


def against_first_arm(arms: list[dict[str, Any]], families: list[str]) -> dict[str, Any]:
    """Every later arm against the first on the same zero-shot episodes (pooled over seeds): rates,
    95% intervals and the paired sign test, over all episodes and per table family. ``before`` is
    the first arm (e.g. the plain SFT policy of Table 1), ``after`` the arm named."""
    if len(arms) < 2:
        return {}
    base = [rec for r in arms[0]["seeds"].values() for rec in r["zero_shot"]]
    out: dict[str, Any] = {}
    for arm in arms[1:]:
        other = [rec for r in arm["seeds"].values() for rec in r["zero_shot"]]
        by_family = paired_by_group(base, other, "family")
        out[arm["name"]] = {"all": paired_comparison(base, other).to_dict(),
                            **{fam: by_family[fam].to_dict() for fam in families if fam in by_family}}
    return out


def _rate(records: list[dict[str, Any]]) -> dict[str, Any]:
    n = len(records)
    k = sum(bool(r["success"]) for r in records)
    return {"successes": k, "episodes": n, "success_rate": k / n if n else float("nan")}


# ----------------------------------------------------------------------------- the experiment
def machine() -> dict[str, Any]:
    """Where the numbers were measured."""
    info: dict[str, Any] = {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version()}
    try:
        info["load_avg"] = [round(v, 2) for v in os.getloadavg()]
    except OSError:
        pass
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        names = [ln.split(":", 1)[1].strip() for ln in cpuinfo.read_text().splitlines() if ln.startswith("model name")]
        if names:
            info["cpu"] = names[0]
    return info


def run_experiment(cfg: ExperimentConfig, command: str = "") -> dict[str, Any]:
    """Run (or reuse) every stage, write ``results.json`` and the report; returns the closing summary."""
    t0 = time.time()
    folder = cfg.folder
    folder.mkdir(parents=True, exist_ok=True)
    config_lib.save(cfg, folder / "config.yaml")
    stages = Stages(Path(cfg.stage_root), reuse=cfg.reuse)
    try:
        return _run_stages(cfg, stages, command, t0, folder)
    finally:
        stages.close()


def _run_stages(cfg: ExperimentConfig, stages: Stages, command: str, t0: float, folder: Path) -> dict[str, Any]:
    """:func:`run_experiment`'s stages, in order (``stages`` closed by the caller)."""
    start_machine = machine()
    if cfg.run.sft_per_seed:  # the training-seed axis: every seed has SFT policies of its own
        policies = {seed: sft_policies(cfg, stages, seed) for seed in cfg.run.seeds}
    else:
        shared = sft_policies(cfg, stages)
        policies = {seed: shared for seed in cfg.run.seeds}
    exclude = excluded_specs(cfg)
    play_side_by_side(cfg, stages, [c for arm in cfg.arms if not arm.rl_preset for seed in cfg.run.seeds  # nothing to train first
                                    for c in _final_calls(cfg, arm, seed, policies[seed][arm.policy], policies[seed][arm.policy], "",
                                                          exclude).values()])
    arms: list[dict[str, Any]] = []
    for arm in cfg.arms:
        seeds = {str(seed): run_arm_seed(cfg, stages, arm, seed, policies[seed][arm.policy], exclude) for seed in cfg.run.seeds}
        first = policies[cfg.run.seeds[0]][arm.policy]
        arms.append({"name": arm.name, "policy": arm.policy, "sft_checkpoint": first,
                     "sft_checkpoints": {str(seed): policies[seed][arm.policy] for seed in cfg.run.seeds},
                     "rl_preset": arm.rl_preset, "rl": arm.rl, "seeds": seeds})
    results = {
        "experiment": cfg.name, "title": cfg.title or cfg.name, "description": cfg.description, "scale": cfg.scale,
        "command": command, "families": cfg.table_families, "eval": config_lib.to_dict(cfg.run.eval),
        "seeds": cfg.run.seeds, "excluded_training_episodes": len(exclude), "arms": arms,
        "machine": {"start": start_machine, "end": machine()}, "timings": stages.timings, "computed_s": stages.computed,
        "wall_s": round(time.time() - t0, 1),
    }
    results["before_after"] = before_after(arms)
    results["against_first_arm"] = against_first_arm(arms, cfg.table_families)
    atomic_write_text(folder / RESULTS_FILE, json.dumps(results, indent=1, default=str))
    report = build_experiment_report(folder)
    summary = json.loads((folder / "report.json").read_text())
    closing: dict[str, Any] = {
        "experiment": cfg.name, "scale": cfg.scale, "wall_s": results["wall_s"], "report": str(report),
        "success": {a["name"]: a["zero_shot"]["success_rate"] for a in summary["arms"]},
        "zero_shot_episodes": {a["name"]: a["zero_shot"]["episodes"] for a in summary["arms"]},
    }
    if results["before_after"]:  # the first RL arm's paired result up front: few-shot where measured, else zero-shot
        first = next(iter(results["before_after"].values()))
        main = first.get("few_shot") or first.get("zero_shot") or {}
        closing.update({k: main[k] for k in ("success_before", "success_after", "episodes", "p_value") if k in main})
        closing["before_after"] = results["before_after"]
    if results["against_first_arm"]:
        closing["against_first_arm"] = results["against_first_arm"]
    return closing
