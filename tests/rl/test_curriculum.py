"""The perturbation curriculum (``rollout.curriculum``): its schedule, its checks, and a collector
that plays each training start at the iteration's fraction while tallying it as the cell's own."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from double import DoubleConfig, DoubleVLA
from savla.envs.episodes import EpisodeEnv
from savla.models.noise import ExplorationNoise, NoiseConfig
from savla.models.value import ValueHead
from savla.rewards import make_reward
from savla.rl.chunk_env import ChunkEnv
from savla.rl.config import RLConfig
from savla.rl.curriculum import CurriculumConfig
from savla.rl.engines.config import EngineConfig
from savla.rl.rollout import RolloutCollector, RolloutConfig
from test_rollout import Spec


def test_the_fraction_grows_linearly_in_steps_then_stays_whole():
    c = CurriculumConfig(families=["robot_init"], start=0.25, iterations=100, step=0.05)
    assert [c.scale(k) for k in (0, 10, 50, 99, 100, 400)] == pytest.approx([0.25, 0.30, 0.60, 0.95, 1.0, 1.0])
    assert CurriculumConfig().scale(0) == 1.0 and not CurriculumConfig().enabled
    grown = c.apply(Spec("t", "robot_init", 3, 1), c.scale(0))
    assert grown == Spec("t", "robot_init", 3, 1, scale=0.25)
    assert c.apply(Spec("t", "camera", 3, 1), 0.25).scale == 1.0  # other families play their own offset
    assert c.apply(Spec("t", "robot_init", 3, 1), c.scale(100)).scale == 1.0


def test_the_gated_fraction_steps_up_only_after_iterations_that_succeeded_enough():
    c = CurriculumConfig(families=["robot_init"], mode="gated", start=0.25, step=0.25, gate=0.5)
    assert c.next_gated(0.25, 0.5) == 0.5 and c.next_gated(0.25, 0.49) == 0.25
    assert c.next_gated(0.25, float("nan")) == 0.25  # no curriculum play ended: no step
    assert c.next_gated(1.0, 1.0) == 1.0


def test_a_start_steps_up_after_its_own_window_of_plays_succeeded_enough():
    c = CurriculumConfig(families=["robot_init"], mode="per_start", start=0.5, step=0.25, gate=0.5, window=2)
    assert c.next_per_start(0.5, [True]) == (0.5, [True])  # one play: not a window yet
    assert c.next_per_start(0.5, [True, False]) == (0.75, [])  # 1 of 2 >= 0.5: up, with a fresh record
    assert c.next_per_start(0.5, [True, False, False]) == (0.5, [False, False])  # reads the last 2 only
    assert c.next_per_start(1.0, [True, True]) == (1.0, [True, True])  # whole: never past it


def test_with_a_down_gate_a_start_that_fails_its_window_steps_back_but_never_below_start():
    c = CurriculumConfig(families=["robot_init"], mode="per_start", start=0.5, step=0.25, gate=0.75, window=4, down_gate=0.25)
    assert c.next_per_start(0.75, [False, False, True]) == (0.75, [False, False, True])  # not a window yet
    assert c.next_per_start(0.75, [False, True, False, False]) == (0.5, [])  # 1 of 4 <= 0.25: down, fresh record
    assert c.next_per_start(0.75, [True, False, True, False]) == (0.75, [True, False, True, False])  # 2 of 4: stays
    assert c.next_per_start(0.75, [True, True, True, False]) == (1.0, [])  # 3 of 4: up
    assert c.next_per_start(1.0, [False] * 4) == (0.75, [])  # the whole offset lost: back a step
    assert c.next_per_start(0.5, [False] * 4) == (0.5, [False] * 4)  # at start: never below it
    never = CurriculumConfig(families=["robot_init"], mode="per_start", start=0.5, step=0.25, gate=0.75, window=4)
    assert never.next_per_start(0.75, [False] * 4) == (0.75, [False] * 4)  # no down_gate: never down
    g = CurriculumConfig(families=["robot_init"], mode="gated", start=0.25, step=0.25, gate=0.5, down_gate=0.1)
    assert g.next_gated(0.75, 0.05) == 0.5 and g.next_gated(0.75, 0.3) == 0.75 and g.next_gated(0.25, 0.0) == 0.25
    assert g.next_gated(0.75, float("nan")) == 0.75  # no curriculum play ended: no step


@pytest.mark.parametrize("kw, match", [
    ({"families": ["layout"]}, "cannot be scaled"),
    ({"families": ["robot_init"], "gate": 0.5, "down_gate": 0.5}, "down_gate must be in"),
    ({"families": ["robot_init"], "down_gate": -0.1}, "down_gate must be in"),
    ({"families": ["robot_init"], "start": 1.5}, "start must be in"),
    ({"families": ["robot_init"], "iterations": 0}, "iterations must be"),
    ({"families": ["robot_init"], "step": 0.0}, "step must be in"),
    ({"families": ["robot_init"], "mode": "adaptive"}, "linear, gated or per_start"),
    ({"families": ["robot_init"], "mode": "per_start", "window": 0}, "window must be"),
    ({"families": ["robot_init"], "gate": 2.0}, "gate must be in"),
])
def test_a_bad_curriculum_is_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        CurriculumConfig(**kw)


def test_the_curriculum_needs_a_training_cell_of_its_family_on_the_tabletop():
    with pytest.raises(ValueError, match="no cell of rollout.perturb"):
        RolloutConfig(perturb=["none", "camera:3"], curriculum=CurriculumConfig(families=["robot_init"]))
    with pytest.raises(ValueError, match="tabletop suite only"):
        RolloutConfig(suite="libero_spatial", perturb=["robot_init:3"], curriculum=CurriculumConfig(families=["robot_init"]))


class RecordingEnv(gym.Env):
    """Records the reset options it is given; succeeds at step 3 (so episodes restart mid-iteration)."""

    seen: list[float] = []

    def __init__(self, task: str, env: object = None) -> None:
        self.observation_space = gym.spaces.Dict({"proprio": gym.spaces.Box(-np.inf, np.inf, (7,), np.float32)})
        self.action_space = gym.spaces.Box(-1, 1, (7,), np.float32)

    def _info(self, success: bool):
        z = np.zeros(3, np.float32)
        return {"geometry": {"eef_pos": z, "obj_pos": z, "dest_pos": z + 1, "gripper_opening": 1.0, "grasped": False,
                             "obj_contact": False, "success": success}, "success": success}

    def reset(self, *, seed=None, options=None):
        RecordingEnv.seen.append(float((options or {}).get("perturb_scale", 1.0)))
        self.steps = 0
        return {"proprio": np.zeros(7, np.float32)}, self._info(False)

    def step(self, action):
        self.steps += 1
        return {"proprio": np.full(7, self.steps / 10, np.float32)}, 0.0, self.steps == 3, False, self._info(self.steps == 3)


def _collector(start: Spec, curriculum: CurriculumConfig) -> RolloutCollector:
    vec = gym.vector.SyncVectorEnv([lambda: ChunkEnv(EpisodeEnv(start, RecordingEnv), 5) for _ in range(2)],
                                   autoreset_mode=gym.vector.AutoresetMode.DISABLED)
    torch.manual_seed(0)
    policy = DoubleVLA(DoubleConfig())
    cfg = RolloutConfig(num_envs=2, chunks_per_iter=3, asynchronous=False, prefix_precision="fp32", perturb=["robot_init:3"],
                        curriculum=curriculum)
    return RolloutCollector(vec, policy, ExplorationNoise(NoiseConfig(mode="sde"), policy.cfg.dim, 7), ValueHead(policy.cfg.dim),
                            make_reward("sparse", 2), [start], cfg, seed=0, episode_steps=12)


def test_the_collector_plays_the_iterations_fraction_and_tallies_the_cells_own_start():
    start = Spec("t", "robot_init", 3, 0, env_seed=0)
    col = _collector(start, CurriculumConfig(families=["robot_init"], start=0.0, iterations=4, step=0.25))
    try:
        for it, expected in ((0, 0.0), (2, 0.5), (4, 1.0)):
            RecordingEnv.seen = []
            _, stats = col.collect(it)
            assert len(RecordingEnv.seen) > 2 and set(RecordingEnv.seen) == {expected}  # restarts mid-iteration too
            assert stats["rollout/curriculum_scale"] == expected
            assert stats["rollout/start_success/t/robot_init:3"] == 1.0  # tallied as the cell it grows into
        assert col.specs == [start] and len(col.spec_index) == 1  # the scaled starts never become starts of their own
    finally:
        col.close()


def test_a_gated_collector_steps_after_successful_iterations_and_resumes_where_it_stood():
    """RecordingEnv's episodes all succeed, so every iteration passes the gate: 0.5 -> 0.75 -> 1.0."""
    start = Spec("t", "robot_init", 3, 0, env_seed=0)
    gated = CurriculumConfig(families=["robot_init"], mode="gated", start=0.5, step=0.25, gate=0.9)
    col = _collector(start, gated)
    try:
        played = []
        for it in range(2):
            RecordingEnv.seen = []
            _, stats = col.collect(it)
            played.append(set(RecordingEnv.seen))
            assert stats["rollout/curriculum_success"] == 1.0
        assert played == [{0.5}, {0.75}] and col.gated_scale == 1.0
        state = col.state_dict()
    finally:
        col.close()
    again = _collector(start, gated)  # a resumed run goes on at the fraction it had reached
    try:
        again.load_state_dict(state)
        RecordingEnv.seen = []
        _, stats = again.collect(2)
        assert set(RecordingEnv.seen) == {1.0} and stats["rollout/curriculum_scale"] == 1.0
    finally:
        again.close()


class ParityEnv(RecordingEnv):
    """Even pinned seeds succeed at step 3; odd ones fail at step 4 (time limit). Records (seed, fraction)."""

    plays: list[tuple[int, float]] = []

    def reset(self, *, seed=None, options=None):
        self.kind = (seed or 0) % 2
        ParityEnv.plays.append((self.kind, float((options or {}).get("perturb_scale", 1.0))))
        return super().reset(seed=seed, options=options)

    def step(self, action):
        obs, _, term, _, info = super().step(action)
        if self.kind:
            return obs, 0.0, False, self.steps == 4, self._info(False)
        return obs, 0.0, term, False, info


def test_per_start_fractions_move_the_solved_start_on_keep_the_failing_one_and_resume():
    easy, hard = Spec("t", "robot_init", 3, 0, env_seed=0), Spec("t", "robot_init", 3, 1, env_seed=1)
    cur = CurriculumConfig(families=["robot_init"], mode="per_start", start=0.5, step=0.25, gate=0.5, window=2)

    def make() -> RolloutCollector:
        vec = gym.vector.SyncVectorEnv([lambda: ChunkEnv(EpisodeEnv(easy, ParityEnv), 5) for _ in range(2)],
                                       autoreset_mode=gym.vector.AutoresetMode.DISABLED)
        torch.manual_seed(0)
        policy = DoubleVLA(DoubleConfig())
        cfg = RolloutConfig(num_envs=2, chunks_per_iter=3, asynchronous=False, prefix_precision="fp32",
                            perturb=["robot_init:3"], curriculum=cur)
        return RolloutCollector(vec, policy, ExplorationNoise(NoiseConfig(mode="sde"), policy.cfg.dim, 7),
                                ValueHead(policy.cfg.dim), make_reward("sparse", 2), [easy, hard], cfg, seed=0, episode_steps=12)

    col = make()
    try:
        ParityEnv.plays = []
        for it in range(4):
            _, stats = col.collect(it)
        state = col.state_dict()
    finally:
        col.close()
    assert col.start_scale[0] == 1.0 and col.start_scale.get(1, 0.5) == 0.5  # solved: whole; failing: where it began
    assert {s for k, s in ParityEnv.plays if k == 1} == {0.5}  # the failing start was only ever played at 0.5
    assert [s for k, s in ParityEnv.plays if k == 0][:2] == [0.5, 0.5] and (0, 1.0) in ParityEnv.plays
    assert stats["rollout/curriculum_scale"] == 0.75 and stats["rollout/curriculum_starts_whole"] == 1.0
    again = make()  # a resumed run plays each start at the fraction it had reached
    try:
        again.load_state_dict(state)
        ParityEnv.plays = []
        again.collect(4)
    finally:
        again.close()
    assert set(ParityEnv.plays) <= {(0, 1.0), (1, 0.5)} and len(ParityEnv.plays) > 2


@pytest.mark.parametrize("mode", ["gated", "per_start"])
def test_a_gated_curriculum_is_refused_where_workers_split_the_rollout(mode):
    rollout = RolloutConfig(perturb=["robot_init:3"], curriculum=CurriculumConfig(families=["robot_init"], mode=mode))
    with pytest.raises(ValueError, match="env_worker"):
        RLConfig(rollout=rollout, engine=EngineConfig(kind="ray", placement="env_worker"))
    RLConfig(rollout=rollout)  # local: fine
