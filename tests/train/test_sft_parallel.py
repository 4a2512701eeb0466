"""The threaded SFT step: row shards cover the batch, and the summed shard gradients are the whole
batch's (fp32 within float rounding, bf16 autocast entered in every worker)."""

from __future__ import annotations

import pytest
import torch

from savla.models.policy import FlowMatchingPolicy, PolicyConfig
from savla.utils.device import precision_autocast
from savla.train.sft_parallel import ShardedStep, row_shards, shard_weights

CPU = torch.device("cpu")


def _policy() -> FlowMatchingPolicy:
    torch.manual_seed(0)
    cfg = PolicyConfig(image_size=32, vision="vit", vit_patch=16, vit_width=32, vit_depth=1, width=32, heads=2,
                       prefix_depth=1, expert_depth=1, max_lang_tokens=12)
    return FlowMatchingPolicy(cfg).train()


def _batch(b: int = 10) -> dict:
    g = torch.Generator().manual_seed(1)
    mask = torch.ones(b, 8, dtype=torch.bool)  # (B, H): padded chunk ends, unevenly over the rows
    mask[:3, 5:] = False
    mask[7, 2:] = False
    return {
        "images": torch.randint(0, 256, (b, 2, 3, 32, 32), dtype=torch.uint8, generator=g),
        "proprio": torch.randn(b, 7, generator=g),
        "instruction": ["pick up the cube", "open the drawer"] * (b // 2),
        "actions": torch.randn(b, 8, 7, generator=g).clamp(-1, 1),
        "action_mask": mask,
    }


def _whole_batch(policy: FlowMatchingPolicy, batch: dict, precision: str) -> tuple[float, list[torch.Tensor]]:
    torch.manual_seed(5)
    with precision_autocast(precision, CPU):
        loss, _ = policy.loss(batch)
    params = policy.sft_parameters()
    return float(loss.detach()), list(torch.autograd.grad(loss, params))


def _sharded(policy: FlowMatchingPolicy, batch: dict, precision: str, threads: int) -> tuple[float, list[torch.Tensor]]:
    params = policy.sft_parameters()
    for p in params:
        p.grad = None
    step = ShardedStep(policy, params, threads, lambda: precision_autocast(precision, CPU))
    try:
        torch.manual_seed(5)
        loss = step.gradients(batch)
    finally:
        step.close()
    assert all(p.grad is not None for p in params)
    return float(loss), [p.grad.clone() for p in params]


def test_row_shards_cover_the_batch_without_empty_shards() -> None:
    assert row_shards(10, 3) == [slice(0, 3), slice(3, 6), slice(6, 10)]
    assert row_shards(64, 2) == [slice(0, 32), slice(32, 64)]
    assert row_shards(2, 4) == [slice(0, 1), slice(1, 2)]  # fewer rows than threads


def test_shard_weights_follow_the_valid_action_steps() -> None:
    batch = _batch()
    shards = row_shards(10, 2)
    w = shard_weights(batch, shards)
    assert w == pytest.approx([(40 - 9) / 65, (40 - 6) / 65])  # rows 0-4: 3 x 3 padded steps; rows 5-9: 1 x 6
    assert sum(w) == pytest.approx(1.0)
    assert shard_weights({k: v for k, v in batch.items() if k != "action_mask"}, shards) == [0.5, 0.5]


@pytest.mark.parametrize("threads", [2, 3])
def test_sharded_gradients_equal_the_whole_batch_gradients_fp32(threads: int) -> None:
    """fp32: the shards only reorder float sums (each weight gradient is a sum over rows, here
    split in parts). Observed deviations were <= 5e-7 of each tensor's largest entry; a tolerance
    of 1e-5 of it (and rtol 1e-4) leaves a 20x margin, far below a wrong weighting (the shards
    hold 31 and 34 valid steps: weighting them by rows, 0.5 each, moves every gradient by a few %)."""
    policy, batch = _policy(), _batch()
    loss1, ref = _whole_batch(policy, batch, "fp32")
    loss2, got = _sharded(policy, batch, "fp32", threads)
    assert loss2 == pytest.approx(loss1, rel=1e-6)
    for g, r in zip(got, ref):
        torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-5 * float(r.abs().max()))


def test_sharded_step_runs_each_worker_under_the_step_autocast() -> None:
    """bf16: the workers' losses are the bf16 loss, not fp32's (autocast is per thread, so each
    worker must enter it); the gradients agree to bf16 rounding (2^-8 of a tensor's scale)."""
    policy, batch = _policy(), _batch()
    loss_fp32, _ = _whole_batch(policy, batch, "fp32")
    loss1, ref = _whole_batch(policy, batch, "bf16")
    loss2, got = _sharded(policy, batch, "bf16", 2)
    assert abs(loss2 - loss1) < abs(loss1 - loss_fp32) / 100  # bf16's loss, not fp32's
    for g, r in zip(got, ref):
        torch.testing.assert_close(g, r, rtol=0.0, atol=2e-2 * float(r.abs().max()))


def test_worker_threads_leave_the_callers_thread_count() -> None:
    before = torch.get_num_threads()
    policy, batch = _policy(), _batch()
    _sharded(policy, batch, "fp32", 2)
    assert torch.get_num_threads() == before
