"""The SFT dataset: one item per step, action chunks padded with the last action, collate."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from demo_fixtures import make_episode
from torch.utils.data import DataLoader

from savla.data import write_demos
from savla.data.dataset import ChunkDataset, collate
from savla.errors import SavlaError


@pytest.fixture()
def two_files(tmp_path):
    a = write_demos(tmp_path / "a.hdf5", [make_episode(5, "pick_cube", seed=0), make_episode(3, "stack_block", seed=1)])
    b = write_demos(tmp_path / "b.hdf5", [make_episode(2, "pick_cube", seed=2)])
    return a, b


def test_items_and_padding(two_files):
    ds = ChunkDataset(list(two_files), horizon=4)
    eps = [make_episode(5, "pick_cube", seed=0), make_episode(3, "stack_block", seed=1), make_episode(2, "pick_cube", seed=2)]
    assert len(ds) == 10 and ds.num_episodes == 3 and ds.image_hw == (8, 8)
    item = ds[3]  # episode 0, step 3 of 5: rows 3, 4, then two pads repeating step 4
    assert item["agentview"].shape == (3, 8, 8) and item["agentview"].dtype == torch.uint8
    torch.testing.assert_close(item["agentview"], torch.from_numpy(eps[0].agentview[3]).permute(2, 0, 1))
    torch.testing.assert_close(item["wrist"], torch.from_numpy(eps[0].wrist[3]).permute(2, 0, 1))
    assert item["proprio"].shape == (7,) and item["proprio"].dtype == torch.float32
    assert item["actions"].shape == (4, 7)
    np.testing.assert_array_equal(item["actions"].numpy(), eps[0].actions[[3, 4, 4, 4]])
    assert item["action_is_pad"].tolist() == [False, False, True, True]
    assert (item["instruction"], item["task"], item["episode"], item["step"]) == ("do pick cube", "pick_cube", 0, 3)
    first_of_second = ds[5]
    assert first_of_second["task"] == "stack_block" and first_of_second["step"] == 0
    np.testing.assert_array_equal(first_of_second["actions"].numpy(), eps[1].actions[[0, 1, 2, 2]])
    assert first_of_second["action_is_pad"].tolist() == [False, False, False, True]
    last = ds[9]  # final step of the 2-step third demo: everything after row 0 is padding
    np.testing.assert_array_equal(last["actions"].numpy(), eps[2].actions[[1, 1, 1, 1]])
    assert last["action_is_pad"].tolist() == [False, True, True, True]
    with pytest.raises(IndexError):
        ds[10]


def test_collate_and_loader(two_files):
    ds = ChunkDataset(two_files[0], horizon=2)
    batch = next(iter(DataLoader(ds, batch_size=4, collate_fn=collate)))
    assert batch["agentview"].shape == (4, 3, 8, 8) and batch["actions"].shape == (4, 2, 7)
    assert batch["action_is_pad"].dtype == torch.bool and batch["proprio"].shape == (4, 7)
    assert batch["instruction"] == ["do pick cube"] * 4 and batch["step"].tolist() == [0, 1, 2, 3]


@pytest.mark.parametrize("normalised", [False, True])
def test_batch_without_images_is_the_collated_items(two_files, normalised):
    raw = ChunkDataset(list(two_files), horizon=4)
    ds = ChunkDataset(list(two_files), horizon=4, stats=raw.compute_stats()) if normalised else raw
    idx = np.array([9, 0, 3, 5, 5, 7])  # pads, episode starts and ends, a repeat
    fast, slow = ds.batch_without_images(idx), collate([ds[int(i)] for i in idx])
    assert fast.keys() == slow.keys() - {"agentview", "wrist"}
    for key, value in fast.items():
        if isinstance(value, torch.Tensor):
            assert value.dtype == slow[key].dtype and torch.equal(value, slow[key]), key
        else:
            assert value == slow[key], key
    with pytest.raises(IndexError):
        ds.batch_without_images([10])


def test_normalised_items(two_files):
    raw = ChunkDataset(two_files[0], horizon=3)
    stats = raw.compute_stats()
    ds = ChunkDataset(two_files[0], horizon=3, stats=stats, norm_mode="mean_std")
    expect = stats.action.normalize(raw[1]["actions"].numpy(), "mean_std")
    np.testing.assert_allclose(ds[1]["actions"].numpy(), expect, rtol=1e-6)
    assert stats.num_samples == 8


def test_errors(two_files, tmp_path):
    with pytest.raises(SavlaError, match="8x8 images but 16x16"):
        ChunkDataset(two_files[0], image_size=16)
    assert len(ChunkDataset(two_files[0], image_size=(8, 8))) == 8
    with pytest.raises(SavlaError, match="no demos found for tasks"):
        ChunkDataset(two_files[0], tasks=["nope"])
    with pytest.raises(SavlaError, match="horizon"):
        ChunkDataset(two_files[0], horizon=0)
    big = write_demos(tmp_path / "big.hdf5", [make_episode(2, size=12)])
    with pytest.raises(SavlaError, match="mix image sizes"):
        ChunkDataset([two_files[0], big])
    assert len(ChunkDataset(two_files[0], tasks=["stack_block"])) == 3
