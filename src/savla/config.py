"""Typed dataclass configs, YAML presets and ``key=value`` overrides.

Every run resolves one config object from (defaults -> YAML preset -> command-line overrides),
validates it in the dataclasses' ``__post_init__`` and saves the result beside its outputs, so a
run can always be repeated from its folder.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import types
import typing
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, TypeVar

import yaml

from savla.errors import SavlaError

T = TypeVar("T")


@functools.lru_cache(maxsize=None)
def _field_types(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def literal_choices(tp: Any) -> tuple[Any, ...] | None:
    """The values a ``Literal`` type (or a union holding one) allows; None for any other type."""
    if typing.get_origin(tp) is typing.Literal:
        return typing.get_args(tp)
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        found = [c for a in typing.get_args(tp) for c in (literal_choices(a) or ())]
        return tuple(found) or None
    return None


def check_choices(cfg: Any) -> None:
    """Raise ``ValueError`` naming the choices when a ``Literal`` field of dataclass ``cfg`` holds
    another value: :func:`from_dict` checks YAML and overrides, this catches direct construction.
    Call it from ``__post_init__``; a union's other members (``| bool``, ``| None``) still pass."""
    for name, tp in _field_types(type(cfg)).items():
        choices = literal_choices(tp)
        if choices is None:
            continue
        value = getattr(cfg, name)
        others = tuple(a for a in typing.get_args(tp) if typing.get_origin(a) is not typing.Literal and isinstance(a, type))
        if not (others and isinstance(value, others)):
            check_choice(name, value, choices)


def check_choice(name: str, value: Any, choices: Any) -> None:
    """``ValueError`` naming the choices unless ``value`` is one of them (for choices known at run
    time, e.g. the env suites; ``Literal`` fields use :func:`check_choices`)."""
    if value not in tuple(choices):
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Convert a YAML-parsed value to the annotated type, or fail with a one-line message."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise SavlaError(f"config key '{where}' must be a mapping, got {value!r}")
        return from_dict(tp, value, prefix=f"{where}.")
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except SavlaError:
                continue
        raise SavlaError(f"config key '{where}' has value {value!r}, which is not a {tp}")
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise SavlaError(f"config key '{where}' must be one of {list(typing.get_args(tp))}, got {value!r}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise SavlaError(f"config key '{where}' must be a list, got {value!r}")
        (inner, *_) = typing.get_args(tp) or (Any,)
        items = [_coerce(v, inner, where) for v in value]
        return items if origin is list else tuple(items)
    if origin is dict:
        if not isinstance(value, dict):
            raise SavlaError(f"config key '{where}' must be a mapping, got {value!r}")
        return dict(value)
    if tp is Any:
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise SavlaError(f"config key '{where}' must be true or false, got {value!r}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # YAML 1.1 reads "1e-4" (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
        raise SavlaError(f"config key '{where}' must be a number, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise SavlaError(f"config key '{where}' must be an integer, got {value!r}")
    if tp is str:
        if isinstance(value, (str, int, float)) and not isinstance(value, bool):
            return str(value)
        raise SavlaError(f"config key '{where}' must be a string, got {value!r}")
    return value


def from_dict(cls: type[T], data: dict[str, Any], prefix: str = "") -> T:
    """Build dataclass ``cls`` from a nested dict; unknown keys are errors, not silently dropped."""
    types_ = _field_types(cls)
    unknown = sorted(set(data) - set(types_))
    if unknown:
        raise SavlaError(
            f"unknown config key '{prefix}{unknown[0]}'; known keys: {', '.join(sorted(types_))}"
        )
    diffs = _diff_targets(cls)
    kwargs = {k: coerce_diff(diffs[k](), v, prefix + k) if k in diffs else _coerce(v, types_[k], prefix + k)
              for k, v in data.items()}
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:
        raise SavlaError(f"invalid config{' ' + prefix.rstrip('.') if prefix else ''}: {exc}") from None


# ----------------------------------------------------------------------------- diffs
# A diff is a partial nested mapping over another config (an experiment's ``rl: {iterations: 20,
# rollout: {num_envs: 48}}`` over its RL preset): typed data, checked key by key and value by value
# against the dataclass it will be applied to, long before that config is resolved.
DIFF_OF = "savla.diff_of"  # dataclass field metadata: a zero-argument callable returning the target class


def diff_field(target: Callable[[], type], default: Callable[[], dict[str, Any]] = dict) -> Any:
    """A dataclass field holding a diff over the config class ``target()`` returns (a callable, so
    the holder need not import the target's heavy module until a diff is checked)."""
    return dataclasses.field(default_factory=default, metadata={DIFF_OF: target})


def _diff_targets(cls: type) -> dict[str, Callable[[], type]]:
    return {f.name: f.metadata[DIFF_OF] for f in dataclasses.fields(cls) if DIFF_OF in f.metadata}


def coerce_diff(cls: type, data: Any, where: str) -> dict[str, Any]:
    """``data`` checked as a partial ``cls``: every key a field (sections recursed into), every
    value of its field's type; returns the mapping with values converted as :func:`from_dict`
    would. Cross-field checks wait until the diff is applied (:func:`resolve`)."""
    if not isinstance(data, dict):
        raise SavlaError(f"config key '{where}' must be a mapping (e.g. {where}.KEY=VALUE), got {data!r}")
    types_ = _field_types(cls)
    out: dict[str, Any] = {}
    for key, value in data.items():
        if key not in types_:
            raise SavlaError(f"unknown config key '{where}.{key}'; known keys: {', '.join(sorted(types_))}")
        tp = types_[key]
        if dataclasses.is_dataclass(tp) and isinstance(value, dict):
            out[key] = coerce_diff(tp, value, f"{where}.{key}")
        else:
            out[key] = _coerce(value, tp, f"{where}.{key}")
    return out


def check_diffs(cfg: Any) -> None:
    """Check every diff field of dataclass ``cfg`` (see :func:`diff_field`) against its target and
    store the converted mapping: :func:`from_dict` does this for YAML and overrides, this catches
    direct construction. Call it from ``__post_init__``."""
    for name, target in _diff_targets(type(cfg)).items():
        setattr(cfg, name, coerce_diff(target(), getattr(cfg, name), name))


def to_dict(cfg: Any) -> dict[str, Any]:
    """A plain nested dict (JSON/YAML-safe) of a dataclass config."""
    return dataclasses.asdict(cfg)


NEUTRAL_AT_DEFAULT = "savla.neutral_at_default"
"""Dataclass field metadata (see :func:`added_setting`): at its default the setting does what the code did
before the setting existed."""


def added_setting(default: Any) -> Any:
    """A field for a setting added to an existing config whose default keeps the earlier behaviour.

    :func:`cache_dict` leaves it out while it holds that default, so stages cached before it existed
    (``savla.experiments.cache``) are still found; set to anything else, it enters the key as usual.
    """
    return dataclasses.field(default=default, metadata={NEUTRAL_AT_DEFAULT: True})


def cache_dict(cfg: Any) -> dict[str, Any]:
    """:func:`to_dict` for a stage's cache key: without the :func:`added_setting` fields at their default."""
    out = dataclasses.asdict(cfg)
    _drop_neutral_defaults(cfg, out)
    return out


def _drop_neutral_defaults(cfg: Any, out: dict[str, Any]) -> None:
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if f.metadata.get(NEUTRAL_AT_DEFAULT) and value == f.default:
            del out[f.name]
        elif dataclasses.is_dataclass(value) and not isinstance(value, type):
            _drop_neutral_defaults(value, out[f.name])


def parse_overrides(overrides: list[str]) -> dict[str, Any]:
    """Turn ``["a.b=1", "c=[1, 2]"]`` into a nested dict; values are parsed as YAML scalars."""
    out: dict[str, Any] = {}
    for item in overrides:
        if "=" not in item:
            raise SavlaError(f"override '{item}' is not of the form key=value")
        key, raw = item.split("=", 1)
        try:
            value = yaml.safe_load(raw) if raw != "" else ""
        except yaml.YAMLError:
            raise SavlaError(f"override '{item}' has a value that is not valid YAML") from None
        node = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise SavlaError(f"override '{item}' conflicts with an earlier override of '{p}'")
        node[parts[-1]] = value
    return out


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(merged.get(k), dict):
            merged[k] = _merge(merged[k], v)
        else:
            merged[k] = v
    return merged


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML preset; a missing or malformed file is a one-line error."""
    path = Path(path)
    if not path.is_file():
        raise SavlaError(f"config file '{path}' does not exist; see configs/ for presets")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        line = getattr(getattr(exc, "problem_mark", None), "line", None)
        where = f" (line {line + 1})" if line is not None else ""
        raise SavlaError(f"config file '{path}' is not valid YAML{where}; fix it or pick a preset") from None
    if not isinstance(data, dict):
        raise SavlaError(f"config file '{path}' must hold a mapping at top level")
    return data


def resolve(
    cls: type[T],
    preset: str | Path | None = None,
    overrides: list[str] | None = None,
    *,
    diffs: Iterable[dict[str, Any]] = (),
) -> T:
    """defaults <- YAML preset <- each of ``diffs`` (nested mappings, in order) <- ``key=value``
    overrides, validated into ``cls``."""
    data: dict[str, Any] = to_dict(cls())
    if preset is not None:
        data = _merge(data, load_yaml(preset))
    for diff in diffs:
        data = _merge(data, diff)
    if overrides:
        data = _merge(data, parse_overrides(overrides))
    return from_dict(cls, data)


def save(cfg: Any, path: str | Path) -> None:
    """Save the resolved config as YAML (and nothing else) so a run folder documents itself."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(dumps(cfg))


def dumps(cfg: Any) -> str:
    """The resolved config as the YAML text :func:`save` writes (callers that must write atomically)."""
    return yaml.safe_dump(json.loads(json.dumps(to_dict(cfg))), sort_keys=False)
