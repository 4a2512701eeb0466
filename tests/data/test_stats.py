"""Normalisation statistics: closed-form values, exact inverses, JSON round trip, dimension errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from demo_fixtures import make_episode

from savla.data import ArrayStats, NormStats, compute_stats
from savla.errors import SavlaError


def test_closed_form_values():
    x = np.stack([np.arange(101.0), np.full(101, 3.0)], axis=1)  # (101, 2): 0..100 and a constant
    s = ArrayStats.from_array(x)
    np.testing.assert_allclose(s.mean, [50.0, 3.0])
    np.testing.assert_allclose(s.std, [np.arange(101.0).std(), 0.0])
    np.testing.assert_allclose([s.min[0], s.max[0], s.q01[0], s.q99[0]], [0.0, 100.0, 1.0, 99.0])
    np.testing.assert_allclose(s.normalize(np.array([[1.0, 3.0], [99.0, 3.0]]), "quantile"), [[-1.0, 0.0], [1.0, 0.0]])
    np.testing.assert_allclose(s.normalize(np.array([[0.0, 3.0], [100.0, 3.0]]), "min_max"), [[-1.0, 0.0], [1.0, 0.0]])
    np.testing.assert_allclose(s.normalize(np.array([[50.0, 7.0]]), "mean_std"), [[0.0, 4.0]])


@pytest.mark.parametrize("mode", ["mean_std", "min_max", "quantile"])
def test_unnormalize_inverts(mode):
    rng = np.random.default_rng(0)
    s = ArrayStats.from_array(rng.normal(size=(50, 7)))
    x = rng.normal(size=(4, 3, 7)).astype(np.float32)
    y = s.normalize(x, mode)
    assert y.dtype == np.float32 and y.shape == x.shape
    np.testing.assert_allclose(s.unnormalize(y, mode), x, atol=1e-5)


def test_save_load_exact(tmp_path):
    stats = compute_stats([make_episode(6, seed=0), make_episode(4, seed=1)])
    assert stats.num_samples == 10 and stats.action.dim == 7 and stats.proprio.dim == 7
    stats.save(tmp_path / "stats.json")
    back = NormStats.load(tmp_path / "stats.json")
    for part in ("action", "proprio"):
        for name in ("mean", "std", "min", "max", "q01", "q99"):
            np.testing.assert_array_equal(getattr(getattr(back, part), name), getattr(getattr(stats, part), name))
    assert back.num_samples == 10


def test_dimension_errors(tmp_path):
    stats = compute_stats([make_episode(6)])
    with pytest.raises(SavlaError, match="6 dims but the normalisation stats have 7"):
        stats.action.normalize(np.zeros((2, 6)), what="actions")
    with pytest.raises(SavlaError, match="action dim 7"):
        stats.check_dims(action_dim=6)
    data = stats.to_dict()
    data["action"]["q99"] = data["action"]["q99"][:5]
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(SavlaError, match="malformed"):
        NormStats.load(tmp_path / "bad.json")
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(SavlaError, match="malformed"):
        NormStats.load(tmp_path / "junk.json")
    with pytest.raises(SavlaError, match="does not exist"):
        NormStats.load(tmp_path / "missing.json")
    with pytest.raises(SavlaError, match="zero episodes"):
        compute_stats([])
