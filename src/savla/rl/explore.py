"""Evaluate a checkpoint as its RL rollouts play it: the denoising chain sampled with the run's noise.

Training rollouts sample the chain with the run's exploration noise (``sde``, ``flow_noise`` or
``scan`` with its learned head, SCAN's floor at the training step), while evaluation by default
runs the deterministic ODE. ``savla eval ... noise=policy`` measures the former on held-out
episodes with :class:`ExplorationActor`.

Where the noise comes from:

- an RL checkpoint (``RUN/checkpoints/iter_N``): its ``noise.*`` head tensors, the ``noise``
  section and ``rollout.stochastic_steps`` of ``RUN/config.yaml``, and training step ``N`` (the
  step its next rollout would use: SCAN's floor as the policy would next explore);
- a checkpoint without a noise head (the SFT policy an RL run started from) given that run's
  folder (``noise_run``; the step-0 point of an experiment's RL curve): the run's noise as its
  first rollout drew it, the head as the trainer initialises it, training step 0;
- anything else is an error: an SFT policy has no exploration noise of its own.

Every episode draws its chain from its own generator seeded by the episode's env seed, so an
episode gets the same noise however episodes are dealt to workers or Ray actors, and an
evaluation replays exactly (with the pinned thread count).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, get_args

import numpy as np
import torch
from safetensors.torch import load_file

from savla import config as config_lib
from savla.errors import SavlaError
from savla.models.noise import ExplorationNoise, NoiseConfig
from savla.rl.chain import StochasticSteps, sample_chain
from savla.rl.rollout import take_obs
from savla.utils.seeding import EpisodeGenerators, episode_generator  # noqa: F401 (episode_generator: re-exported)

HEADS_FILE, STATE_FILE, RUN_CONFIG = "heads.safetensors", "state.json", "config.yaml"


@dataclass(frozen=True)
class Exploration:
    """The noise of one evaluation: everything an actor needs beside the policy (picklable for Ray)."""

    noise: NoiseConfig
    head: dict[str, np.ndarray]  # the noise module's state dict (empty for sde)
    train_step: int  # SCAN's training step k
    stochastic_steps: StochasticSteps
    source: str  # where it came from, for the report

    def describe(self) -> dict[str, Any]:
        """What eval.json records about the noise that was used."""
        return {"mode": "policy", "noise": self.noise.mode, "train_step": self.train_step,
                "stochastic_steps": self.stochastic_steps, "source": self.source}


def _run_noise(run: Path) -> tuple[NoiseConfig, StochasticSteps, int]:
    """(noise section, rollout.stochastic_steps, seed) of an RL run folder's config.yaml.

    Only these keys are read, so a run saved by an older version with other sections still loads.
    """
    path = run / RUN_CONFIG
    if not path.is_file():
        raise SavlaError(f"'{run}' has no {RUN_CONFIG}; noise=policy needs the RL run folder the checkpoint came from")
    data = config_lib.load_yaml(path)
    noise = config_lib.from_dict(NoiseConfig, dict(data.get("noise") or {}), prefix="noise.")
    steps = (data.get("rollout") or {}).get("stochastic_steps", "all")
    if steps not in get_args(StochasticSteps):
        raise SavlaError(f"{path}: rollout.stochastic_steps must be one of {list(get_args(StochasticSteps))}, got {steps!r}")
    return noise, steps, int(data.get("seed", 0))


def read_exploration(checkpoint: str | Path, policy: Any, noise_run: str | Path = "") -> Exploration:
    """The exploration noise that ``noise=policy`` evaluates ``checkpoint`` with (see the module doc)."""
    ckpt = Path(checkpoint)
    if (ckpt / HEADS_FILE).is_file():
        if noise_run:
            raise SavlaError(f"'{ckpt}' is an RL checkpoint with its own noise head; drop noise_run")
        noise, steps, _ = _run_noise(ckpt.parent.parent)
        heads = load_file(str(ckpt / HEADS_FILE))
        head = {k[len("noise.") :]: v.numpy() for k, v in heads.items() if k.startswith("noise.")}
        step = int(json.loads((ckpt / STATE_FILE).read_text())["iteration"])
        return Exploration(noise, head, step, steps, f"{ckpt} (iteration {step})")
    if not noise_run:
        raise SavlaError(f"noise=policy needs an RL checkpoint (a checkpoints/iter_* folder of `savla train rl`); '{ckpt}' "
                         "has no noise head (an SFT policy?): evaluate it with noise=ode")
    noise, steps, seed = _run_noise(Path(noise_run))
    with torch.random.fork_rng():  # the head as the trainer builds it: right after torch.manual_seed(cfg.seed)
        torch.manual_seed(seed)
        fresh = ExplorationNoise(noise, policy.feature_width, int(policy.cfg.action_dim))
    head = {k: v.numpy() for k, v in fresh.state_dict().items()}
    return Exploration(noise, head, 0, steps, f"{noise_run} at its start (iteration 0)")


class ExplorationActor:
    """``act(obs, episodes)`` for :func:`savla.eval.evaluate.evaluate`: one sampled chain per worker,
    drawn from the generator of the episode it plays."""

    def __init__(self, policy: Any, exploration: Exploration) -> None:
        self.policy = policy
        self.exploration = exploration
        self.noise = ExplorationNoise(exploration.noise, policy.feature_width, int(policy.cfg.action_dim))
        self.noise.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in exploration.head.items()}, strict=True)
        self.noise.eval()
        self.generators = EpisodeGenerators()

    @torch.no_grad()
    def act(self, obs: dict[str, Any], episodes: list[int | None]) -> np.ndarray:
        """Env actions (B, H, A) in [-1, 1]; an idle worker (episode None) gets zeros.

        Each worker's prefix and chain are computed on their own (batch 1): an episode's numbers
        never depend on which episodes share the batch, so results agree exactly across
        ``num_envs`` and Ray shards (a batched matmul may round differently with the batch size).
        """
        policy, ex = self.policy, self.exploration
        cfg = policy.cfg
        out = torch.zeros(len(episodes), cfg.horizon, cfg.action_dim)  # (B, H, A) normalised
        for b, gen in enumerate(self.generators.for_batch(episodes)):
            if gen is None:
                continue
            prefix = policy.encode_prefix(policy.preprocess(take_obs(obs, [b])))  # (1, ...)
            sample = sample_chain(policy, self.noise, prefix, batch=1, n_exec=int(cfg.n_exec),
                                  train_step=ex.train_step, stochastic_steps=ex.stochastic_steps, generator=gen)
            out[b] = sample.actions[0].cpu()  # (H, A)
        return policy.unnormalize_actions(out.to(policy.device)).clamp(-1.0, 1.0).cpu().numpy()
