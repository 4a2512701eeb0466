"""The phase reward on synthetic geometry: phase order, hysteresis, closed-form shaping, bonus, batching."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from reward_trajectories import _geom, grasp_then_drop, hover_chatter, pick_place

from savla import config
from savla.errors import SavlaError
from savla.rewards import DenseRewardConfig, Phase, PhaseRewardTracker, SparseReward, VectorReward, make_reward


def run(traj, cfg=None):
    tracker = PhaseRewardTracker(cfg)
    tracker.reset(traj[0])
    rewards, phases, infos = [], [], []
    for g in traj[1:]:
        r, info = tracker.step(g)
        rewards.append(r)
        phases.append(info["phase_id"])
        infos.append(info)
    return np.array(rewards), np.array(phases), infos


def visited(phases) -> list[int]:
    return [int(p) for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]]


def test_pick_place_visits_phases_in_order():
    rewards, phases, infos = run(pick_place())
    assert visited(phases) == [Phase.REACH, Phase.PLACE, Phase.LEAVE]
    # every phase completed from its start to its end: 3 * lambda of shaping + the success bonus
    assert rewards.sum() == pytest.approx(3 * 0.3 + 1.0, abs=1e-6)
    assert sum(i["components"]["success"] for i in infos) == 1.0
    assert all(abs(i["components"]["dense"] + i["components"]["success"] - r) < 1e-6 for i, r in zip(infos, rewards))


def test_noisy_pick_place_still_in_order():
    for seed in range(3):
        rewards, phases, _ = run(pick_place(np.random.default_rng(seed), noise=0.002))
        assert visited(phases) == [Phase.REACH, Phase.PLACE, Phase.LEAVE]
        assert rewards.sum() > 1.5


def test_hovering_and_chattering_gripper_do_not_oscillate():
    for seed in range(3):
        _, phases, infos = run(hover_chatter(seed=seed))
        assert sum(i["switched"] for i in infos) == 0, visited(phases)


def test_place_falls_back_to_reach_once_after_a_stable_drop():
    cfg = DenseRewardConfig()
    _, phases, infos = run(grasp_then_drop(), cfg)
    assert visited(phases) == [Phase.REACH, Phase.PLACE, Phase.REACH]
    back = next(i for i, inf in enumerate(infos) if inf["switched"] and inf["phase_id"] == Phase.REACH)
    first_rest = 1 + 5 + 3 + 10 + 2  # trajectory index of the first resting step
    assert back + 1 >= first_rest + cfg.window - 1  # needs a full window of rest


def test_leave_is_final():
    traj = pick_place()
    dest = traj[-1]["dest_pos"]
    obj_far = dest + np.array([0.2, 0.0, 0.0], np.float32)
    # after the place, knock the object away from the destination and leave it there
    tail = [_geom(dest + [0, 0, 0.15], obj_far, dest, 1.0) for _ in range(20)]
    _, phases, _ = run(traj + tail)
    assert visited(phases) == [Phase.REACH, Phase.PLACE, Phase.LEAVE]


def test_closed_form_shaping_and_clip():
    obj, dest = [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]
    start = _geom([0.2, 0, 0], obj, dest, 1.0)
    steps = [_geom([0.1, 0, 0], obj, dest, 1.0), _geom([0.3, 0, 0], obj, dest, 1.0), _geom([0.15, 0, 0], obj, dest, 1.0)]
    rewards, _, infos = run([start, *steps], DenseRewardConfig(clip=None))
    # reach progress p = 1 - clip(d_ro / 0.2, 0, 1): 0 -> 0.5 -> 0 (clipped at 1.5) -> 0.25
    np.testing.assert_allclose(rewards, [0.15, -0.15, 0.075], atol=1e-6)
    np.testing.assert_allclose([i["progress"] for i in infos], [0.5, 0.0, 0.25], atol=1e-6)
    clipped, _, _ = run([start, *steps], DenseRewardConfig(clip=0.1))
    np.testing.assert_allclose(clipped, [0.1, -0.1, 0.075], atol=1e-6)
    default, _, _ = run([start, *steps])  # the method's clip of 0.1 is the default
    np.testing.assert_allclose(default, clipped, atol=1e-9)
    scaled, _, _ = run([start, *steps], DenseRewardConfig(lambda_=1.0, clip=None))
    np.testing.assert_allclose(scaled, [0.5, -0.5, 0.25], atol=1e-6)
    # a start closer than min_ref is normalised by min_ref: 0.01 -> 0 is half of the phase
    near, _, _ = run([_geom([0.01, 0, 0], obj, dest, 1.0), _geom([0.0, 0, 0], obj, dest, 1.0)], DenseRewardConfig(clip=None))
    np.testing.assert_allclose(near, [0.15], atol=1e-6)


def test_success_bonus_once_per_episode():
    obj, dest = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
    g = [_geom([0.1, 0, 0], obj, dest, 1.0, success=s) for s in (False, True, False, True, True)]
    rewards, _, infos = run(g, DenseRewardConfig(lambda_=0.0))
    assert rewards.tolist() == [1.0, 0.0, 0.0, 0.0]
    tracker = PhaseRewardTracker(DenseRewardConfig(lambda_=0.0))
    tracker.reset(g[0])
    assert tracker.step(g[1])[0] == 1.0
    tracker.reset(g[0])
    assert tracker.step(g[1])[0] == 1.0  # reset starts a new episode
    tracker.reset(g[1])  # an episode that starts solved earns nothing
    assert tracker.step(g[1])[0] == 0.0


def _stack(geoms):
    return {k: np.stack([np.asarray(g[k]) for g in geoms]) for k in geoms[0]}


def test_vector_matches_per_env_trackers_with_individual_resets():
    trajs = [pick_place(), grasp_then_drop(), hover_chatter(60, seed=1)]
    n = len(trajs)
    length = 80
    # each env replays its trajectory from the start whenever it runs out (an autoreset)
    vec = VectorReward(n)
    trackers = [PhaseRewardTracker() for _ in range(n)]
    pos = [0] * n
    vec.reset(_stack([t[0] for t in trajs]))
    for tr, t in zip(trackers, trajs):
        tr.reset(t[0])
    for _ in range(length):
        reset_mask = np.zeros(n, bool)
        geoms = []
        for i, t in enumerate(trajs):
            pos[i] += 1
            if pos[i] == len(t):
                pos[i], reset_mask[i] = 0, True
            geoms.append(t[pos[i]])
        rewards, info = vec.step(_stack(geoms), reset_mask=reset_mask)
        for i, tr in enumerate(trackers):
            if reset_mask[i]:
                tr.reset(geoms[i])
                expect, phase = 0.0, int(tr.phase)
            else:
                expect, tinfo = tr.step(geoms[i])
                phase = tinfo["phase_id"]
            assert rewards[i] == pytest.approx(expect, abs=1e-7)
            assert info["phase"][i] == phase
    assert rewards.dtype == np.float32 and rewards.shape == (n,)


def test_list_of_dicts_and_missing_keys():
    traj = pick_place()
    vec = VectorReward(2)
    vec.reset([traj[0], traj[0]])
    r, _ = vec.step([traj[1], traj[1]])
    assert r.shape == (2,) and r[0] == r[1]
    bad = dict(traj[1])
    del bad["dest_pos"]
    with pytest.raises(SavlaError, match="dest_pos"):
        vec.step([bad, bad])
    with pytest.raises(ValueError, match="expected 2"):
        vec.step(traj[1])


def test_make_reward_and_sparse():
    assert isinstance(make_reward("dense", 3), VectorReward)
    sparse = make_reward("sparse", 2, DenseRewardConfig(success_bonus=2.0))
    assert isinstance(sparse, SparseReward)
    with pytest.raises(SavlaError, match="sparse' or 'dense"):
        make_reward("shaped", 1)  # type: ignore[arg-type]
    obj = [0.0, 0.0, 0.0]
    no, yes = _geom([0.1, 0, 0], obj, obj, 1.0, False), _geom([0.1, 0, 0], obj, obj, 1.0, True)
    sparse.reset(_stack([no, no]))
    assert sparse.step(_stack([yes, no]))[0].tolist() == [2.0, 0.0]
    assert sparse.step(_stack([yes, yes]))[0].tolist() == [0.0, 2.0]
    assert sparse.step(_stack([yes, yes]), reset_mask=np.array([True, False]))[0].tolist() == [0.0, 0.0]
    assert sparse.step(_stack([no, no]))[0].tolist() == [0.0, 0.0]  # env 0 restarted solved: nothing


def test_config_validation():
    with pytest.raises(ValueError, match="window"):
        DenseRewardConfig(window=1)
    with pytest.raises(ValueError, match="empty_below < closed_below <= open_above"):
        DenseRewardConfig(closed_below=0.95, open_above=0.9)
    with pytest.raises(ValueError, match="clip"):
        DenseRewardConfig(clip=0.0)
    with pytest.raises(SavlaError, match="lambda_"):
        config.from_dict(DenseRewardConfig, {"lambda_": -1.0})
    cfg = config.from_dict(DenseRewardConfig, {"lambda_": 0.5, "clip": 0.05})
    assert dataclasses.asdict(cfg)["clip"] == 0.05
