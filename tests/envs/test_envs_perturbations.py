"""Each perturbation family changes what it should, deterministically per (task, family, level, sample)."""

from __future__ import annotations

import numpy as np
import pytest

from savla.envs import LEVELS, PERTURBATION_FAMILIES
from savla.envs import perturbations as pert
from savla.envs.eval_sets import EpisodeSpec, make_eval_set
from savla.envs.tabletop.tasks import TASKS, layout_violation
from savla.errors import SavlaError


def _state(env, seed: int, sample: int, perturb: str | None):
    obs, info = env.reset(seed=seed, options={"sample": sample, "perturb": perturb})
    base = env.unwrapped
    objects = np.concatenate([base.object_pos(o.name) for o in base.task.objects])
    cam = np.concatenate([base.model.cam_pos[base.cam_ids["agentview"]], base.model.cam_quat[base.cam_ids["agentview"]]])
    return obs, info["geometry"]["eef_pos"].copy(), objects, cam


def test_camera_moves_the_image_not_the_scene(small_env):
    env = small_env("between-cube-plate", image_size=32)
    obs0, eef0, obj0, cam0 = _state(env, 5, 0, None)
    obs1, eef1, obj1, cam1 = _state(env, 5, 7, "camera:3")
    np.testing.assert_array_equal(eef0, eef1)
    np.testing.assert_array_equal(obj0, obj1)
    assert not np.allclose(cam0, cam1)
    assert np.abs(obs0["agentview"].astype(int) - obs1["agentview"]).mean() > 5
    np.testing.assert_array_equal(obs0["wrist"], obs1["wrist"])  # the wrist camera rides on the hand


def test_robot_init_moves_the_hand_only(small_env):
    env = small_env("left-cube-plate")
    _, eef0, obj0, cam0 = _state(env, 5, 0, None)
    _, eef1, obj1, cam1 = _state(env, 5, 7, "robot_init:4")
    assert np.linalg.norm(eef1 - eef0) > 0.08
    np.testing.assert_array_equal(obj0, obj1)
    np.testing.assert_array_equal(cam0, cam1)


def test_layout_moves_objects_only(small_env):
    env = small_env("middle-cube-plate")
    _, eef0, obj0, cam0 = _state(env, 5, 0, None)
    _, eef1, obj1, cam1 = _state(env, 5, 7, "layout:4")
    moved = np.linalg.norm((obj1 - obj0).reshape(-1, 3)[:, :2], axis=1)
    assert moved.max() > 0.04
    np.testing.assert_array_equal(eef0, eef1)
    np.testing.assert_array_equal(cam0, cam1)


@pytest.mark.parametrize("family", PERTURBATION_FAMILIES)
def test_same_sample_same_perturbation_other_sample_differs(small_env, family):
    env = small_env("cube-right-tray")
    a = _state(env, 1, 11, f"{family}:3")
    b = _state(env, 1, 11, f"{family}:3")
    c = _state(env, 1, 12, f"{family}:3")
    for x, y in zip(a[1:], b[1:]):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a[0]["agentview"], b[0]["agentview"])
    assert any(not np.allclose(x, y) for x, y in zip(a[1:], c[1:]))


def test_perturbation_offset_is_independent_of_the_seed(small_env):
    """The camera offset is named by the sample alone; the seed only jitters the layout."""
    env = small_env("left-cube-plate")
    *_, cam_a = _state(env, 1, 4, "camera:5")
    *_, cam_b = _state(env, 2, 4, "camera:5")
    np.testing.assert_array_equal(cam_a, cam_b)


def test_levels_grow():
    az = [np.mean([abs(pert.camera_offset("t", lv, s).azimuth) for s in range(50)]) for lv in LEVELS]
    dist = [np.mean([pert.camera_offset("t", lv, s).distance_scale for s in range(50)]) for lv in LEVELS]
    rob = [np.mean([np.linalg.norm(pert.robot_init_offset("t", lv, s).dpos) for s in range(50)]) for lv in LEVELS]
    assert az == sorted(az) and 60 <= max(abs(pert.camera_offset("t", 5, s).azimuth) for s in range(50)) <= 75
    assert dist == sorted(dist) and max(dist) <= 2.0
    assert rob == sorted(rob) and rob[-1] > 0.1


def test_every_layout_keeps_its_instruction_true():
    """Perturbed layouts never break the referring expression or overlap objects."""
    for task in TASKS.values():
        for level in (1, 5):
            for sample in range(5):
                from savla.envs.tabletop.tasks import sample_layout

                layout = sample_layout(task, np.random.default_rng(sample), pert.perturbation_rng(task.name, "layout", level, sample), level)
                assert layout_violation(task, layout.pos, 0.0) <= 0


def test_eval_set_is_deterministic_and_complete():
    a = make_eval_set(["left-cube-plate", "right-cube-tray"], ["none", "camera", "layout"], [1, 5], 3, seed=0)
    b = make_eval_set(["left-cube-plate", "right-cube-tray"], ["none", "camera", "layout"], [1, 5], 3, seed=0)
    c = make_eval_set(["left-cube-plate", "right-cube-tray"], ["none", "camera", "layout"], [1, 5], 3, seed=1)
    assert a == b and a != c
    assert len(a) == 2 * (1 + 2 + 2) * 3
    assert EpisodeSpec("left-cube-plate", "camera", 5, a[0].sample).perturb == "camera:5"
    assert a[0].family == "none" and a[0].perturb is None
    # growing the set keeps the episodes already in it
    bigger = make_eval_set(["left-cube-plate", "right-cube-tray", "can-left-plate"], ["none", "camera", "layout"], [1, 5], 3, seed=0)
    assert set(a) <= set(bigger)


@pytest.mark.parametrize(
    "args",
    [
        (["left-cube-plate"], ["wind"], [1], 1),
        (["left-cube-plate"], ["camera"], [0], 1),
        (["left-cube-plate"], ["camera"], [1], 0),
        (["nope"], ["camera"], [1], 1),
    ],
)
def test_eval_set_bad_input(args):
    with pytest.raises(SavlaError):
        make_eval_set(*args, seed=0)


def test_camera_reset_option_places_the_agentview_camera(small_env):
    """``options["camera"]`` sets the pose relative to the nominal one; T reports where it went."""
    from savla.envs.tabletop.camera import LOOKAT, NOMINAL_DISTANCE, NOMINAL_ELEVATION

    env = small_env("left-cube-plate", camera_params=True)
    obs, _ = env.reset(seed=0, options={"camera": {"azimuth": 90.0, "elevation": 10.0, "distance_scale": 1.5}})
    T = obs["agentview_T"].astype(np.float64)
    offset = T[:3, 3] - LOOKAT
    assert np.linalg.norm(offset) == pytest.approx(1.5 * NOMINAL_DISTANCE, abs=1e-4)
    assert np.rad2deg(np.arcsin(offset[2] / np.linalg.norm(offset))) == pytest.approx(NOMINAL_ELEVATION + 10.0, abs=1e-3)
    assert offset[0] > 0 and abs(offset[1]) < 1e-4  # azimuth +90: on the +x side of the table
    forward = T[:3, 2]  # OpenCV z looks at the table centre
    np.testing.assert_allclose(forward, -offset / np.linalg.norm(offset), atol=1e-5)
    obs0, _ = env.reset(seed=0, options={"camera": {}})
    obs1, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs0["agentview"], obs1["agentview"])


def _scaled(env, seed: int, sample: int, perturb: str, scale: float):
    env.reset(seed=seed, options={"sample": sample, "perturb": perturb, "perturb_scale": scale})
    base = env.unwrapped
    cam = np.concatenate([base.model.cam_pos[base.cam_ids["agentview"]], base.model.cam_quat[base.cam_ids["agentview"]]])
    return cam, base.camera_offset


def test_perturb_scale_walks_from_the_nominal_start_to_the_perturbed_one(small_env):
    """A curriculum step: the same start's robot offset and camera change times the scale, same direction."""
    env = small_env("left-cube-plate")
    _, eef_none, _, cam_none = _state(env, 5, 0, None)
    eefs = {}
    for s in (0.0, 0.5, 1.0):
        obs, info = env.reset(seed=5, options={"sample": 7, "perturb": "robot_init:4", "perturb_scale": s})
        eefs[s] = info["geometry"]["eef_pos"].copy()
    _, eef_full, _, _ = _state(env, 5, 7, "robot_init:4")
    np.testing.assert_allclose(eefs[0.0], eef_none, atol=1e-6)  # scale 0: the unperturbed start
    np.testing.assert_allclose(eefs[1.0], eef_full, atol=1e-9)  # scale 1: the cell's own start
    np.testing.assert_allclose(eefs[0.5] - eef_none, 0.5 * (eef_full - eef_none), atol=2e-3)  # halfway (the reach settles it)

    full = pert.camera_offset("left-cube-plate", 3, 2)
    half = pert.scaled_camera_offset(full, 0.5)
    assert half.azimuth == pytest.approx(full.azimuth / 2) and half.distance_scale == pytest.approx(1 + (full.distance_scale - 1) / 2)
    cam0, _ = _scaled(env, 5, 2, "camera:3", 0.0)
    np.testing.assert_allclose(cam0, cam_none, atol=1e-9)
    _, off_half = _scaled(env, 5, 2, "camera:3", 0.5)
    assert off_half == half


@pytest.mark.parametrize("options, match", [
    ({"perturb": "layout:3", "perturb_scale": 0.5}, "scales a camera or robot_init perturbation"),
    ({"perturb": None, "perturb_scale": 0.5}, "not none"),
    ({"perturb": "camera:3", "perturb_scale": 1.5}, r"must be in \[0, 1\]"),
])
def test_perturb_scale_outside_what_it_can_scale_is_an_error(small_env, options, match):
    env = small_env("left-cube-plate")
    with pytest.raises(SavlaError, match=match):
        env.reset(seed=0, options={"sample": 0, **options})


def test_a_scaled_spec_passes_its_scale_and_a_plain_one_passes_none():
    spec = EpisodeSpec("left-cube-plate", "robot_init", 3, 1)
    assert "perturb_scale" not in spec.reset_kwargs()["options"]
    assert EpisodeSpec("left-cube-plate", "robot_init", 3, 1, scale=0.25).reset_kwargs()["options"]["perturb_scale"] == 0.25
