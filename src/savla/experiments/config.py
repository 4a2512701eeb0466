"""The typed schema of ``configs/experiments/*.yaml``: arms, seeds, evaluation sets, two scales.

An experiment file names its arms (which SFT policy each starts from, which RL preset and diff it
runs, or none for an SFT-only row) and holds a ``scales`` mapping: the sizes of the run at
``quick`` (CPU minutes) and ``full`` (the method's protocol). Resolving picks one scale into
``run``, then applies ``key=value`` overrides (``run.rl.iterations=2``,
``fused_sft_checkpoint=runs/sft/fusion_300/checkpoints/final``). The diffs over the RL, SFT and
spatial presets are nested mappings (``rl: {iterations: 20, rollout: {num_envs: 48}}``) checked
against RLConfig, SFTConfig and SpatialPretrainConfig at load. Every key is checked: a typo is a
one-line error, never silently ignored.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from savla import config as config_lib
from savla.envs import PERTURBATION_FAMILIES
from savla.envs.experts import ActionNoise
from savla.envs.perturbations import SCALABLE_FAMILIES
from savla.errors import SavlaError
from savla.eval.runner import parse_perturb_cells
from savla.experiments.cache import REUSE_MODES, Reuse
from savla.rl.config import RLConfig
from savla.train.sft import SFTConfig
from savla.train.spatial import SpatialPretrainConfig
from savla.train.spatial_distill import SpatialDistillConfig

EXPERIMENTS_DIR = Path("configs/experiments")
SCALES = ("smoke", "quick", "full")  # every committed experiment defines all three


# The configs the diffs apply to, imported only when a diff is checked (they pull in torch).
def rl_class() -> type:
    return RLConfig


def sft_class() -> type:
    return SFTConfig


def spatial_class() -> type:
    return SpatialPretrainConfig


def distill_class() -> type:
    return SpatialDistillConfig


@dataclass
class ArmConfig:
    """One row of the experiment's table (and one curve of its plots)."""

    name: str = ""
    """Row label, e.g. ``SA-VLA (SCAN + DR + fusion)``."""
    policy: Literal["plain", "fused"] = "fused"
    """The SFT policy the arm starts from: ``plain`` (fusion off) or ``fused`` (spatial token fusion)."""
    rl_preset: str = ""
    """RL preset (``configs/rl/*.yaml``); empty = no RL, the SFT policy itself is evaluated."""
    rl: dict[str, Any] = config_lib.diff_field(rl_class)
    """This arm's diff over its RL preset (an RLConfig mapping), applied after the scale's ``rl``."""

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("every arm needs a name (its row label)")
        config_lib.check_choices(self)
        config_lib.check_diffs(self)


@dataclass
class EvalSizes:
    """How much evaluation one checkpoint gets at this scale."""

    perturb: str = "camera:1-5,robot_init:1-5"
    """Zero-shot cells (held-out perturbed samples, never the RL training subset)."""
    samples_per_cell: int = 1
    """Episodes per (task, family, level) cell per sampling epoch."""
    epochs: int = 1
    """Non-repeating sampling epochs: each draws fresh samples of every cell."""
    num_envs: int = 2
    """Parallel evaluation workers."""
    workers: int = 2
    """Evaluations that do not wait on each other (an arm's before and after, the SFT arms of every
    seed, an RL curve's points) played this many at a time, each in its own process on one torch
    thread: the outcomes of playing them in turn, in less wall time on 2 cores; 1 = in turn."""
    max_steps: int | None = None
    """Episode step limit (None = the env default)."""
    n_exec: int = 0
    """Actions of each chunk executed before the next decision in every evaluation; 0 = each
    checkpoint's own (an RL checkpoint records its ``rollout.n_exec``, an SFT one its policy's):
    set it beside ``rl.rollout.n_exec`` so that the before and after arms play alike."""
    videos: int = 1
    """Episodes per seed saved as a video and an 8-keyframe strip."""
    curve_perturb: str = ""
    """Zero-shot cells of the intermediate checkpoints' evaluations (empty = ``perturb``)."""
    few_shot_repeats: int = 1
    """Plays of every RL training-subset episode in a few-shot evaluation, each with its own flow
    noise (a pinned start is the same scene each time): one play per start gives a 0/1 outcome
    that a last-bit change can flip, repeats estimate each start's success rate."""
    noise: Literal["ode", "policy"] = "ode"
    """Chain of the final evaluations: ``ode`` (deterministic) or ``policy`` (sampled with each RL
    run's exploration noise; every arm needs an RL preset)."""
    curve_noisy: bool = True
    """RL curves: evaluate every checkpoint with both chains on the same episodes (False: the
    deterministic chain only, half the evaluation time)."""

    def __post_init__(self) -> None:
        config_lib.check_choices(self)
        if self.n_exec < 0:
            raise ValueError("eval.n_exec must be >= 0 (0 = each checkpoint's own)")
        for cells in (self.perturb, self.curve_perturb):
            if cells:
                parse_perturb_cells(cells)
        if min(self.samples_per_cell, self.epochs, self.num_envs, self.few_shot_repeats, self.workers) < 1:
            raise ValueError("eval samples_per_cell, epochs, num_envs, few_shot_repeats and workers must be >= 1")
        if self.videos < 0:
            raise ValueError("eval videos must be >= 0")


@dataclass
class ScaleConfig:
    """The sizes of one scale; every arm of the experiment runs at them."""

    seeds: list[int] = field(default_factory=lambda: [0])
    """RL seeds (one RL run per arm and seed); also the evaluation seeds (mean +- std over them)."""
    tasks: list[str] = field(default_factory=list)
    """Tasks of demos, RL training and evaluation; empty = every task of the suite."""
    demo_episodes: int = 120
    """Scripted-expert demos collected when an SFT policy has to be trained here."""
    spatial_preset: str = "configs/spatial/default.yaml"
    """Spatial-encoder preset, when the encoder has to be pretrained here."""
    spatial: dict[str, Any] = config_lib.diff_field(spatial_class)
    """Diff over ``spatial_preset`` (a SpatialPretrainConfig mapping: ``{steps: 2, data: {train_samples: 8}}``)."""
    sft: dict[str, Any] = config_lib.diff_field(sft_class)
    """Diff over the SFT presets (an SFTConfig mapping) when an SFT policy has to be trained here."""
    rl: dict[str, Any] = config_lib.diff_field(rl_class)
    """Diff applied to every RL arm (an RLConfig mapping: ``{iterations: 8, rollout: {num_envs: 4}}``)."""
    rl_demo_perturb: list[str] = field(default_factory=list)
    """Cells (``family:level``, e.g. ``robot_init:3``) whose scripted-expert demos feed the RL arms'
    behaviour-cloning term (``rl.demo_loss``, on when its ``coef`` > 0): one demo file per cell,
    collected here as a cached stage; empty = no such demos."""
    rl_demo_episodes: int = 0
    """Expert episodes collected per ``rl_demo_perturb`` cell (balanced over the tasks); ``rl_demo_from: samples`` only."""
    rl_demo_from: Literal["samples", "training_starts"] = "samples"
    """samples: ``rl_demo_episodes`` expert demos of other perturbation samples of each
    ``rl_demo_perturb`` cell; training_starts: one expert demo from each RL training start of those
    cells (its pinned scene and sample) at each of ``rl_demo_fractions`` of its offset, so the demos
    add no sample from outside the few-shot subset and the zero-shot sets stay unseen."""
    rl_demo_fractions: list[float] = field(default_factory=lambda: [1.0])
    """training_starts: the fractions of each start's offset the expert plays it at (one demo each;
    below 1 only for ``camera`` / ``robot_init`` cells), e.g. ``[0.25, 0.5, 0.75, 1.0]`` to follow a
    ``rollout.curriculum`` from a quarter of the offset."""
    demo_noise: ActionNoise = field(default_factory=ActionNoise)
    """Executed-action noise of the SFT demos' expert, with its own actions as the labels (corrective
    demos for starts off the expert's path; :class:`savla.envs.experts.ActionNoise`); off by default."""
    sft_per_seed: bool = False
    """Train the SFT policies once per seed, each with that seed as its SFT seed (training seeds, as
    Table 1 needs), instead of once for every seed (then the seeds are RL and evaluation seeds only)."""
    curve_every: int = 0
    """Evaluate RL checkpoints every this many iterations (0 = only the final policy)."""
    few_shot_eval: bool = False
    """Also evaluate every checkpoint on the RL training subset (few-shot, rq2)."""
    eval: EvalSizes = field(default_factory=EvalSizes)

    def __post_init__(self) -> None:
        config_lib.check_diffs(self)
        if not self.seeds:
            raise ValueError("seeds must name at least one seed")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct, got {self.seeds}")
        if self.curve_every < 0 or self.demo_episodes < 1:
            raise ValueError("curve_every must be >= 0 and demo_episodes >= 1")
        for cell in self.rl_demo_perturb:
            parse_perturb_cells(cell)
        if self.rl_demo_from not in ("samples", "training_starts"):
            raise ValueError(f"rl_demo_from must be samples or training_starts, got {self.rl_demo_from!r}")
        if self.rl_demo_from == "samples":
            if bool(self.rl_demo_perturb) != (self.rl_demo_episodes > 0):
                raise ValueError("rl_demo_perturb and rl_demo_episodes go together: name the cells and how many demos each")
        else:
            if not self.rl_demo_perturb or self.rl_demo_episodes:
                raise ValueError("rl_demo_from=training_starts takes rl_demo_perturb (the cells) and rl_demo_fractions, "
                                 "not rl_demo_episodes (one demo per start and fraction)")
            if not self.rl_demo_fractions or any(not 0.0 < f <= 1.0 for f in self.rl_demo_fractions):
                raise ValueError(f"rl_demo_fractions must be in (0, 1], got {self.rl_demo_fractions}")
            if min(self.rl_demo_fractions) < 1.0:
                fixed = [c for c in self.rl_demo_perturb if c.split(":")[0] not in SCALABLE_FAMILIES]
                if fixed:
                    raise ValueError(f"rl_demo_fractions below 1 scale camera / robot_init cells only, not {fixed[0]}")


@dataclass
class ExperimentConfig:
    """One experiment at one scale, as resolved from its YAML file and the command line."""

    name: str = ""
    """The experiment's name (the YAML file's stem)."""
    title: str = ""
    """Heading of the report."""
    description: str = ""
    """What the experiment asks, shown at the top of the report."""
    scale: str = "quick"
    """Which entry of the file's ``scales`` ``run`` holds."""
    out_dir: str = ""
    """Run folder (report, results.json); empty = ``runs/experiments/<name>/<scale>``."""
    stage_root: str = "runs/experiments/stages"
    """Cached stages, shared by every experiment so demos, encoders, SFT and RL runs are reused."""
    reuse: Reuse = "same_code"
    """Which finished stages count: ``same_code`` (computed by this code; others are computed again, their
    old folders kept) or ``any_code`` (any whose config and inputs match). ``savla.experiments.cache``."""
    image_size: int = 64
    """Camera resolution of the demos and of the SFT policies trained here (RL and evaluation play
    each policy at its own, recorded in its checkpoint)."""
    demo_seed: int = 0
    spatial_checkpoint: str = ""
    """An existing spatial encoder for the fused SFT (empty = pretrain one with ``run.spatial_preset``)."""
    sft_preset: str = "configs/sft/default.yaml"
    """Preset of the plain SFT policy (fusion off)."""
    fused_sft_preset: str = "configs/sft/fusion.yaml"
    """Preset of the fused SFT policy (spatial token fusion on)."""
    sft_checkpoint: str = ""
    """An existing plain SFT checkpoint to start from instead of training one."""
    fused_sft_checkpoint: str = ""
    """An existing fused SFT checkpoint to start from instead of training one."""
    table_families: list[str] = field(default_factory=lambda: ["camera", "robot_init"])
    """Columns of the main table (a Total column follows)."""
    arms: list[ArmConfig] = field(default_factory=list)
    run: ScaleConfig = field(default_factory=ScaleConfig)

    def __post_init__(self) -> None:
        if not self.arms:
            raise ValueError("an experiment needs at least one arm")
        config_lib.check_choice("reuse", self.reuse, REUSE_MODES)
        names = [a.name for a in self.arms]
        if len(set(names)) != len(names):
            raise ValueError(f"arm names must be distinct, got {names}")
        for fam in self.table_families:
            config_lib.check_choice("table_families entries", fam, ("none", *PERTURBATION_FAMILIES))
        plain = [a.name for a in self.arms if not a.rl_preset]
        if self.run.sft_per_seed and (self.sft_checkpoint or self.fused_sft_checkpoint):
            raise ValueError("run.sft_per_seed trains an SFT policy per seed; it cannot start from a given "
                             "sft_checkpoint / fused_sft_checkpoint (drop one of the two)")
        if self.run.eval.noise == "policy" and plain:
            raise ValueError(f"run.eval.noise=policy samples each RL run's noise, but arm '{plain[0]}' has no rl_preset "
                             "(an SFT policy has no exploration noise); use noise=ode")

    @property
    def folder(self) -> Path:
        return Path(self.out_dir or f"runs/experiments/{self.name}/{self.scale}")


def experiment_path(name: str) -> Path:
    """``NAME`` -> ``configs/experiments/NAME.yaml``; a path to a YAML file is taken as is."""
    p = Path(name)
    if p.suffix in (".yaml", ".yml"):
        return p
    path = EXPERIMENTS_DIR / f"{name}.yaml"
    if not path.is_file():
        known = sorted(q.stem for q in EXPERIMENTS_DIR.glob("*.yaml")) if EXPERIMENTS_DIR.is_dir() else []
        raise SavlaError(f"no experiment '{name}'; choose from {', '.join(known) or '(none found in configs/experiments)'}")
    return path


def read_scales(data: dict[str, Any], where: str) -> dict[str, ScaleConfig]:
    """Validate every scale of a file (not only the chosen one), so a typo in ``full`` fails at once."""
    raw = data.get("scales")
    if not isinstance(raw, dict) or not raw:
        raise SavlaError(f"{where} needs a 'scales' mapping (quick: ..., full: ...)")
    out: dict[str, ScaleConfig] = {}
    for name, body in raw.items():
        if not isinstance(body, dict):
            raise SavlaError(f"{where}: scale '{name}' must be a mapping")
        out[str(name)] = config_lib.from_dict(ScaleConfig, body, prefix=f"scales.{name}.")
    return out


def load_experiment(name: str, scale: str = "quick", overrides: list[str] | None = None) -> ExperimentConfig:
    """defaults <- the experiment's YAML (its ``scales[scale]`` as ``run``) <- ``key=value`` overrides."""
    path = experiment_path(name)
    data = config_lib.load_yaml(path)
    scales = read_scales(data, str(path))
    if scale not in scales:
        raise SavlaError(f"experiment '{path.stem}' has no scale '{scale}'; choose from {', '.join(scales)}")
    body = {k: v for k, v in data.items() if k != "scales"}
    if "run" in body:
        raise SavlaError(f"{path}: put sizes under 'scales', not 'run' (run is the chosen scale)")
    extra = config_lib.parse_overrides(list(overrides or []))
    for key in ("scale", "scales", "name"):
        if key in extra:
            raise SavlaError(f"'{key}' cannot be overridden; pick the scale with --scale and the experiment by NAME")
    merged = {"name": path.stem, **body, "scale": scale, "run": config_lib.to_dict(scales[scale])}
    merged = config_lib._merge(merged, extra)
    cfg = config_lib.from_dict(ExperimentConfig, merged)
    for arm in cfg.arms:  # a value its RL config rejects fails now, not after the SFT stages
        if arm.rl_preset:
            rl_config(cfg, arm, cfg.run.seeds[0])
    return cfg


def rl_config(cfg: ExperimentConfig, arm: ArmConfig, seed: int) -> Any:
    """The RLConfig of one arm and seed: defaults <- preset <- what the experiment fixes (tasks,
    seed) <- the scale's ``rl`` <- the arm's ``rl`` <- the curve's checkpoint cadence. (The image
    size is the policy's own, from its checkpoint.)"""
    fixed: dict[str, Any] = {"seed": seed, "tensorboard": False}
    if cfg.run.tasks:
        fixed["rollout"] = {"tasks": list(cfg.run.tasks)}
    curve = {"checkpoint_every": cfg.run.curve_every, "keep_checkpoints": 100000} if cfg.run.curve_every else {}
    return config_lib.resolve(rl_class(), arm.rl_preset or None, diffs=[fixed, cfg.run.rl, arm.rl, curve])
