"""A run whose set-up fails part-way leaves no env workers or learner actors behind."""

from pathlib import Path

import pytest

from savla.envs import EnvConfig
from savla.models.policy import FlowMatchingPolicy, PolicyConfig
from savla.rl import trainer
from savla.rl.config import RLConfig


class _Closable:
    def __init__(self) -> None:
        self.closed = 0

    def close(self) -> None:
        self.closed += 1


def _policy() -> FlowMatchingPolicy:
    return FlowMatchingPolicy(PolicyConfig(vision="vit", vit_width=32, vit_depth=1, width=32, heads=2, prefix_depth=1,
                                           expert_depth=1, max_lang_tokens=8, fusion_heads=2))


def test_build_closes_the_learner_when_the_collector_cannot_start(monkeypatch: pytest.MonkeyPatch) -> None:
    learner = _Closable()
    monkeypatch.setattr(trainer, "make_learner", lambda *a, **k: learner)

    def no_collector(*a, **k):  # noqa: ANN002, ANN003, ANN202
        raise RuntimeError("env workers failed to start")

    monkeypatch.setattr(trainer, "make_collector", no_collector)
    with pytest.raises(RuntimeError, match="env workers failed"):
        trainer.build(RLConfig(device="cpu"), _policy(), [], 10, EnvConfig())
    assert learner.closed == 1


def test_a_run_that_cannot_load_its_state_closes_collector_and_learner(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    learner, collector = _Closable(), _Closable()
    monkeypatch.setattr(trainer, "make_learner", lambda *a, **k: learner)
    monkeypatch.setattr(trainer, "make_collector", lambda *a, **k: collector)
    start = trainer.RunStart(policy=_policy(), env=EnvConfig(), specs=[], steps_per_episode=10, state={"ppo": {}})
    monkeypatch.setattr(trainer, "start_run", lambda *a, **k: start)

    def bad_heads(*a, **k):  # noqa: ANN002, ANN003, ANN202
        raise ValueError("heads do not match")

    monkeypatch.setattr(trainer, "_load_heads", bad_heads)
    with pytest.raises(ValueError, match="heads do not match"):
        trainer.train_rl(RLConfig(device="cpu"), None, tmp_path / "run")
    assert (collector.closed, learner.closed) == (1, 1)


def test_the_learner_is_closed_even_when_closing_the_collector_fails() -> None:
    learner = _Closable()

    class _Broken:
        def close(self) -> None:
            raise BrokenPipeError("worker gone")

    parts = trainer.RLParts(None, None, None, learner, _Broken(), None, None)
    with pytest.raises(BrokenPipeError):
        trainer.close_parts(parts)
    assert learner.closed == 1
