"""Distributed PPO (torch.distributed DDP over gloo, loopback): two learners take one learner's step.

Every rank draws the same minibatches and scores its share of each; DDP all-reduces the
gradients, weighted by the rows each rank held. After a full update (2 epochs x 2 minibatches of
15 rows, split 8 + 7) both ranks hold the weights a single learner reaches on the whole
minibatches, and report the same monitors.
"""

from __future__ import annotations

import pytest
import torch
import torch.multiprocessing as mp
from ddp_worker import rank_main, toy_run, trained_weights


@pytest.mark.parametrize("mode,level", [("sde", "chunk"), ("flow_noise", "chunk"), ("flow_noise", "dim")])
def test_two_ddp_learners_take_the_single_learner_step(mode: str, level: str, tmp_path) -> None:  # noqa: ANN001
    ppo, data, gen = toy_run(mode, level)
    before = trained_weights(ppo)
    single_stats = ppo.update(data, train_step=0, generator=gen)
    single = trained_weights(ppo)
    assert any(not torch.equal(before[k], single[k]) for k in single)  # the update moved something

    mp.spawn(rank_main, args=(2, str(tmp_path / "store"), str(tmp_path), mode, level), nprocs=2, join=True)
    ranks = [torch.load(tmp_path / f"rank{r}.pt") for r in range(2)]
    for r in ranks:
        for k, w in single.items():
            torch.testing.assert_close(r["weights"][k], w, rtol=1e-5, atol=1e-6, msg=k)
        for k in ("train/approx_kl", "train/clipfrac", "train/pg_loss", "train/v_loss", "train/first_ratio_max_dev",
                  "train/grad_norm_policy", "train/minibatches"):
            assert r["stats"][k] == pytest.approx(single_stats[k], rel=1e-4, abs=1e-7), k
    for k in single:  # the ranks agree with each other exactly: the same all-reduced gradients
        assert torch.equal(ranks[0]["weights"][k], ranks[1]["weights"][k]), k


def test_a_nonfinite_loss_on_one_rank_makes_every_rank_skip_that_minibatch(tmp_path) -> None:  # noqa: ANN001
    mp.spawn(rank_main, args=(2, str(tmp_path / "store"), str(tmp_path), "flow_noise", "chunk", 1), nprocs=2, join=True)
    ranks = [torch.load(tmp_path / f"rank{r}.pt") for r in range(2)]
    for r in ranks:
        assert r["stats"]["train/nonfinite_skipped"] == 1 and r["stats"]["train/minibatches"] == 3
        assert all(torch.isfinite(w).all() for w in r["weights"].values())
    for k in ranks[0]["weights"]:
        assert torch.equal(ranks[0]["weights"][k], ranks[1]["weights"][k]), k
