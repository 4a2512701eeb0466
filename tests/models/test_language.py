"""Frozen all-MiniLM-L6-v2 token embeddings, loaded from the installed package."""

from __future__ import annotations

import pytest
import torch

from savla.models.language import MINILM_DIM, MiniLMEncoder


@pytest.fixture(scope="module")
def encoder() -> MiniLMEncoder:
    return MiniLMEncoder(max_tokens=16)


def test_padded_batch_and_cache(encoder: MiniLMEncoder) -> None:
    tokens, mask = encoder(["pick up the cube", "open the top drawer of the cabinet"])
    assert tokens.shape == (2, 16, MINILM_DIM) and mask.dtype == torch.bool
    assert mask[0].sum() == 6  # [CLS] pick up the cube [SEP]
    assert torch.all(tokens[0, 6:] == 0)
    assert "pick up the cube" in encoder._cache
    assert not any(p.requires_grad for p in encoder.parameters())


def test_embeddings_separate_instructions(encoder: MiniLMEncoder) -> None:
    a = encoder.embed("pick up the red cube").mean(0)
    b = encoder.embed("pick up the red block").mean(0)
    c = encoder.embed("open the drawer").mean(0)
    cos = torch.nn.functional.cosine_similarity
    assert cos(a, b, dim=0) > cos(a, c, dim=0)


def test_matches_reference_bert_values(encoder: MiniLMEncoder) -> None:
    """Values from the reference ``transformers`` BertModel on the same packaged weights (max |diff| 1.2e-6)."""
    e = encoder.embed("put the bowl on the plate")
    assert e.shape == (8, MINILM_DIM)
    torch.testing.assert_close(e[0, :4], torch.tensor([0.1207, 0.2091, 0.1262, -0.2080]), atol=2e-4, rtol=0)
    torch.testing.assert_close(e[-1, :4], torch.tensor([0.4624, 0.2087, -0.1289, -0.1605]), atol=2e-4, rtol=0)
    assert abs(e.norm().item() - 26.3305) < 1e-2
