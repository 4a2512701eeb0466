"""``savla eval``: evaluate a checkpoint on an evaluation set, over seeds, and write the results.

Outputs in ``out_dir``: ``eval.json`` (every episode record + the summary), ``eval.md`` (tables by
family, family:level and task), and for the first episodes an mp4 and an 8-keyframe strip.
"""

from __future__ import annotations

import json
import logging
import re
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from savla import config as config_lib
from savla.envs import PERTURBATION_FAMILIES, SUITES, EnvConfig, episode_specs, list_tasks
from savla.envs.config import MAX_IMAGE_SIZE
from savla.envs.eval_sets import make_eval_set
from savla.errors import SavlaError
from savla.eval.evaluate import SeededODEActor
from savla.eval.media import keyframe_strip, write_video
from savla.eval.ray_eval import EngineConfig, episodes_runner
from savla.eval.summary import breakdown_table, ci_text, family_table, summarize
from savla.models.checkpoint import load_policy, read_env_config
from savla.rl.explore import ExplorationActor, read_exploration
from savla.utils.atomic import atomic_write_text
from savla.utils.device import check_device, resolve_device
from savla.utils.threads import torch_threads

log = logging.getLogger(__name__)

EvalNoise = Literal["ode", "policy"]


@dataclass
class EvalConfig:
    """What to evaluate and how much of it."""

    checkpoint: str = ""  # policy checkpoint folder (savla train sft / rl output)
    suite: str = "tabletop"  # env suite
    tasks: list[str] = field(default_factory=list)  # empty = every task of the suite
    perturb: str = "none,camera:1-5,robot_init:1-5"  # families and levels: "none", "camera:1-5", "layout:3"
    samples_per_cell: int = 2  # episodes per (task, family, level) per seed and sampling epoch
    epochs: int = 1  # non-repeating sampling epochs: each draws fresh samples of every cell
    seeds: list[int] = field(default_factory=lambda: [0])  # evaluation seeds (mean +- std over them)
    num_envs: int = 2  # parallel env workers (the camera resolution is the policy's own, from its checkpoint)
    max_steps: int | None = None  # episode step limit; None = the env default
    n_exec: int = 0  # actions of each chunk executed before the next decision; 0 = the checkpoint's own (at most its horizon)
    fast_render: bool = False  # LIBERO suites only: MSAA and reflections off (use the demos' setting)
    videos: int = 2  # episodes per seed saved as video + keyframe strip, spread over the set
    video_size: int | None = None  # tabletop: render the saved videos' agentview at this size (the policy still sees its own); None = the observation frames
    noise: EvalNoise = "ode"  # ode: the deterministic chain; policy: the chain sampled with the RL checkpoint's exploration noise (savla.rl.explore)
    torch_threads: int = 1  # policy threads while evaluating: outcomes depend on float summation order, so pinned (0 = the process's count)
    device: str = "auto"  # where the policy runs: auto (CUDA when available) | cpu | cuda | cuda:N
    eval_offset: int = 1000  # evaluation sets are drawn from seed + eval_offset, apart from training subsets
    out_dir: str = "runs/eval"
    engine: EngineConfig = field(default_factory=EngineConfig)  # local, or episodes fanned out over Ray workers (docs/scale_out.md)

    def __post_init__(self) -> None:
        if self.samples_per_cell < 1:
            raise ValueError("samples_per_cell must be >= 1")
        if self.epochs < 1:
            raise ValueError("epochs must be >= 1")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError("max_steps must be positive (or null)")
        if self.num_envs < 1:
            raise ValueError("num_envs must be >= 1")
        if self.n_exec < 0:
            raise ValueError("n_exec must be >= 0 (0 = the checkpoint's)")
        if not self.seeds:
            raise ValueError("seeds must name at least one seed")
        if self.torch_threads < 0:
            raise ValueError("torch_threads must be >= 0 (0 = the process's count)")
        if self.video_size is not None:
            if self.suite != "tabletop":
                raise ValueError("video_size applies to the tabletop suite only")
            if not 1 <= self.video_size <= MAX_IMAGE_SIZE:
                raise ValueError(f"video_size must be in 1..{MAX_IMAGE_SIZE} (or null)")
        if self.fast_render and self.suite == "tabletop":
            raise ValueError("fast_render applies to the LIBERO suites only")
        check_device(self.device)
        config_lib.check_choices(self)

        config_lib.check_choice("suite", self.suite, SUITES)
        parse_perturb_cells(self.perturb)


def eval_env(cfg: EvalConfig, policy: Any) -> EnvConfig:
    """The settings of every evaluation env: what the policy observes from its checkpoint (a policy
    passed without one: its own image size), the suite, step limit, renderer and video size from ``cfg``."""
    seen = read_env_config(cfg.checkpoint) if cfg.checkpoint else EnvConfig(image_size=int(policy.cfg.image_size))
    return seen.replace(suite=cfg.suite, max_steps=cfg.max_steps, fast_render=cfg.fast_render,
                        video_size=cfg.video_size if cfg.videos else None)


def parse_perturb_cells(text: str) -> list[tuple[str, int]]:
    """``"none,camera:1-5,robot_init:3"`` -> [("none", 0), ("camera", 1), ..., ("robot_init", 3)]."""
    cells: list[tuple[str, int]] = []
    for part in [p.strip() for p in text.split(",") if p.strip()]:
        if part == "none":
            cells.append(("none", 0))
            continue
        m = re.fullmatch(r"([a-z_]+):(\d)(?:-(\d))?", part)
        if not m:
            raise SavlaError(f"perturbation '{part}' must look like 'none', 'camera:3' or 'camera:1-5'")
        fam, lo, hi = m.group(1), int(m.group(2)), int(m.group(3) or m.group(2))
        if fam not in PERTURBATION_FAMILIES:
            raise SavlaError(f"unknown perturbation family '{fam}'; choose from {', '.join(PERTURBATION_FAMILIES)}")
        if not 1 <= lo <= hi <= 5:
            raise SavlaError(f"perturbation levels in '{part}' must be within 1-5")
        cells += [(fam, lvl) for lvl in range(lo, hi + 1)]
    if not cells:
        raise SavlaError("no perturbation cells given; use e.g. 'none,camera:1-5'")
    return cells


def build_eval_specs(cfg: EvalConfig, seed: int, exclude: Iterable[Any] = ()) -> list[Any]:
    """The evaluation episodes of one seed, minus any episode of ``exclude`` (a training subset).

    Its epochs one after another; see :func:`build_eval_epochs`.
    """
    return [s for epoch in build_eval_epochs(cfg, seed, exclude) for s in epoch]


def build_eval_epochs(cfg: EvalConfig, seed: int, exclude: Iterable[Any] = ()) -> list[list[Any]]:
    """The evaluation episodes of one seed per sampling epoch, minus any episode of ``exclude``.

    Evaluation sets are drawn from ``seed + eval_offset`` so they do not coincide with training
    subsets drawn from other seeds; ``exclude`` makes that a guarantee, not a likelihood. With
    ``epochs`` E each cell draws E * samples_per_cell distinct samples, ordered epoch by epoch
    (the whole set once, then again on fresh samples), so no episode repeats within a seed.
    """
    tasks = cfg.tasks or list_tasks(cfg.suite)
    banned = {(s.task, s.family, s.level, s.sample) for s in exclude}
    k = cfg.samples_per_cell
    if cfg.suite != "tabletop":  # LIBERO: a perturbed cell draws LIBERO-PLUS tasks; blocks of k * epochs per (task, cell)
        cells = [episode_specs(cfg.suite, list(cfg.tasks), parse_perturb_cells(cfg.perturb), k * cfg.epochs, seed + cfg.eval_offset)]
    else:
        cells = [
            make_eval_set(tasks, [fam], [max(lvl, 1)], k * cfg.epochs, seed=seed + cfg.eval_offset)
            for fam, lvl in parse_perturb_cells(cfg.perturb)
        ]  # each: tasks x (k * epochs) samples, task-major
    per_task = k * cfg.epochs
    epochs = [
        [cell[t * per_task + e * k + j] for cell in cells for t in range(len(cell) // per_task) for j in range(k)]
        for e in range(cfg.epochs)
    ]
    kept = [[s for s in epoch if (s.task, s.family, s.level, s.sample) not in banned] for epoch in epochs]
    dropped = sum(map(len, epochs)) - sum(map(len, kept))
    if dropped:
        log.info("dropped %d evaluation episodes that are in the training subset", dropped)
    return kept


def video_episodes(n: int, k: int) -> list[int]:
    """``k`` episode indices spread evenly over a set of ``n`` (so videos cover several cells)."""
    if n <= 0 or k <= 0:
        return []
    return sorted({int(i) for i in np.linspace(0, n - 1, num=min(k, n)).round()})


def run_evaluation(
    cfg: EvalConfig,
    policy: Any | None = None,
    exclude: Iterable[Any] = (),
    specs: Sequence[Any] | None = None,
    title: str | None = None,
    noise_run: str | Path = "",
) -> dict[str, Any]:
    """Evaluate ``policy`` (or the checkpoint in ``cfg``) and write ``eval.json`` / ``eval.md``.

    ``exclude``: episode specs that must not be evaluated (e.g. the RL few-shot training subset).
    ``specs``: evaluate exactly these episodes for every seed instead of the config's set (e.g.
    the few-shot training subset itself); ``cfg.perturb`` then only names the table's families.
    ``noise_run``: with ``noise=policy`` on a checkpoint without a noise head (the SFT policy an RL
    run started from), sample with the noise that RL run started with (its curve's first point).
    """
    exclude = list(exclude)
    if policy is None:
        policy = load_policy(cfg.checkpoint, device=resolve_device(cfg.device))
    if cfg.n_exec:  # a policy passed in is set to it too
        policy.set_n_exec(cfg.n_exec)

    act, exploration, noise_info = _actor(cfg, policy, noise_run)

    cells = parse_perturb_cells(cfg.perturb) if specs is None else [(str(getattr(s, "family", "none")), 0) for s in specs]
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    records_by_seed: dict[int, list[dict[str, Any]]] = {}
    t0 = time.time()
    env = eval_env(cfg, policy)
    for seed in cfg.seeds:
        epochs = build_eval_epochs(cfg, seed, exclude) if specs is None else [list(specs)]
        seed_specs = [s for epoch in epochs for s in epoch]
        epoch_of = [e for e, epoch in enumerate(epochs) for _ in epoch]
        torch.manual_seed(seed)  # the flow's initial noise: with the pinned thread count a seed replays its evaluation exactly
        picked = video_episodes(len(seed_specs), cfg.videos)
        with torch_threads(cfg.torch_threads):
            records = episodes_runner(cfg.engine, policy, exploration)(
                act,
                seed_specs,
                n_exec=policy.cfg.n_exec,
                num_envs=cfg.num_envs,
                seed=seed * 100_003,
                record_episodes=picked,
                env=env,
            )
        for i in picked:
            rec = records[i]
            if rec.frames:
                stem = out / "videos" / f"seed{seed}_{i:02d}_{rec.task}_{rec.family}{rec.level}_{'ok' if rec.success else 'fail'}"
                write_video(rec.frames, stem.with_suffix(".mp4"))
                keyframe_strip(rec.frames, stem.with_suffix(".png"))
        records_by_seed[seed] = [dict(r.to_dict(), epoch=e) for r, e in zip(records, epoch_of, strict=True)]
    summary = summarize(records_by_seed)
    summary["wall_s"] = round(time.time() - t0, 1)
    summary["noise"] = noise_info
    families = list(dict.fromkeys(f for f, _ in cells))
    heading = title or f"Evaluation of `{cfg.checkpoint or 'policy'}`"
    md = (
        f"# {heading}\n\n"
        f"{summary['episodes']} episodes over seeds {cfg.seeds} ({cfg.epochs} sampling epoch(s)); success % mean ± std over seeds; "
        f"overall 95% CI over episodes (Wilson) {ci_text(summary.get('ci95'))}%.\n\n"
        f"Chain: {_noise_text(noise_info)}.\n\n"
        + family_table({"policy": summary}, families)
        + "\n## By family and level\n\n" + breakdown_table(summary, "levels")
        + "\n## By task\n\n" + breakdown_table(summary, "tasks")
    )
    atomic_write_text(out / "eval.md", md)
    atomic_write_text(out / "eval.json", json.dumps({"summary": summary, "episodes": records_by_seed}, indent=1, default=_json_default))
    return summary


def _actor(cfg: EvalConfig, policy: Any, noise_run: str | Path) -> tuple[Any, Any, dict[str, Any]]:
    """(act for :func:`evaluate`, the exploration Ray workers rebuild it from, its eval.json entry)."""
    if cfg.noise == "ode":
        if noise_run:
            raise ValueError("noise_run applies to noise=policy only")
        return SeededODEActor(policy).act, None, {"mode": "ode"}
    if not cfg.checkpoint:
        raise SavlaError("noise=policy needs checkpoint=DIR (its RL noise head and run config)")

    exploration = read_exploration(cfg.checkpoint, policy, noise_run)
    return ExplorationActor(policy, exploration).act, exploration, exploration.describe()


def _noise_text(info: dict[str, Any]) -> str:
    if info["mode"] == "ode":
        return "deterministic ODE (`noise=ode`), x_1 of each episode seeded by its env seed"
    return (f"sampled with the RL exploration noise (`noise=policy`): {info['noise']}, training step {info['train_step']}, "
            f"{info['stochastic_steps']} step(s) stochastic, from {info['source']}; each episode's noise seeded by its env seed")


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.integer, np.floating, np.bool_)):
        return o.item()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")
