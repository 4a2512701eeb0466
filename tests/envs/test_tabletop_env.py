"""The tabletop env keeps the Gymnasium API and the savla observation / info contract."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from savla.envs import contract, gym_id, list_tasks, make_env, parse_perturb
from savla.errors import SavlaError


def test_suite_has_ten_or_more_tasks_with_instructions():
    tasks = list_tasks()
    assert len(tasks) >= 10
    assert len(set(tasks)) == len(tasks)


def test_env_checker_passes(small_env):
    env = small_env("between-cube-plate", depth=True, camera_params=True, render_mode="rgb_array")
    check_env(env, skip_render_check=False)


def test_observation_and_info_follow_contract(small_env):
    env = small_env("right-cube-tray", image_size=24)
    obs, info = env.reset(seed=3)
    assert set(obs) == {*contract.VIEWS, "proprio", "instruction"}
    for v in contract.VIEWS:
        assert obs[v].shape == (24, 24, 3) and obs[v].dtype == np.uint8
        assert obs[v].std() > 5  # an actual picture, not a blank buffer
    assert obs["proprio"].shape == (contract.PROPRIO_DIM,) and obs["proprio"].dtype == np.float32
    assert obs["instruction"] == "pick up the right red cube and place it in the tray"
    assert env.observation_space.contains(obs)
    obs, reward, terminated, truncated, info = env.step(np.zeros(contract.ACTION_DIM, np.float32))
    geometry = info["geometry"]
    assert tuple(geometry) == contract.GEOMETRY_KEYS
    for key in ("eef_pos", "obj_pos", "dest_pos"):
        assert geometry[key].shape == (3,) and geometry[key].dtype == np.float32
    assert 0.0 <= geometry["gripper_opening"] <= 1.0
    assert info["success"] is geometry["success"] is False
    np.testing.assert_allclose(obs["proprio"][:3], geometry["eef_pos"], atol=1e-6)


def test_action_moves_the_hand_by_the_documented_scale(small_env):
    env = small_env()
    obs, info = env.reset(seed=0)
    start = info["geometry"]["eef_pos"].copy()
    for _ in range(3):
        obs, *_, info = env.step(np.array([1, 0, 0, 0, 0, 0, -1], np.float32))
    moved = info["geometry"]["eef_pos"] - start
    assert 0.12 < moved[0] < 0.16  # 3 steps x 5 cm, a little lag allowed
    assert abs(moved[1]) < 0.01 and abs(moved[2]) < 0.01


def test_gripper_closes_and_opens(small_env):
    env = small_env()
    env.reset(seed=0)
    for _ in range(5):
        *_, info = env.step(np.array([0, 0, 0, 0, 0, 0, 1], np.float32))
    assert info["geometry"]["gripper_opening"] < 0.1
    for _ in range(5):
        *_, info = env.step(np.array([0, 0, 0, 0, 0, 0, -1], np.float32))
    assert info["geometry"]["gripper_opening"] > 0.9


def test_truncates_at_max_steps(small_env):
    env = small_env(max_steps=4)
    env.reset(seed=0)
    flags = [env.step(np.zeros(7, np.float32))[3] for _ in range(4)]
    assert flags == [False, False, False, True]


def test_depth_and_camera_params_agree_with_the_image(small_env):
    """Projecting the target object with K and T lands on a pixel whose depth matches."""
    env = small_env("left-cube-plate", image_size=64, depth=True, camera_params=True)
    obs, info = env.reset(seed=1)
    K, T = obs["agentview_K"], obs["agentview_T"]
    world = np.append(info["geometry"]["obj_pos"], 1.0)
    cam = np.linalg.inv(T) @ world  # (4,) OpenCV camera frame
    assert cam[2] > 0
    u, v, _ = (K @ cam[:3]) / cam[2]
    depth = obs["agentview_depth"][int(v), int(u)]
    assert abs(depth - cam[2]) < 0.03  # the cube's front face is ~2 cm nearer than its centre
    pixel = obs["agentview"][int(v), int(u)].astype(int)
    assert pixel[0] > pixel[1] + 40  # and that pixel is red
    assert obs["wrist_T"].shape == (4, 4) and np.allclose(obs["wrist_T"][3], [0, 0, 0, 1])


def test_video_size_renders_a_larger_agentview_and_leaves_observations_bit_identical(small_env):
    plain = small_env("left-cube-plate", perturb="camera:3")
    video = small_env("left-cube-plate", perturb="camera:3", video_size=32)
    rng = np.random.default_rng(0)
    pairs = [plain.reset(seed=5, options={"sample": 2})[0], video.reset(seed=5, options={"sample": 2})[0]]
    for _ in range(4):
        a = rng.uniform(-1, 1, contract.ACTION_DIM).astype(np.float32)
        pairs.append(plain.step(a)[0])
        pairs.append(video.step(a)[0])
    for o_plain, o_video in zip(pairs[::2], pairs[1::2]):
        assert set(o_plain) == set(o_video)
        for k in contract.VIEWS + ("proprio",):
            assert np.array_equal(o_plain[k], o_video[k])
    frame = video.video_frame()  # the state the last observation shows, from the (perturbed) agentview
    assert frame.shape == (32, 32, 3) and frame.dtype == np.uint8 and frame.std() > 5
    pooled = frame.reshape(16, 2, 16, 2, 3).mean(axis=(1, 3))  # (16, 16, 3): back at the observation's size
    last = pairs[-1]
    diff = {v: np.abs(pooled - last[v].astype(float)).mean() for v in contract.VIEWS}
    assert diff["agentview"] < 10 and diff["agentview"] < min(diff.values()) + 1e-9
    with pytest.raises(SavlaError, match="video_size"):
        plain.video_frame()


def test_gymnasium_registration():
    env = gym.make(gym_id("can-left-plate"), image_size=16)
    obs, _ = env.reset(seed=0)
    assert obs["agentview"].shape == (16, 16, 3)
    env.close()


@pytest.mark.parametrize(
    "kwargs",
    [
        {"task": "no-such-task"},
        {"task": "left-cube-plate", "perturb": "wind:3"},
        {"task": "left-cube-plate", "perturb": "camera:6"},
        {"task": "left-cube-plate", "perturb": "camera:x"},
        {"task": "left-cube-plate", "perturb": "camera"},
        {"task": "left-cube-plate", "image_size": 0},
        {"task": "left-cube-plate", "video_size": 0},
        {"task": "left-cube-plate", "video_size": 4096},
        {"task": "left-cube-plate", "suite": "nope"},
    ],
)
def test_bad_input_raises_savla_error(kwargs):
    with pytest.raises(SavlaError):
        make_env(**kwargs)


def test_bad_reset_options_raise(small_env):
    env = small_env()
    with pytest.raises(SavlaError):
        env.reset(seed=0, options={"camera": {"zoom": 2}})
    with pytest.raises(SavlaError):
        env.reset(seed=0, options={"colour": "red"})


def test_parse_perturb():
    assert parse_perturb("layout:5") == ("layout", 5)
    assert parse_perturb(None) is None and parse_perturb("none") is None
