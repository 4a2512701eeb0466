"""Every config dataclass: enum-like fields reject unknown values naming the choices, every field is
read by some code (a field nobody reads is a switch that silently does nothing), and every YAML
preset under configs/ resolves."""

from __future__ import annotations

import collections
import dataclasses
import importlib
import inspect
import pkgutil
import re
import typing
from pathlib import Path

import pytest

import savla
from savla import config as config_lib
from savla.errors import SavlaError

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "savla"


def _config_classes() -> tuple[list[type], dict[type, set[type]]]:
    """Dataclasses named ``*Config`` in the package, and every dataclass their fields hold (sections
    such as ``RewardSection``); with each one's containing classes."""
    roots = []
    for info in pkgutil.walk_packages(savla.__path__, "savla."):
        try:
            mod = importlib.import_module(info.name)
        except SavlaError:  # a backend that needs its own venv (savla.models.pi05's lerobot parts); its configs import alone
            if not info.name.startswith("savla.models.pi05."):
                raise
            continue
        roots += [o for n, o in vars(mod).items()
                  if isinstance(o, type) and dataclasses.is_dataclass(o) and o.__module__ == mod.__name__ and n.endswith("Config")]
    parents: dict[type, set[type]] = collections.defaultdict(set)
    seen: list[type] = []

    def walk(cls: type) -> None:
        if cls in seen:
            return
        seen.append(cls)
        for tp in typing.get_type_hints(cls).values():
            for arg in (tp, *typing.get_args(tp)):
                if dataclasses.is_dataclass(arg):
                    parents[arg].add(cls)
                    walk(arg)

    for cls in roots:
        walk(cls)
    return sorted(seen, key=lambda c: (c.__module__, c.__name__)), parents


CLASSES, PARENTS = _config_classes()
BY_NAME = {c.__name__: c for c in CLASSES}


def _build(cls: type, **changes: object) -> object:
    """An instance of ``cls`` from its defaults (plus what a class cannot do without)."""
    required: dict[str, dict[str, object]] = {
        "ArmConfig": {"name": "a"},
        "ExperimentConfig": {"arms": [BY_NAME["ArmConfig"](name="a", rl_preset="x.yaml")]},
    }
    return cls(**{**required.get(cls.__name__, {}), **changes})


def test_the_walk_finds_the_run_configs_and_their_sections():
    names = set(BY_NAME)
    assert {"EvalConfig", "RLConfig", "RewardSection", "NoiseConfig", "PPOConfig", "RolloutConfig", "SFTConfig",
            "PolicyConfig", "SpatialPretrainConfig", "ExperimentConfig", "EvalSizes", "ScaleConfig", "QuickstartConfig"} <= names


# ----------------------------------------------------------------------------- choices
def _suites() -> tuple[str, ...]:
    from savla.envs import SUITES

    return SUITES


# Enum-like fields whose choices are known only at run time (not a Literal): how to get them.
RUNTIME_CHOICES = {
    ("EnvConfig", "suite"): _suites,
    ("EvalConfig", "suite"): _suites,
    ("RolloutConfig", "suite"): _suites,
    ("SpatialDataConfig", "suite"): _suites,
}
# Field names that always mean a switch: such a field must be a Literal or listed in RUNTIME_CHOICES.
ENUM_LIKE_NAMES = {"suite", "kind", "mode", "noise", "policy", "vision", "placement", "advantage", "fusion"}

CHOICE_FIELDS = [
    (cls, name, choices)
    for cls in CLASSES
    for name, tp in typing.get_type_hints(cls).items()
    if name in {f.name for f in dataclasses.fields(cls)}
    and (choices := config_lib.literal_choices(tp) or (RUNTIME_CHOICES[(cls.__name__, name)]() if (cls.__name__, name) in RUNTIME_CHOICES else None))
]


def test_choice_fields_are_found():
    found = {(c.__name__, n) for c, n, _ in CHOICE_FIELDS}
    assert {("EvalConfig", "noise"), ("NoiseConfig", "mode"), ("PolicyConfig", "vision"), ("ArmConfig", "policy"),
            ("EvalConfig", "suite"), ("EvalSizes", "noise")} <= found


@pytest.mark.parametrize("cls, name, choices", CHOICE_FIELDS, ids=[f"{c.__name__}.{n}" for c, n, _ in CHOICE_FIELDS])
def test_an_unknown_choice_is_an_error_naming_the_choices(cls, name, choices):
    _build(cls)  # the defaults are valid
    with pytest.raises((ValueError, SavlaError)) as err:
        _build(cls, **{name: "no-such-choice"})
    message = str(err.value)
    assert "no-such-choice" in message and "\n" not in message
    assert all(str(c) in message for c in choices), message
    with pytest.raises(SavlaError, match="no-such-choice"):  # and from YAML / key=value, one line
        config_lib.from_dict(cls, {**config_lib.to_dict(_build(cls)), name: "no-such-choice"})


def test_switch_like_fields_declare_their_choices():
    """A str field named like a switch must be a Literal or have its run-time choices above."""
    loose = [f"{c.__name__}.{f.name}" for c in CLASSES for f in dataclasses.fields(c)
             if f.name in ENUM_LIKE_NAMES and not config_lib.literal_choices(typing.get_type_hints(c)[f.name])
             and (c.__name__, f.name) not in RUNTIME_CHOICES and not dataclasses.is_dataclass(typing.get_type_hints(c)[f.name])]
    assert not loose, f"validate these with a Literal type or add them to RUNTIME_CHOICES: {loose}"


# ----------------------------------------------------------------------------- every field is read
# Fields read without their name spelled as an attribute or a string key: the spelling that reads them.
INDIRECT_READS = {
    ("SpatialDataConfig", "train_samples"): 'getattr(cfg, f"{split}_samples")',
    ("SpatialDataConfig", "val_samples"): 'getattr(cfg, f"{split}_samples")',
    ("SpatialDataConfig", "test_samples"): 'getattr(cfg, f"{split}_samples")',
    # pi0.5 normalises through the shared FlowPolicyBase.set_norm_stats (models/policy.py names no Pi05Config)
    ("Pi05Config", "action_norm"): "Normalizer(stats.action, self.cfg.action_norm)",
    ("Pi05Config", "proprio_norm"): "Normalizer(stats.proprio, self.cfg.proprio_norm)",
}
SOURCES = {p: p.read_text() for p in sorted(SRC.rglob("*.py"))}
FIELD_COUNTS = collections.Counter(f.name for c in CLASSES for f in dataclasses.fields(c))


def _ancestors(cls: type) -> set[type]:
    out: set[type] = set()
    todo = list(PARENTS.get(cls, ()))
    while todo:
        c = todo.pop()
        if c not in out:
            out.add(c)
            todo += PARENTS.get(c, ())
    return out


def _names(cls: type) -> list[str]:
    return [c.__name__ for c in (cls, *_ancestors(cls))]


def _mentions(text: str, names: list[str]) -> bool:
    return any(re.search(rf"\b{n}\b", text) for n in names)


def _without_validation(cls: type, text: str) -> str:
    """``text`` without ``cls.__post_init__``: checking a value is not using it."""
    return text.replace(inspect.getsource(cls.__post_init__), "") if "__post_init__" in vars(cls) else text


def _is_read(cls: type, name: str, sources: dict[Path, str], classes: list[type]) -> bool:
    """``.name`` or ``"name"`` in ``sources`` outside the field's own validation. A name that several
    configs share (``noise``, ``seed``) counts only in a file that names the class or a config holding
    it, so reads of another config's field elsewhere cannot vouch for it. (A grep, not type inference:
    a file that names two configs with the same field name vouches for both.)"""
    shared = any(c is not cls and name in {f.name for f in dataclasses.fields(c)} for c in classes)
    pattern = re.compile(rf"\.{name}\b|[\"']{name}[\"']")
    return any(pattern.search(_without_validation(cls, t)) for t in sources.values() if not shared or _mentions(t, _names(cls)))


READ_FIELDS = [(c, f.name) for c in CLASSES for f in dataclasses.fields(c)]


@pytest.mark.parametrize("cls, name", READ_FIELDS, ids=[f"{c.__name__}.{n}" for c, n in READ_FIELDS])
def test_every_field_is_read_somewhere(cls, name):
    if (cls.__name__, name) in INDIRECT_READS:
        spelling = INDIRECT_READS[(cls.__name__, name)]
        assert any(spelling in t for t in SOURCES.values()), f"{cls.__name__}.{name}: '{spelling}' no longer reads it"
        return
    assert _is_read(cls, name, SOURCES, CLASSES), f"{cls.__name__}.{name} is read nowhere: wire it up or remove it (and from configs/*.yaml)"


@dataclasses.dataclass
class ProbeConfig:
    noise: str = "ode"

    def __post_init__(self) -> None:
        if self.noise not in ("ode", "policy"):
            raise ValueError("noise must be ode or policy")


def test_the_read_check_catches_a_switch_only_its_validation_and_other_configs_read():
    """``EvalConfig.noise`` as it was: validated, and ``.noise`` read all over the RL code, never by evaluation."""
    classes = [ProbeConfig, BY_NAME["RLConfig"]]
    declared = {Path("probe.py"): inspect.getsource(ProbeConfig)}
    elsewhere = {Path("rl.py"): "def build(cfg: RLConfig):\n    return cfg.noise\n"}
    assert not _is_read(ProbeConfig, "noise", {**declared, **elsewhere}, classes)
    user = {Path("eval.py"): "def run(cfg: ProbeConfig):\n    return cfg.noise == 'policy'\n"}
    assert _is_read(ProbeConfig, "noise", {**declared, **elsewhere, **user}, classes)
    assert _is_read(ProbeConfig, "noise", elsewhere, [ProbeConfig])  # a name no other config has: any read counts


# ----------------------------------------------------------------------------- presets
def _preset_class(path: Path) -> type | None:
    from savla.experiments.quickstart import QuickstartConfig
    from savla.rl.config import RLConfig
    from savla.train.sft import SFTConfig
    from savla.train.spatial import SpatialPretrainConfig
    from savla.train.spatial_distill import SpatialDistillConfig

    return {"rl": RLConfig, "sft": SFTConfig, "spatial": SpatialPretrainConfig, "spatial_distill": SpatialDistillConfig,
            "quickstart": QuickstartConfig}.get(path.parent.name)


PRESETS = sorted((ROOT / "configs").rglob("*.yaml"))


@pytest.mark.parametrize("path", PRESETS, ids=[str(p.relative_to(ROOT / "configs")) for p in PRESETS])
def test_every_preset_resolves(path):
    """No preset sets a removed or unknown key, or a value its field rejects."""
    if path.parent.name == "experiments":
        from savla.experiments.config import SCALES, load_experiment

        for scale in SCALES:
            assert load_experiment(str(path), scale).arms
        return
    cls = _preset_class(path)
    assert cls is not None, f"{path}: no config class for presets in configs/{path.parent.name}/; add it here"
    assert dataclasses.is_dataclass(config_lib.resolve(cls, path))
