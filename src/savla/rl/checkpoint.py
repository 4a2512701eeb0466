"""Resumable RL checkpoints, each one folder written atomically.

Layout::

    RUN/checkpoints/iter_000010/                a policy folder: load_policy / savla eval read it as is
    RUN/checkpoints/iter_000010/heads.safetensors  noise head (noise.*) and value head (value.*)
    RUN/checkpoints/iter_000010/trainer.pt      optimisers, RNG states (torch, numpy, python,
                                                 chain-noise and minibatch generators), env seed counter
    RUN/checkpoints/iter_000010/state.json      iteration count and the last metrics
    RUN/checkpoints/latest                      name of the newest complete checkpoint
    RUN/checkpoints/best.json                   the checkpoint whose training plays succeeded most
                                                 (name, iteration, score); never pruned while best

A kill at any moment leaves either the previous or the new checkpoint, never a partial one: the
folder is renamed into place, then ``latest`` is replaced.
"""

from __future__ import annotations

import io
import json
import math
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file
from safetensors.torch import save as save_tensors
from torch import nn

from savla.envs.config import EnvConfig
from savla.errors import SavlaError
from savla.models.checkpoint import load_policy, save_policy
from savla.utils.atomic import atomic_write_text

LATEST = "latest"
BEST = "best.json"
PLAY_SCORE = "rollout/start_success_rate"
"""What picks the best checkpoint: the success of every worker's first episode (one per start), so
a start that succeeds early and replays within the iteration is not counted twice."""


def global_rng_state() -> dict[str, Any]:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def set_global_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def save_rl_checkpoint(
    ckpt_root: Path,
    iteration: int,
    policy: nn.Module,
    heads: dict[str, nn.Module],
    trainer_state: dict[str, Any],
    metrics: dict[str, Any],
    keep: int,
    env: EnvConfig | None = None,
    protect: str | None = None,
    window: float = math.nan,
) -> Path:
    """Write ``ckpt_root/iter_{iteration:06d}`` and point ``latest`` at it; prune older ones but
    the ``keep`` newest and ``protect`` (the best one's name). ``window`` (its window score) is kept in
    its state, so that a run killed before ``update_best`` still weighs this checkpoint on resume."""
    name = f"iter_{iteration:06d}"
    path = ckpt_root / name
    tensors = {f"{h}.{k}": v.detach().cpu().contiguous() for h, m in heads.items() for k, v in m.state_dict().items()}
    buf = io.BytesIO()
    torch.save({**trainer_state, "global_rng": global_rng_state()}, buf)
    extra = {
        "heads.safetensors": save_tensors(tensors),
        "trainer.pt": buf.getvalue(),
        "state.json": json.dumps({"iteration": iteration, "metrics": metrics, "window_score": window}, indent=1,
                                 default=float).encode(),
    }
    save_policy(policy, path, extra_files=extra, env=env)  # type: ignore[arg-type]  # one atomic folder, RL state beside the weights
    atomic_write_text(ckpt_root / LATEST, name)
    old = sorted(p for p in ckpt_root.glob("iter_*") if p.is_dir() and p.name != name)
    for p in old[: max(0, len(old) - (keep - 1))]:
        if p.name != protect:  # the best one stays, beside the newest
            shutil.rmtree(p, ignore_errors=True)
    return path


def latest_checkpoint(ckpt_root: Path) -> Path | None:
    pointer = ckpt_root / LATEST
    if not pointer.is_file():
        return None
    path = ckpt_root / pointer.read_text().strip()
    if not (path / "state.json").is_file():
        raise SavlaError(f"checkpoint pointer '{pointer}' names a missing checkpoint; delete it to start over")
    return path


def window_score(window: list[float]) -> float:
    """The mean play success of the iterations since the previous checkpoint (those without an ended
    episode left out; NaN when none had one)."""
    seen = [v for v in window if not math.isnan(v)]
    return sum(seen) / len(seen) if seen else math.nan


def best_checkpoint(ckpt_root: Path) -> dict[str, Any] | None:
    """``{"name", "iteration", "score"}`` of the best checkpoint so far (None before the first)."""
    record = ckpt_root / BEST
    if not record.is_file():
        return None
    best = json.loads(record.read_text())
    if not (ckpt_root / best["name"] / "state.json").is_file():
        raise SavlaError(f"'{record}' names a missing checkpoint; delete it to start the choice over")
    return best


def update_best(ckpt_root: Path, path: Path, iteration: int, score: float) -> dict[str, Any] | None:
    """Record ``path`` as the best checkpoint if its window score beats the recorded one (ties keep
    the earlier); returns the best record after the call."""
    best = best_checkpoint(ckpt_root)
    if not math.isnan(score) and (best is None or best["score"] is None or score > best["score"]):
        best = {"name": path.name, "iteration": iteration, "score": score}
        atomic_write_text(ckpt_root / BEST, json.dumps(best))
    elif best is None:  # no play ended yet: the first checkpoint stands in, without a score
        best = {"name": path.name, "iteration": iteration, "score": None}
        atomic_write_text(ckpt_root / BEST, json.dumps(best))
    return best


def resumed_best(ckpt_root: Path, latest: Path | None) -> dict[str, Any] | None:
    """The best record a resumed run starts from: ``best.json`` after weighing the checkpoint it resumes
    from by the window score saved in it (a run killed between writing a checkpoint and updating
    ``best.json`` would otherwise never weigh that checkpoint; when nothing was lost this is a no-op)."""
    if latest is None:
        return best_checkpoint(ckpt_root)
    state = json.loads((latest / "state.json").read_text())  # checkpoints from before the score was saved: NaN
    return update_best(ckpt_root, latest, int(state["iteration"]), float(state.get("window_score", math.nan)))


def load_rl_checkpoint(path: Path, device: str = "cpu") -> tuple[nn.Module, dict[str, torch.Tensor], dict[str, Any], int]:
    """(policy, head tensors by '<head>.<key>', trainer state, iterations done)."""
    policy = load_policy(path, device=device)
    heads = load_file(str(path / "heads.safetensors"))
    state = torch.load(path / "trainer.pt", weights_only=False)
    iteration = int(json.loads((path / "state.json").read_text())["iteration"])
    return policy, heads, state, iteration


def load_head(module: nn.Module, tensors: dict[str, torch.Tensor], name: str) -> None:
    """Strictly load ``module`` from the ``name.*`` tensors of a checkpoint."""
    sub = {k[len(name) + 1 :]: v for k, v in tensors.items() if k.startswith(name + ".")}
    module.load_state_dict(sub, strict=True)
