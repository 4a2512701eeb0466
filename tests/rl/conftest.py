import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A saved, untrained policy small enough for subprocess runs of the RL commands."""
    from savla.models.checkpoint import save_policy
    from savla.models.policy import FlowMatchingPolicy, PolicyConfig

    cfg = PolicyConfig(vision="vit", vit_width=32, vit_depth=1, width=32, heads=2, prefix_depth=1,
                       expert_depth=1, max_lang_tokens=8, fusion_heads=2)
    return save_policy(FlowMatchingPolicy(cfg), tmp_path_factory.mktemp("sft") / "policy")
