"""Shared transformer pieces: attention keeps float32 under CPU bfloat16 autocast."""

from __future__ import annotations

import torch

from savla.models.layers import MultiHeadAttention, attention


def test_attention_runs_in_float32_under_cpu_bf16_autocast() -> None:
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(3, 2, 5, 8, generator=g).bfloat16() for _ in range(3))  # (B, h, N, d/h)
    mask = torch.ones(3, 1, 1, 5, dtype=torch.bool)
    mask[0, ..., 3:] = False
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = attention(q, k, v, mask)
    assert out.dtype == torch.float32
    ref = torch.nn.functional.scaled_dot_product_attention(q.float(), k.float(), v.float(), attn_mask=mask)
    torch.testing.assert_close(out, ref, rtol=0, atol=0)


def test_attention_module_under_autocast_is_close_to_float32_and_backpropagates() -> None:
    torch.manual_seed(0)
    mha = MultiHeadAttention(16, 2)
    x = torch.randn(4, 6, 16, requires_grad=True)
    ref = mha(x)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        low = mha(x)
    assert low.dtype == torch.bfloat16  # the output projection is autocast
    torch.testing.assert_close(low.float(), ref, rtol=0.05, atol=0.05)
    low.float().sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and mha.q.weight.grad is not None
