"""Frozen all-MiniLM-L6-v2 token embeddings, loaded from the installed package."""

from __future__ import annotations

import importlib.util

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


@pytest.mark.skipif(importlib.util.find_spec("transformers") is None, reason="transformers not installed")
@pytest.mark.slow
def test_matches_reference_bert(encoder: MiniLMEncoder) -> None:
    from transformers import BertModel, BertTokenizerFast

    from savla.models.language import minilm_dir

    path = str(minilm_dir())
    ref = BertModel.from_pretrained(path).eval()
    enc = BertTokenizerFast.from_pretrained(path)(["put the bowl on the plate"], return_tensors="pt")
    with torch.no_grad():
        expected = ref(**enc).last_hidden_state[0]
    torch.testing.assert_close(encoder.embed("put the bowl on the plate"), expected, atol=1e-4, rtol=1e-4)
