"""Demo files in LIBERO's HDF5 layout: an atomic writer and a reader that also loads LIBERO's own files.

Layout (LIBERO's names; see :mod:`savla.data.layout` for the key table)::

    data.attrs: env_args (JSON), problem_info (JSON: problem_name, language_instruction), total, num_demos
    data/demo_N.attrs: num_samples, task, instruction, perturb
    data/demo_N/obs/{agentview_rgb, eye_in_hand_rgb}   uint8 (T, H, W, 3), chunked per frame, compressed
    data/demo_N/obs/{ee_pos, ee_ori, ee_states, gripper_states}   float32
    data/demo_N/{actions (T, 7), rewards (T,), dones (T,)}

The writer fills a temporary sibling file and renames it on :meth:`DemoWriter.close`, so a crash
never leaves a half-written file under the final name. The reader turns every way a file can be
missing, truncated or malformed into a one-line :class:`~savla.errors.SavlaError`.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import tempfile
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import h5py
import numpy as np

from savla.data import layout
from savla.data.episode import Episode
from savla.errors import SavlaError

log = logging.getLogger(__name__)

Compression = Literal["gzip", "lzf", "none"]
_DEMO_RE = re.compile(r"^demo_(\d+)$")


# ---------------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------------
class DemoWriter:
    """Append episodes to a new demo file; the file appears under ``path`` only on :meth:`close`.

    Use as a context manager: leaving the ``with`` block by an exception discards the temporary
    file and keeps any previous file at ``path`` untouched.
    """

    def __init__(
        self,
        path: str | Path,
        env_args: dict[str, Any] | None = None,
        compression: Compression = "gzip",
        compression_level: int = 4,
    ) -> None:
        if compression not in ("gzip", "lzf", "none"):
            raise SavlaError(f"compression must be gzip, lzf or none, got '{compression}'")
        self.path = Path(path)
        self.env_args = dict(env_args or {})
        self._compression = None if compression == "none" else compression
        self._level = compression_level if compression == "gzip" else None
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp")
        os.close(fd)
        self._tmp = Path(tmp)
        try:
            self._file: h5py.File | None = h5py.File(self._tmp, "w")
        except OSError:
            self._tmp.unlink(missing_ok=True)
            raise SavlaError(f"cannot create a demo file next to '{self.path}'; check the folder is writable") from None
        self._data = self._file.create_group("data")
        self._tasks: dict[str, str] = {}  # task -> instruction, in order of first appearance
        self._total = 0
        self.num_demos = 0

    def add(self, ep: Episode) -> str:
        """Write one episode as the next ``demo_N`` and return that name."""
        if self._file is None:
            raise RuntimeError("DemoWriter is closed")
        name = f"demo_{self.num_demos}"
        grp = self._data.create_group(name)
        obs = grp.create_group("obs")
        h, w = ep.image_size
        for view, key in layout.IMAGE_KEYS.items():
            obs.create_dataset(
                key,
                data=getattr(ep, view),
                chunks=(1, h, w, 3),  # one frame per chunk: a random step decompresses one image
                compression=self._compression,
                compression_opts=self._level,
            )
        for key, arr in layout.split_proprio(ep.proprio).items():
            obs.create_dataset(key, data=arr)
        obs.create_dataset(layout.EE_STATES_KEY, data=ep.proprio[:, 0:6])
        grp.create_dataset("actions", data=ep.actions)
        grp.create_dataset("rewards", data=ep.rewards)
        grp.create_dataset("dones", data=ep.dones.astype(np.uint8))
        grp.attrs[layout.ATTR_NUM_SAMPLES] = len(ep)
        grp.attrs[layout.ATTR_TASK] = ep.task
        grp.attrs[layout.ATTR_INSTRUCTION] = ep.instruction
        grp.attrs[layout.ATTR_PERTURB] = ep.perturb or ""
        self._tasks.setdefault(ep.task, ep.instruction)
        self._total += len(ep)
        self.num_demos += 1
        return name

    def close(self) -> Path:
        """Write the file-level attributes, flush to disk and move the file into place."""
        if self._file is None:
            return self.path
        tasks = list(self._tasks)
        single = len(tasks) == 1
        problem_info = {
            "problem_name": tasks[0] if single else "multi_task",
            "language_instruction": self._tasks[tasks[0]] if single else "",
            "tasks": self._tasks,
        }
        self._data.attrs[layout.ATTR_ENV_ARGS] = json.dumps(self.env_args, sort_keys=True)
        self._data.attrs[layout.ATTR_PROBLEM_INFO] = json.dumps(problem_info)
        self._data.attrs[layout.ATTR_TOTAL] = self._total
        self._data.attrs[layout.ATTR_NUM_DEMOS] = self.num_demos
        self._data.attrs[layout.ATTR_WRITER] = layout.WRITER_VERSION
        self._file.close()
        self._file = None
        with open(self._tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(self._tmp, self.path)
        log.info("wrote %d demos (%d steps) to %s", self.num_demos, self._total, self.path)
        return self.path

    def abort(self) -> None:
        """Discard everything written so far; ``path`` is left as it was."""
        if self._file is not None:
            self._file.close()
            self._file = None
        with contextlib.suppress(FileNotFoundError):
            self._tmp.unlink()

    def __enter__(self) -> DemoWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_demos(path: str | Path, episodes: list[Episode], env_args: dict[str, Any] | None = None, **kwargs: Any) -> Path:
    """Write ``episodes`` to ``path`` in one go (see :class:`DemoWriter` for ``kwargs``)."""
    with DemoWriter(path, env_args=env_args, **kwargs) as writer:
        for ep in episodes:
            writer.add(ep)
    return Path(path)


# ---------------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DemoSummary:
    """One demo's metadata, read without touching its images."""

    name: str
    task: str
    instruction: str
    perturb: str | None
    length: int


@dataclass
class DemoFileInfo:
    """What ``savla demos info`` prints: metadata of every demo and the image size."""

    path: Path
    env_args: dict[str, Any]
    problem_info: dict[str, Any]
    demos: list[DemoSummary] = field(default_factory=list)
    image_size: tuple[int, int] | None = None  # (H, W); None for a file without demos
    written_by_savla: bool = True

    @property
    def total(self) -> int:
        return sum(d.length for d in self.demos)

    def per_task(self) -> dict[str, dict[str, Any]]:
        """task -> {demos, steps, min_len, max_len, mean_len}."""
        out: dict[str, dict[str, Any]] = {}
        for task in dict.fromkeys(d.task for d in self.demos):
            lens = [d.length for d in self.demos if d.task == task]
            out[task] = {
                "demos": len(lens),
                "steps": sum(lens),
                "min_len": min(lens),
                "max_len": max(lens),
                "mean_len": round(sum(lens) / len(lens), 1),
            }
        return out

    def perturb_counts(self) -> dict[str, int]:
        return dict(Counter(d.perturb or "none" for d in self.demos))


@contextlib.contextmanager
def _open(path: str | Path) -> Iterator[h5py.File]:
    """Open a demo file read-only; every failure becomes one SavlaError line."""
    path = Path(path)
    if not path.is_file():
        raise SavlaError(f"demo file '{path}' does not exist; create one with `savla demos collect`")
    try:
        f = h5py.File(path, "r")
    except OSError:
        raise SavlaError(f"demo file '{path}' is not a readable HDF5 file (corrupt or truncated); collect it again") from None
    try:
        if "data" not in f or not isinstance(f["data"], h5py.Group):
            raise SavlaError(f"demo file '{path}' has no 'data' group; it is not in LIBERO's demo layout")
        yield f
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise SavlaError(f"demo file '{path}' is damaged or not in LIBERO's layout ({type(exc).__name__}: {exc}); collect it again") from None
    finally:
        f.close()


def _attr_str(attrs: h5py.AttributeManager, key: str, default: str = "") -> str:
    val = attrs.get(key, default)
    if isinstance(val, bytes):
        return val.decode("utf-8")
    return str(val)


def _json_attr(attrs: h5py.AttributeManager, key: str) -> dict[str, Any]:
    raw = _attr_str(attrs, key, "{}")
    try:
        val = json.loads(raw) if raw else {}
    except json.JSONDecodeError:
        return {}
    return val if isinstance(val, dict) else {}


def _demo_names(data: h5py.Group) -> list[str]:
    """``demo_N`` groups sorted by N (LIBERO's order), ignoring anything else under ``data``."""
    found = [(int(m.group(1)), k) for k in data.keys() if (m := _DEMO_RE.match(k))]
    return [k for _, k in sorted(found)]


def _default_task(path: Path, problem_info: dict[str, Any]) -> str:
    """A LIBERO file names its task in the file name (``<task>_demo.hdf5``)."""
    stem = path.stem
    return stem[: -len("_demo")] if stem.endswith("_demo") else stem or str(problem_info.get("problem_name", ""))


def _summaries(path: Path, data: h5py.Group, problem_info: dict[str, Any]) -> list[DemoSummary]:
    default_task = _default_task(path, problem_info)
    default_instr = str(problem_info.get("language_instruction", ""))
    out = []
    for name in _demo_names(data):
        grp = data[name]
        length = int(grp.attrs.get(layout.ATTR_NUM_SAMPLES, grp["actions"].shape[0]))
        perturb = _attr_str(grp.attrs, layout.ATTR_PERTURB) or None
        task = _attr_str(grp.attrs, layout.ATTR_TASK) or default_task
        instr = _attr_str(grp.attrs, layout.ATTR_INSTRUCTION) or default_instr
        out.append(DemoSummary(name=name, task=task, instruction=instr, perturb=perturb, length=length))
    return out


def inspect_demos(path: str | Path) -> DemoFileInfo:
    """Read metadata (tasks, lengths, image size) without loading any image."""
    path = Path(path)
    with _open(path) as f:
        data = f["data"]
        problem_info = _json_attr(data.attrs, layout.ATTR_PROBLEM_INFO)
        info = DemoFileInfo(
            path=path,
            env_args=_json_attr(data.attrs, layout.ATTR_ENV_ARGS),
            problem_info=problem_info,
            demos=_summaries(path, data, problem_info),
            written_by_savla=layout.ATTR_WRITER in data.attrs,
        )
        if info.demos:
            shape = data[info.demos[0].name]["obs"][layout.IMAGE_KEYS["agentview"]].shape
            info.image_size = (int(shape[1]), int(shape[2]))
    return info


def _read_episode(grp: h5py.Group, summary: DemoSummary, flip: bool) -> Episode:
    obs = grp["obs"]
    images = {}
    for view, key in layout.IMAGE_KEYS.items():
        img = obs[key][()]  # (T, H, W, 3) uint8
        images[view] = np.ascontiguousarray(img[:, ::-1]) if flip else img  # rows reversed: OpenGL's bottom-up order
    proprio = layout.join_proprio({k: obs[k][()] for k in layout.PROPRIO_SLICES})  # (T, 7)
    actions = grp["actions"][()]
    t = actions.shape[0]
    rewards = grp["rewards"][()] if "rewards" in grp else np.zeros(t, np.float32)
    if "dones" in grp:
        dones = grp["dones"][()]
    else:  # a file without dones: only the last step ends the episode
        dones = np.zeros(t, dtype=bool)
        dones[-1] = True
    return Episode(
        agentview=images["agentview"],
        wrist=images["wrist"],
        proprio=proprio,
        actions=actions,
        rewards=rewards,
        dones=dones,
        task=summary.task,
        instruction=summary.instruction,
        perturb=summary.perturb,
    )


def read_demos(
    path: str | Path, *, tasks: list[str] | None = None, flip_images: bool | None = None
) -> list[Episode]:
    """Load every demo of ``path`` (optionally only those of ``tasks``) into memory.

    ``flip_images``: flip images vertically (reverse the rows). ``None`` (default) flips only files
    that savla did not write: LIBERO stores robosuite's renders as OpenGL reads them, bottom row
    first, while savla's observation contract (and its LIBERO backend) is top row first. A
    vertical flip, not a 180-degree rotation: the buffer is not mirrored left to right, and a
    mirror would break the camera geometry the spatial encoder relies on.
    """
    path = Path(path)
    with _open(path) as f:
        data = f["data"]
        problem_info = _json_attr(data.attrs, layout.ATTR_PROBLEM_INFO)
        flip = (layout.ATTR_WRITER not in data.attrs) if flip_images is None else flip_images
        if flip and flip_images is None:
            log.info("%s was not written by savla: flipping its images vertically (LIBERO stores them bottom row first)", path)
        episodes = []
        for summary in _summaries(path, data, problem_info):
            if tasks is not None and summary.task not in tasks:
                continue
            try:
                episodes.append(_read_episode(data[summary.name], summary, flip))
            except ValueError as exc:
                raise SavlaError(f"demo file '{path}': {summary.name} is malformed ({exc})") from None
    return episodes
