"""Demo files: exact round trip in LIBERO's layout, atomic writes, one-line errors, LIBERO's own files."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from demo_fixtures import make_episode

from savla.data import DemoWriter, inspect_demos, read_demos, write_demos
from savla.data.layout import PANDA_FULL_OPENING_M
from savla.errors import SavlaError

FIELDS = ("agentview", "wrist", "proprio", "actions", "rewards", "dones")


def _episodes():
    return [
        make_episode(5, "pick_cube", seed=0),
        make_episode(3, "stack_block", seed=1, perturb="camera:2"),
        make_episode(4, "pick_cube", seed=2, perturb="layout:5"),
    ]


@pytest.mark.parametrize("compression", ["gzip", "lzf", "none"])
def test_round_trip_exact(tmp_path, compression):
    eps = _episodes()
    path = write_demos(tmp_path / "d.hdf5", eps, env_args={"suite": "tabletop", "image_size": 8}, compression=compression)
    back = read_demos(path)
    assert len(back) == len(eps)
    for a, b in zip(eps, back):
        for name in FIELDS:
            x, y = getattr(a, name), getattr(b, name)
            assert x.dtype == y.dtype and x.shape == y.shape, name
            np.testing.assert_array_equal(x, y, err_msg=name)
        assert (a.task, a.instruction, a.perturb) == (b.task, b.instruction, b.perturb)
    assert [ep.task for ep in read_demos(path, tasks=["stack_block"])] == ["stack_block"]


def test_libero_names_and_attrs(tmp_path):
    path = write_demos(tmp_path / "d.hdf5", _episodes(), env_args={"suite": "tabletop"})
    with h5py.File(path, "r") as f:
        data = f["data"]
        assert sorted(data.keys()) == ["demo_0", "demo_1", "demo_2"]
        obs = data["demo_0/obs"]
        for key in ("agentview_rgb", "eye_in_hand_rgb", "ee_pos", "ee_ori", "ee_states", "gripper_states"):
            assert key in obs, key
        assert obs["agentview_rgb"].chunks == (1, 8, 8, 3) and obs["agentview_rgb"].compression == "gzip"
        for key in ("actions", "rewards", "dones"):
            assert key in data["demo_0"], key
        assert json.loads(data.attrs["env_args"]) == {"suite": "tabletop"}
        info = json.loads(data.attrs["problem_info"])
        assert info["problem_name"] == "multi_task" and set(info["tasks"]) == {"pick_cube", "stack_block"}
        assert data.attrs["total"] == 12 and data.attrs["num_demos"] == 3
        assert data["demo_1"].attrs["num_samples"] == 3
        assert data["demo_1"].attrs["task"] == "stack_block" and data["demo_1"].attrs["perturb"] == "camera:2"


def test_single_task_problem_info(tmp_path):
    path = write_demos(tmp_path / "d.hdf5", [make_episode(2, "pick_cube")])
    with h5py.File(path, "r") as f:
        info = json.loads(f["data"].attrs["problem_info"])
    assert info["problem_name"] == "pick_cube" and info["language_instruction"] == "do pick cube"


def test_writer_is_atomic(tmp_path):
    path = tmp_path / "d.hdf5"
    write_demos(path, [make_episode(2)])
    before = path.read_bytes()
    with pytest.raises(RuntimeError):
        with DemoWriter(path) as writer:
            writer.add(make_episode(4, seed=3))
            assert path.read_bytes() == before  # nothing visible before close
            raise RuntimeError("crash mid-collection")
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.hdf5"]  # no temp file left behind


def test_missing_and_corrupt_files(tmp_path):
    with pytest.raises(SavlaError, match="does not exist"):
        read_demos(tmp_path / "nope.hdf5")
    junk = tmp_path / "junk.hdf5"
    junk.write_bytes(b"\x00garbage" * 100)
    with pytest.raises(SavlaError, match="not a readable HDF5"):
        read_demos(junk)
    good = write_demos(tmp_path / "good.hdf5", _episodes())
    cut = tmp_path / "cut.hdf5"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(SavlaError) as exc:
        read_demos(cut)
    assert "\n" not in str(exc.value)
    other = tmp_path / "other.hdf5"
    with h5py.File(other, "w") as f:
        f.create_dataset("x", data=np.zeros(3))
    with pytest.raises(SavlaError, match="no 'data' group"):
        inspect_demos(other)
    broken = tmp_path / "broken.hdf5"
    with h5py.File(broken, "w") as f:
        f.create_group("data/demo_0/obs")
    with pytest.raises(SavlaError, match="damaged or not in LIBERO"):
        read_demos(broken)


def test_reads_a_libero_original_file(tmp_path):
    """LIBERO's files: 2-column finger qpos, no savla attrs, upside-down images, task in the file name."""
    t, size = 4, 6
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (t, size, size, 3), dtype=np.uint8)
    fingers = np.stack([np.full(t, 0.02), np.full(t, -0.02)], axis=1)  # 4 cm of 8 cm -> opening 0.5
    path = tmp_path / "pick_up_the_bowl_demo.hdf5"
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps({"problem_name": "libero_tabletop_manipulation", "language_instruction": "pick up the bowl"})
        data.attrs["env_args"] = json.dumps({"env_name": "x"})
        data.attrs["total"] = t
        demo = data.create_group("demo_0")
        demo.attrs["num_samples"] = t
        obs = demo.create_group("obs")
        obs["agentview_rgb"] = img
        obs["eye_in_hand_rgb"] = img
        obs["ee_pos"] = rng.normal(size=(t, 3))
        obs["ee_ori"] = rng.normal(size=(t, 3))
        obs["gripper_states"] = fingers
        demo["actions"] = rng.uniform(-1, 1, (t, 7))
        demo["rewards"] = np.array([0, 0, 0, 1], np.uint8)
        demo["dones"] = np.array([0, 0, 0, 1], np.uint8)
    (ep,) = read_demos(path)
    assert ep.task == "pick_up_the_bowl" and ep.instruction == "pick up the bowl" and ep.perturb is None
    np.testing.assert_array_equal(ep.agentview, img[:, ::-1])  # rows reversed, not mirrored
    np.testing.assert_allclose(ep.proprio[:, 6], 0.04 / PANDA_FULL_OPENING_M)
    assert ep.dones.tolist() == [False, False, False, True] and ep.rewards.dtype == np.float32
    (raw,) = read_demos(path, flip_images=False)
    np.testing.assert_array_equal(raw.agentview, img)
    assert not inspect_demos(path).written_by_savla


def test_inspect(tmp_path):
    path = write_demos(tmp_path / "d.hdf5", _episodes(), env_args={"image_size": 8})
    info = inspect_demos(path)
    assert info.image_size == (8, 8) and info.total == 12 and info.written_by_savla
    assert info.per_task() == {
        "pick_cube": {"demos": 2, "steps": 9, "min_len": 4, "max_len": 5, "mean_len": 4.5},
        "stack_block": {"demos": 1, "steps": 3, "min_len": 3, "max_len": 3, "mean_len": 3.0},
    }
    assert info.perturb_counts() == {"none": 1, "camera:2": 1, "layout:5": 1}
    empty = write_demos(tmp_path / "e.hdf5", [])
    assert inspect_demos(empty).image_size is None and read_demos(empty) == []
