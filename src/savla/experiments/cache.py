"""Cached pipeline stages: a stage whose config matches a finished earlier run is reused, not rerun.

A stage folder is ``ROOT/<stage>/<hash of its config and its inputs>``; it counts as finished when
``stage.json`` exists there (written last, atomically). So an interrupted stage is simply run again,
and a second ``savla quickstart`` or ``savla experiment`` reuses demos, encoders and checkpoints.

Paths under ROOT enter a payload's hash and ``stage.json`` as ``<stages>/...``, so a run folder that is
moved or copied elsewhere reuses its own stages (and reads their files where they now are) instead of
training again or reading the old location's files. A config enters a payload as
``config.cache_dict``: a setting added later with a default that keeps the earlier behaviour
(``config.added_setting``) is left out while it holds that default, so adding a setting does not orphan
every stage cached before it. The key holds configuration and inputs; the code is checked beside it:
every stage records the fingerprint of the package that computed it (``savla.utils.code_version``), and
with ``reuse="same_code"`` (the default) a stage from other code is computed again, its old folder kept
beside the new one as ``<hash>~<its code>``; ``reuse="any_code"`` takes it as it is (e.g. after an edit
known not to change results), and says so.
"""

from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing
import os
import shutil
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

from savla.utils.atomic import atomic_write_text
from savla.utils.code_version import code_version

log = logging.getLogger(__name__)


ROOT_MARK = "<stages>"
"""Stands for the stage root in stored payloads and results (:func:`portable`)."""

Reuse = Literal["same_code", "any_code"]
REUSE_MODES: tuple[str, ...] = get_args(Reuse)
STARTED = "stage.started.json"
"""Written when a stage starts computing (the code computing it); ``stage.json`` when it has finished."""
UNKNOWN_CODE = "unknown"
"""The code of a stage recorded before stages recorded their code."""


def _root_forms(root: str | Path) -> list[str]:
    """The spellings of ``root`` a payload may hold (as given, and absolute), longest first."""
    forms = {str(Path(root)), str(Path(root).resolve()), os.path.abspath(root)}
    return sorted(forms, key=len, reverse=True)


def portable(obj: Any, root: str | Path) -> Any:
    """``obj`` with every string path under ``root`` written as ``<stages>/...`` (recursively)."""
    forms = _root_forms(root)

    def walk(x: Any) -> Any:
        if isinstance(x, Path):
            x = str(x)
        if isinstance(x, str):
            for form in forms:
                if x == form or x.startswith(form + os.sep):
                    return ROOT_MARK + x[len(form):]
            return x
        if isinstance(x, dict):
            return {k: walk(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [walk(v) for v in x]
        return x

    return walk(obj)


def localised(obj: Any, root: str | Path) -> Any:
    """The inverse of :func:`portable` for the root where the stages are now."""
    here = str(Path(root))

    def walk(x: Any) -> Any:
        if isinstance(x, str) and (x == ROOT_MARK or x.startswith(ROOT_MARK + "/")):
            return here + x[len(ROOT_MARK):]
        if isinstance(x, dict):
            return {k: walk(v) for k, v in x.items()}
        if isinstance(x, list):
            return [walk(v) for v in x]
        return x

    return walk(obj)


def config_hash(payload: Any) -> str:
    """A short stable hash of a JSON-able payload (key order does not matter)."""
    blob = json.dumps(payload, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:12]


def stage_folder(root: str | Path, stage: str, payload: dict[str, Any]) -> Path:
    """Where a stage with this payload lives (finished once its ``stage.json`` exists); paths under
    ``root`` in the payload count relative to it, so the folder does not depend on where the root is."""
    return Path(root) / stage / config_hash(portable(payload, root))


def recorded_code(folder: Path) -> str | None:
    """The code that computed (``stage.json``) or started computing (``stage.started.json``) the stage in
    ``folder``; :data:`UNKNOWN_CODE` for a record without it, or for files of a stage begun before stages
    recorded their code; None for a folder that is missing or empty."""
    for name in ("stage.json", STARTED):
        marker = folder / name
        if marker.is_file():
            return str(json.loads(marker.read_text()).get("code") or UNKNOWN_CODE)
    return UNKNOWN_CODE if folder.is_dir() and any(folder.iterdir()) else None


def reusable(folder: Path, reuse: Reuse = "same_code", code: str | None = None) -> bool:
    """True when ``folder`` holds a finished stage that ``reuse`` lets this code take as it is."""
    if not (folder / "stage.json").is_file():
        return False
    return reuse == "any_code" or recorded_code(folder) == (code or code_version())


def set_aside(folder: Path, code: str) -> Path:
    """Rename a stage folder computed (or started) by other code to ``<name>~<code>`` beside it (a
    number appended if that exists), so nothing is lost and the stage's own folder starts empty."""
    target = folder.with_name(f"{folder.name}~{code}")
    n = 1
    while target.exists():
        n += 1
        target = folder.with_name(f"{folder.name}~{code}.{n}")
    folder.rename(target)
    return target


def run_stage(
    root: str | Path,
    stage: str,
    payload: dict[str, Any],
    fn: Callable[[Path], dict[str, Any]],
    reuse: Reuse = "same_code",
    code: str | None = None,
) -> tuple[Path, dict[str, Any], bool]:
    """Run ``fn(folder) -> result`` unless a finished stage with the same payload exists that ``reuse``
    accepts (``same_code``: computed by this code, ``code`` or :func:`code_version`; ``any_code``: any).

    Under ``same_code`` a finished or interrupted stage of other code is set aside (:func:`set_aside`) and
    computed again, so an interrupted stage resumes only under the code that began it (``any_code`` resumes
    it as it is). Returns (folder, result, reused).
    """
    code = code or code_version()
    folder = stage_folder(root, stage, payload)
    marker = folder / "stage.json"
    other = recorded_code(folder)  # read once: the finished record's code, the started one's, or None
    if marker.is_file() and (reuse == "any_code" or other == code):
        if other != code:
            log.warning("reusing %s from %s, computed by other code (%s; this code is %s): reuse=any_code", stage, folder, other, code)
        else:
            log.info("reusing %s from %s", stage, folder)
        return folder, localised(json.loads(marker.read_text())["result"], root), True
    if other is not None and other != code and reuse == "same_code":
        kept = set_aside(folder, other)
        log.warning("%s in %s was %s by other code (%s; this code is %s): computing it again; the old one is kept in %s "
                    "(reuse=any_code takes such stages as they are)", stage, folder,
                    "computed" if (kept / "stage.json").is_file() else "started", other, code, kept)
    folder.mkdir(parents=True, exist_ok=True)
    if not (folder / STARTED).is_file():
        atomic_write_text(folder / STARTED, json.dumps({"stage": stage, "code": code}))
    t0 = time.time()
    result = fn(folder)
    wall = round(time.time() - t0, 1)
    record = {"stage": stage, "code": code, "payload": portable(payload, root), "wall_s": wall, "result": portable(result, root)}
    atomic_write_text(marker, json.dumps(record, indent=1, default=str))
    return folder, result, False


@dataclass
class Stages:
    """Runs cached stages and keeps their wall times: in this run (a reused stage: its lookup) and
    when they were computed (from the stage's own record), so a rerun still reports the real cost."""

    root: Path
    reuse: Reuse = "same_code"
    """Which finished stages count (:func:`run_stage`): those of this code, or those of any code."""
    code: str = field(default_factory=code_version)
    """The fingerprint of the code this run computes with, taken when the run starts."""
    timings: dict[str, float] = field(default_factory=dict)
    computed: dict[str, float] = field(default_factory=dict)
    ran: set[str] = field(default_factory=set)  # labels that computed (did not reuse) in this run
    _pools: dict[int, ProcessPoolExecutor] = field(default_factory=dict, init=False, repr=False)
    """:meth:`side_by_side`'s processes by their count, started once and kept for the run: each start
    imports torch and the project again, a few seconds that an experiment would pay per arm and seed."""

    @property
    def reused(self) -> list[str]:
        """Labels whose every call in this run found a finished stage."""
        return [k for k in self.timings if k not in self.ran]

    def __call__(self, stage: str, label: str, payload: dict[str, Any], fn: Callable[[Path], dict[str, Any]]) -> tuple[Path, dict[str, Any]]:
        t0 = time.time()
        folder, result, reused = run_stage(self.root, stage, payload, fn, self.reuse, self.code)
        return self._record(label, folder, result, reused, round(time.time() - t0, 1))

    def side_by_side(self, calls: Sequence[StageCall], workers: int) -> list[tuple[Path, dict[str, Any]]]:
        """Run independent stages in up to ``workers`` processes at once; results in the order of ``calls``.

        Why: an evaluation pins one torch thread (its outcomes depend on float summation order),
        so on a 2-core machine one evaluation leaves a core idle; two side by side, each in its
        own process (own RNG, own thread count), give the very outcomes of a serial run (the
        quickstart's four evaluations: 1.3x faster, since each also steps its env workers).
        Finished stages are looked up here, without a process, and a stage asked for twice runs
        once; ``workers <= 1`` runs everything here, in turn. Each ``fn`` must pickle (a
        module-level function or a ``functools.partial`` of one): the processes are spawned,
        never forked from a process whose thread pools already run.
        """
        folders = [stage_folder(self.root, c.stage, c.payload) for c in calls]
        todo = {f: i for i, f in reversed(list(enumerate(folders))) if not reusable(f, self.reuse, self.code)}  # first call per folder
        if workers <= 1 or len(todo) <= 1:
            return [self(c.stage, c.label, c.payload, c.fn) for c in calls]
        pool = self._pool(workers)
        futures = {i: pool.submit(_timed_stage, self.root, calls[i].stage, calls[i].payload, calls[i].fn, self.reuse, self.code)
                   for i in todo.values()}
        out: list[tuple[Path, dict[str, Any]]] = []
        try:
            for i, c in enumerate(calls):  # reused ones now; computed ones as they finish (the first error is raised)
                if i in futures:
                    out.append(self._record(c.label, *futures[i].result(), how="done side by side"))
                else:  # finished before, or computed above for an earlier call
                    out.append(self(c.stage, c.label, c.payload, c.fn))
        except BaseException:
            for f in futures.values():
                f.cancel()
            wait(list(futures.values()))  # nothing left running under a stage folder when the error surfaces
            raise
        return out

    def _pool(self, workers: int) -> ProcessPoolExecutor:
        if workers not in self._pools:
            ctx = multiprocessing.get_context("spawn")
            level = logging.getLogger().getEffectiveLevel()
            self._pools[workers] = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_child_logging, initargs=(level,))
        return self._pools[workers]

    def close(self) -> None:
        """Stop :meth:`side_by_side`'s processes (they would also stop when this process exits)."""
        for pool in self._pools.values():
            pool.shutdown(wait=True)
        self._pools.clear()

    def _record(self, label: str, folder: Path, result: dict[str, Any], reused: bool, wall: float,
                how: str = "done") -> tuple[Path, dict[str, Any]]:
        self.timings[label] = round(self.timings.get(label, 0.0) + wall, 1)
        first = json.loads((folder / "stage.json").read_text()).get("wall_s", wall)
        self.computed[label] = round(self.computed.get(label, 0.0) + float(first), 1)
        if not reused:
            self.ran.add(label)
        log.info("[%s] %s in %.1fs -> %s", label, "reused" if reused else how, wall, folder)
        return folder, result


@dataclass(frozen=True)
class StageCall:
    """One stage for :meth:`Stages.side_by_side`: the arguments of a :class:`Stages` call."""

    stage: str
    label: str
    payload: dict[str, Any]
    fn: Callable[[Path], dict[str, Any]]


def _timed_stage(root: Path, stage: str, payload: dict[str, Any], fn: Callable[[Path], dict[str, Any]],
                 reuse: Reuse, code: str) -> tuple[Path, dict[str, Any], bool, float]:
    """:func:`run_stage` in a side-by-side process, with its wall time there (recorded as the parent's code)."""
    t0 = time.time()
    folder, result, reused = run_stage(root, stage, payload, fn, reuse, code)
    return folder, result, reused, round(time.time() - t0, 1)


def _child_logging(level: int) -> None:
    """A spawned stage process logs as the CLI does (a spawned process starts with no handlers)."""
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")


@dataclass(frozen=True)
class StageInfo:
    """One folder under a stage root, as :func:`list_stages` finds it."""

    stage: str  # the stage kind (``rl``, ``eval``, ...): the folder's parent
    folder: Path
    state: str  # ``finished``, ``unfinished`` or ``set aside`` (a stage of other code kept beside its successor)
    code: str | None  # the code that computed or began it (:func:`recorded_code`)
    wall_s: float | None  # how long it took, when finished
    size_bytes: int


def stage_root_of(path: str | Path) -> Path:
    """The stage root of ``path``: itself, or ``path/stages`` for a quickstart run folder."""
    p = Path(path)
    return p / "stages" if (p / "stages").is_dir() else p


def list_stages(root: str | Path) -> list[StageInfo]:
    """Every stage folder under ``root`` (``root/<stage>/<hash>[~<code>]`` holding ``stage.json`` or
    ``stage.started.json``; other folders are not stages and are left out), sorted by stage and name."""
    out = []
    for kind in sorted(d for d in Path(root).iterdir() if d.is_dir()):
        for folder in sorted(d for d in kind.iterdir() if d.is_dir()):
            if not ((folder / "stage.json").is_file() or (folder / STARTED).is_file()):
                continue
            marker = folder / "stage.json"
            wall = float(json.loads(marker.read_text()).get("wall_s", 0.0)) if marker.is_file() else None
            state = "set aside" if "~" in folder.name else "finished" if wall is not None else "unfinished"
            size = sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())
            out.append(StageInfo(kind.name, folder, state, recorded_code(folder), wall, size))
    return out


def prune_set_aside(root: str | Path) -> list[StageInfo]:
    """Delete the set-aside folders under ``root`` (stages of other code kept by :func:`set_aside`);
    returns what was deleted. Stages in their own folders, finished or not, and folders that hold no
    stage record are never touched."""
    gone = [s for s in list_stages(root) if s.state == "set aside"]
    for s in gone:
        shutil.rmtree(s.folder)
    return gone
