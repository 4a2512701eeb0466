"""The collector on a scripted env: mid-chunk ends, termination vs truncation, bootstrap values."""

from __future__ import annotations

from dataclasses import dataclass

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
from savla.rl.ppo import PPO, PPOConfig
from savla.rl.trainer import train_iteration
from savla.rl.rollout import RolloutCollector, RolloutConfig


@dataclass(frozen=True)
class Spec:
    task: str
    family: str = "none"
    level: int = 0
    sample: int = 0
    env_seed: int | None = None
    scale: float = 1.0  # rollout.curriculum's fraction (tests/rl/test_curriculum.py)


class ScriptedEnv(gym.Env):
    """Even reset seeds: success (terminated) at step 7; odd seeds: time limit at step 12."""

    def __init__(self, task: str, env: object = None) -> None:
        self.observation_space = gym.spaces.Dict({"proprio": gym.spaces.Box(-np.inf, np.inf, (7,), np.float32)})
        self.action_space = gym.spaces.Box(-1, 1, (7,), np.float32)

    def _obs(self):
        return {"proprio": np.array([self.steps / 10, self.kind, 0.3, -0.2, 0.1, 0, 0], np.float32)}

    def _info(self, success: bool):
        z = np.zeros(3, np.float32)
        geo = {"eef_pos": z, "obj_pos": z, "dest_pos": z + 1, "gripper_opening": 1.0, "grasped": False,
               "obj_contact": False, "success": success}
        return {"geometry": geo, "success": success}

    def reset(self, *, seed=None, options=None):
        self.kind, self.steps = (seed or 0) % 2, 0
        return self._obs(), self._info(False)

    def step(self, action):
        self.steps += 1
        success = self.kind == 0 and self.steps == 7
        return self._obs(), 0.0, success, self.kind == 1 and self.steps == 12, self._info(success)


def _vec(n: int) -> gym.vector.VectorEnv:
    return gym.vector.SyncVectorEnv([lambda: ChunkEnv(EpisodeEnv(Spec("t"), ScriptedEnv), 5) for _ in range(n)],
                                    autoreset_mode=gym.vector.AutoresetMode.DISABLED)


def _collector(chunks: int = 4, mode: str = "sde", pipeline: bool = False, n: int = 2, specs=None, value_cfg=None, wrap=None,
               **rollout):
    rollout.setdefault("prefix_precision", "fp32")  # the same numbers on every CPU (auto follows the CPU's AMX)
    torch.manual_seed(0)
    vec = [_vec(n // 2), _vec(n - n // 2)] if pipeline else _vec(n)
    vec = wrap(vec) if wrap else vec
    reward = [make_reward("sparse", n // 2), make_reward("sparse", n - n // 2)] if pipeline else make_reward("sparse", n)
    policy = DoubleVLA(DoubleConfig())
    noise = ExplorationNoise(NoiseConfig(mode=mode), policy.cfg.dim, 7)
    value = ValueHead(policy.cfg.dim, value_cfg)
    torch.nn.init.normal_(value.net[-1].weight)
    cfg = RolloutConfig(num_envs=n, chunks_per_iter=chunks, asynchronous=False, pipeline=pipeline, **rollout)
    return RolloutCollector(vec, policy, noise, value, reward, specs or [Spec("t")], cfg, seed=0, episode_steps=12)


@pytest.mark.parametrize("pipeline", [False, True])
def test_chunk_boundaries_termination_and_truncation(pipeline: bool) -> None:
    col = _collector(pipeline=pipeline)
    try:
        buf, stats = col.collect(0)
    finally:
        col.close()
    raw = buf.raw()
    # env 0: terminates mid-chunk 1 (step 7), restarts at chunk 2, terminates again in chunk 3
    assert raw["terminated"][:, 0].tolist() == [False, True, False, True]
    assert raw["episode_end"][:, 0].tolist() == [False, True, False, True]
    assert raw["rewards"][:, 0].tolist() == [0.0, 1.0, 0.0, 1.0]
    assert raw["next_values"][1, 0] == 0 and raw["next_values"][3, 0] == 0
    # env 1: time limit mid-chunk 2 (step 12): bootstrapped with V(final obs), not V(next episode start)
    assert not raw["terminated"][:, 1].any()
    assert raw["episode_end"][:, 1].tolist() == [False, False, True, True]
    torch.testing.assert_close(raw["next_values"][:2, 1], raw["values"][1:3, 1])
    final_obs = {"proprio": np.array([[1.2, 1, 0.3, -0.2, 0.1, 0, 0]], np.float32)}
    v_final = col.value(col.policy.encode_prefix(col.policy.preprocess(final_obs)).pooled)[0]
    torch.testing.assert_close(raw["next_values"][2, 1], v_final)
    assert raw["next_values"][2, 1] != raw["values"][3, 1]
    assert stats["rollout/episodes"] == 3 and stats["rollout/success_rate"] == 2 / 3
    assert stats["rollout/env_steps"] == 7 + 7 + 12 + 5


@pytest.mark.parametrize("pipeline", [False, True])
def test_a_time_aware_value_reads_the_elapsed_time_and_ends_at_the_limit(pipeline: bool) -> None:
    """value.time_input: each decision's value reads the fraction of the 12-step limit used; the time
    limit bootstraps nothing (success counts only within it), the rollout's own end still bootstraps."""
    from savla.models.value import ValueHeadConfig

    col = _collector(pipeline=pipeline, value_cfg=ValueHeadConfig(time_input=True))
    try:
        buf, _ = col.collect(0)
    finally:
        col.close()
    raw, data = buf.raw(), buf.finish(0.99, 0.95)
    elapsed = data.elapsed.reshape(4, 2)  # t-major rows
    # env 0: success at step 7 (in chunk 1), a new episode from chunk 2; env 1: the limit at step 12 (chunk 2)
    torch.testing.assert_close(elapsed[:, 0], torch.tensor([0, 5, 0, 5]) / 12.0)
    torch.testing.assert_close(elapsed[:, 1], torch.tensor([0, 5, 10, 0]) / 12.0)
    assert raw["episode_end"][2, 1] and not raw["terminated"][2, 1] and raw["next_values"][2, 1] == 0
    obs = {"proprio": np.array([[0.5, 1, 0.3, -0.2, 0.1, 0, 0]], np.float32)}  # env 1 after 5 steps of its next episode
    pooled = col.policy.encode_prefix(col.policy.preprocess(obs)).pooled
    torch.testing.assert_close(raw["next_values"][3, 1], col.value(pooled, torch.tensor([5 / 12]))[0])
    assert col.value(pooled, torch.tensor([0.0]))[0] != col.value(pooled, torch.tensor([1.0]))[0]  # it reads the time
    torch.testing.assert_close(raw["values"][:, 1], torch.stack([col.value(col.policy.encode_prefix(col.policy.preprocess(
        {"proprio": np.array([[k / 10, 1, 0.3, -0.2, 0.1, 0, 0]], np.float32)})).pooled, torch.tensor([k / 12]))[0]
        for k in (0, 5, 10, 0)]))
    with pytest.raises(ValueError, match="pass elapsed"):
        col.value(pooled)


class _DropsWorker1AtChunk1(gym.vector.VectorWrapper):
    """Reports env 1's episode lost with a dead worker in the second chunk, as the worker pool does
    (truncated at the last observation, ``info["dropped"]``)."""

    calls = 0

    def set_attr(self, name, values):
        self.env.set_attr(name, values)

    def step(self, actions):
        obs, rew, term, trunc, info = self.env.step(actions)
        self.calls += 1
        dropped = np.zeros(self.num_envs, bool)
        if self.calls == 2:
            dropped[1], trunc = True, trunc | dropped | np.array([False, True])
        return obs, rew, term, trunc, {**info, "dropped": dropped}


def test_a_time_aware_value_bootstraps_an_episode_lost_with_its_worker() -> None:
    """A dropped episode was cut, not ended at its time limit: with value.time_input it bootstraps
    V(last observation, time used), not 0, and it is counted, not scored."""
    from savla.models.value import ValueHeadConfig

    col = _collector(value_cfg=ValueHeadConfig(time_input=True), wrap=_DropsWorker1AtChunk1)
    try:
        buf, stats = col.collect(0)
    finally:
        col.close()
    raw = buf.raw()
    assert raw["episode_end"][1, 1] and not raw["terminated"][1, 1]
    obs = {"proprio": np.array([[1.0, 1, 0.3, -0.2, 0.1, 0, 0]], np.float32)}  # env 1 after 10 steps
    pooled = col.policy.encode_prefix(col.policy.preprocess(obs)).pooled
    torch.testing.assert_close(raw["next_values"][1, 1], col.value(pooled, torch.tensor([10 / 12]))[0])
    assert raw["next_values"][1, 1] != 0
    assert stats["rollout/dropped_episodes"] == 1
    assert stats["rollout/episodes"] == 2  # env 0's two successes; the dropped one is not scored


def test_an_update_trains_the_time_aware_value_on_the_stored_times() -> None:
    from savla.models.value import ValueHeadConfig

    col = _collector(mode="flow_noise", n=4, value_cfg=ValueHeadConfig(time_input=True))
    ppo = PPO(col.policy, col.noise, col.value, PPOConfig(num_minibatches=2, update_epochs=2, ratio_level="dim"), n_exec=5)
    time_weights = col.value.net[1].weight[:, -1].clone()  # the first layer's column that reads the time
    try:
        stats = train_iteration(col, ppo, 0, torch.Generator().manual_seed(0))
    finally:
        col.close()
    assert stats["train/first_ratio_max_dev"] < 1e-4 and np.isfinite(stats["train/v_loss"])
    assert (col.value.net[1].weight[:, -1] != time_weights).any()


def test_replayed_rollouts_join_the_next_updates_weighted_by_their_own_behaviour() -> None:
    """ppo.replay_rollouts=1: the second update learns from both rollouts, the older one's ratio factors
    weighted by pi_update_start / pi_behaviour (no longer 1 once the policy moved); the first ratio is
    still 1, since it is taken against the learner at the update's start."""
    col = _collector(mode="flow_noise", n=4)
    ppo = PPO(col.policy, col.noise, col.value,
              PPOConfig(lr_policy=1e-3, num_minibatches=2, update_epochs=2, ratio_level="dim", replay_rollouts=1), n_exec=5)
    assert ppo.use_proximal  # implied by the replay, with no policy lag
    gen = torch.Generator().manual_seed(0)
    try:
        first = train_iteration(col, ppo, 0, gen)
        second = train_iteration(col, ppo, 1, gen)
        third = train_iteration(col, ppo, 2, gen)
    finally:
        col.close()
    rows = 4 * 4  # 4 chunk steps x 4 envs per rollout
    assert (first["train/replayed_rows"], second["train/replayed_rows"], third["train/replayed_rows"]) == (0, rows, rows)
    assert len(ppo.replay) == 1  # only the newest earlier rollout is kept
    assert first["train/behaviour_weight_mean"] == pytest.approx(1.0)
    assert abs(second["train/behaviour_weight_mean"] - 1.0) > 1e-4
    assert max(first["train/first_ratio_max_dev"], second["train/first_ratio_max_dev"]) < 1e-4
    with pytest.raises(ValueError, match="replay_rollouts needs ppo.proximal"):
        PPOConfig(replay_rollouts=1, proximal="behaviour")
    with pytest.raises(ValueError, match="replay_rollouts must be >= 0"):
        PPOConfig(replay_rollouts=-1)


def test_replayed_rows_travel_in_the_checkpoint_state() -> None:
    """ppo.replay_rollouts: the rows the next update would replay are in PPO's state (what the trainer's
    checkpoint saves), so a resumed run's first update replays them as the uninterrupted run's does."""
    import io

    col = _collector(mode="flow_noise", n=4)
    cfg = PPOConfig(lr_policy=1e-3, num_minibatches=2, update_epochs=2, ratio_level="dim", replay_rollouts=1)
    ppo = PPO(col.policy, col.noise, col.value, cfg, n_exec=5)
    gen = torch.Generator().manual_seed(0)
    try:
        train_iteration(col, ppo, 0, gen)
        buf = io.BytesIO()
        torch.save(ppo.state_dict(), buf)  # as rl/checkpoint.py writes trainer.pt
        buf.seek(0)
        resumed = PPO(col.policy, col.noise, col.value, cfg, n_exec=5)
        resumed.load_state_dict(torch.load(buf, weights_only=False))
        (saved,), (loaded,) = ppo.replay, resumed.replay
        for name in ("chain", "stochastic", "log_prob_terms", "values", "advantages", "returns"):
            assert torch.equal(getattr(saved, name), getattr(loaded, name)), name
        assert torch.equal(saved.prefix.pooled, loaded.prefix.pooled)
        stats = train_iteration(col, resumed, 1, gen)
    finally:
        col.close()
    assert stats["train/replayed_rows"] == 16  # the first update after the resume learns from both rollouts
    assert "replay" not in PPO(col.policy, col.noise, col.value, PPOConfig(), n_exec=5).state_dict()  # default: nothing more saved


def test_the_value_head_keeps_its_weight_names_and_takes_one_more_input_with_the_time() -> None:
    from savla.models.value import ValueHeadConfig

    plain, timed = ValueHead(16), ValueHead(16, ValueHeadConfig(time_input=True))
    assert list(plain.state_dict()) == list(timed.state_dict())  # checkpoints of either kind load by the same names
    assert plain.net[1].weight.shape == (256, 16) and timed.net[1].weight.shape == (256, 17)
    x = torch.randn(3, 16)
    torch.testing.assert_close(plain(x, torch.rand(3)), plain(x))  # a head without the time ignores it


@pytest.mark.parametrize(("level", "pipeline", "precision"),
                         [("chunk", False, "fp32"), ("step", False, "fp32"), ("dim", False, "fp32"),
                          ("dim", True, "fp32"), ("dim", False, "bf16"), ("chunk", True, "bf16")])
def test_first_minibatch_ratio_is_one_and_update_moves_policy(level: str, pipeline: bool, precision: str) -> None:
    """The log-probs stored at rollout are those the update recomputes for the policy that acted:
    also with the pipelined groups and with the prefix encoded in bfloat16 (the update reads the
    same cached prefix)."""
    col = _collector(mode="flow_noise", pipeline=pipeline, n=4, prefix_precision=precision)
    assert col.prefix_bf16 == (precision == "bf16")
    ppo = PPO(col.policy, col.noise, col.value,
              PPOConfig(lr_policy=1e-3, num_minibatches=2, update_epochs=2, ratio_level=level), n_exec=5)
    before = [p.clone() for p in col.policy.parameters()]
    try:
        stats = train_iteration(col, ppo, 0, torch.Generator().manual_seed(0))
    finally:
        col.close()
    assert stats["train/first_ratio_max_dev"] < 1e-4
    assert stats["train/minibatches"] == 4
    assert any((a != b).any() for a, b in zip(before, col.policy.parameters()))


def test_partition_deals_whole_cells() -> None:
    from savla.rl.rollout import partition_specs

    specs = [Spec(t, f, 1, s) for t in ("a", "b") for f in ("camera", "layout", "none") for s in range(3)]
    pools = partition_specs(specs, 4)
    assert sorted(map(repr, (x for p in pools for x in p))) == sorted(map(repr, specs))
    for pool in pools:
        assert len({(x.task, x.family) for x in pool}) <= 2  # 6 cells over 4 workers
    few = partition_specs(specs[:3], 2)  # one cell, two workers: both play it
    assert few[0] == few[1] == specs[:3]


@pytest.mark.parametrize("pipeline", [False, True])
def test_grouped_starts_rotate_through_the_pool_and_label_the_groups(pipeline: bool) -> None:
    specs = [Spec("t", sample=0), Spec("t", sample=1), Spec("t", sample=2)]  # one cell: every worker's pool
    col = _collector(chunks=3, n=4, specs=specs, pipeline=pipeline, grouped_starts=True)
    try:
        for it in range(4):
            buf, _ = col.collect(it)
            assert buf.group_ids.tolist() == [it % 3] * 4  # all four workers started entry it mod 3
    finally:
        col.close()
    col = _collector(chunks=3, n=4, specs=specs, pipeline=pipeline)  # default: each worker draws its start
    try:
        drawn = {tuple(col.collect(it)[0].group_ids.tolist()) for it in range(4)}
    finally:
        col.close()
    assert any(len(set(ids)) > 1 for ids in drawn)


def test_pinned_start_replays_one_initial_state_and_start_success_counts_each_start_once() -> None:
    # ScriptedEnv succeeds (at step 7) from even reset seeds and times out (step 12) from odd ones;
    # the collector passes a new seed to every episode, a pinned spec overrides it.
    col = _collector(chunks=3, n=4, specs=[Spec("t", env_seed=4)])
    try:
        _, stats = col.collect(0)
    finally:
        col.close()
    assert stats["rollout/start_success_rate"] == 1.0
    assert stats["rollout/episodes"] == 4  # second episodes (started at step 10) are cut by the rollout end
    col = _collector(chunks=3, n=4)
    try:
        _, stats = col.collect(0)
    finally:
        col.close()
    assert stats["rollout/start_success_rate"] == 0.5  # seeds 0..3: two even, two odd


def test_group_advantage_scores_only_first_episodes() -> None:
    col = _collector(chunks=4, n=4, mode="flow_noise", specs=[Spec("t", sample=0), Spec("t", sample=1)], grouped_starts=True)
    try:
        buf, _ = col.collect(0)
    finally:
        col.close()
    raw = buf.raw()
    gae_data = buf.finish(0.99, 0.95)
    data = buf.finish(0.99, 0.95, advantage="group")
    # even workers succeed at step 7 (chunk 1) and start a second episode; odd ones run 12 steps (chunk 2)
    ends = raw["episode_end"].long()
    first = ((ends.cumsum(0) - ends) == 0).reshape(-1)
    assert len(data) == int(first.sum()) == 2 * 2 + 2 * 3
    torch.testing.assert_close(data.values, gae_data.values[first])
    torch.testing.assert_close(data.returns, gae_data.returns[first])
    rows = data.advantages
    assert rows.abs().sum() > 0 and abs(float(rows[:4].sum())) < 1e-5  # t=0: the four plays of one start, centred


def test_monitors_give_success_per_training_cell_and_std_per_denoising_step() -> None:
    # two cells with opposite outcomes: pinned even seed (succeeds) vs pinned odd seed (times out)
    specs = [Spec("t", env_seed=4), Spec("u", family="camera", level=3, env_seed=5)]
    col = _collector(chunks=3, n=4, specs=specs, mode="flow_noise", stochastic_steps="last")
    try:
        _, stats = col.collect(0)
    finally:
        col.close()
    assert stats["rollout/start_success/t/none"] == 1.0
    assert stats["rollout/start_success/u/camera:3"] == 0.0
    K = DoubleConfig().num_steps
    assert f"noise/std_step{K - 1}" in stats and stats[f"noise/std_step{K - 1}"] > 0
    assert not any(f"noise/std_step{k}" in stats for k in range(K - 1))  # only the last step drew noise
    assert stats[f"noise/std_step{K - 1}"] == pytest.approx(stats["noise/std_mean"], rel=1e-5)


def _first_starts(col: RolloutCollector, iterations: range) -> list[int]:
    """The training-episode index every worker started each iteration with."""
    return [i for it in iterations for i in col.collect(it)[0].group_ids.tolist()]


def test_failure_weighted_starts_play_the_failing_start_more_and_resume_exactly() -> None:
    # pinned seed 0 succeeds (ScriptedEnv: even seeds), pinned seed 1 times out: one solved, one failing start
    specs = [Spec("t", sample=0, env_seed=0), Spec("t", sample=1, env_seed=1)]
    opts = dict(chunks=3, n=4, specs=specs, start_floor=0.05, start_success_decay=0.5)
    col = _collector(**opts)
    try:
        uniform = _first_starts(col, range(10))
    finally:
        col.close()
    assert 0.3 <= np.mean(uniform) <= 0.7  # index 1 = the failing start
    col = _collector(start_sampling="failures", **opts)
    try:
        weighted = _first_starts(col, range(4))
        estimate = dict(col.start_success)  # what iteration 4's first starts are drawn by
        buf, stats = col.collect(4)
        p = np.array([opts["start_floor"] + 1 - estimate.get(i, 0.0) for i in (0, 1)])
        p /= p.sum()
        drawn = buf.group_ids.numpy()
        np.testing.assert_allclose(col.groups[0].first_weights, 1 / (2 * p[drawn]))  # uniform / drawn probability
        state = col.state_dict()
        later = _first_starts(col, range(5, 10))
    finally:
        col.close()
    assert col.start_success[0] > 0.9 and col.start_success[1] == 0.0  # running estimates of the two starts
    assert stats["rollout/starts_estimated_solved"] == 1.0 and 0.4 < stats["rollout/start_estimate_mean"] < 0.5
    assert np.mean(later) >= 0.8  # solved start: weight 0.05 + 1 - s against 1.05 for the failing one
    assert 0 in weighted + later  # the solved start is still played
    resumed = _collector(start_sampling="failures", **opts)
    try:
        resumed.load_state_dict(state)
        assert _first_starts(resumed, range(5, 10)) == later
    finally:
        resumed.close()


def test_failure_weighted_starts_cross_cells_only_with_one_pool_for_all_workers() -> None:
    # two cells, one start each: "t" solved (even pinned seed), "u" failing (odd); 4 workers, 2 per cell
    specs = [Spec("t", env_seed=0), Spec("u", family="camera", level=3, env_seed=1)]
    opts = dict(chunks=3, n=4, specs=specs, start_sampling="failures", start_floor=0.05, start_success_decay=0.5)
    col = _collector(**opts)  # start_pool=cell: each worker's pool is one cell, so each cell keeps 2 of 4 plays
    try:
        dealt = _first_starts(col, range(8))
    finally:
        col.close()
    assert np.mean(dealt) == 0.5
    col = _collector(start_pool="all", **opts)
    try:
        first = col.collect(0)[0].group_ids.tolist()
        pooled = _first_starts(col, range(1, 9))
    finally:
        col.close()
    assert set(first) <= {0, 1} and np.mean(pooled) >= 0.8  # the plays moved to the failing cell
    assert 0 in first + pooled  # the solved cell is still played


def test_one_pool_for_all_workers_holds_every_episode() -> None:
    from savla.rl.rollout import partition_specs

    specs = [Spec(t, f, 1, s) for t in ("a", "b") for f in ("camera", "none") for s in range(2)]
    assert partition_specs(specs, 3, "all") == [specs] * 3
    with pytest.raises(ValueError, match="rollout.start_pool"):
        RolloutConfig(start_pool="task")


@pytest.mark.parametrize(("key", "value"), [("start_sampling", "hardest"), ("start_floor", 0.0), ("start_success_decay", 1.0)])
def test_start_sampling_settings_are_checked(key: str, value: object) -> None:
    with pytest.raises(ValueError, match=f"rollout.{key}"):
        RolloutConfig(**{key: value})
