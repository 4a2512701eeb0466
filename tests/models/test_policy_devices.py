"""An SFT step and an evaluation action create every tensor on a device (see tests/device_audit.py)."""

from __future__ import annotations

import numpy as np
import torch

from policy_helpers import fake_obs, tiny_policy
from savla.utils.device import to_device
from tests.device_audit import FactoryAudit


def test_sft_loss_step_and_act_of_a_fused_policy_create_every_tensor_on_a_device() -> None:
    policy = tiny_policy(fusion="on", spatial_checkpoint="in-memory")
    opt = torch.optim.AdamW(policy.sft_parameters(), lr=1e-3)
    obs = fake_obs(3)
    rng = np.random.default_rng(0)
    with FactoryAudit() as audit:
        batch = policy.preprocess(obs)
        batch["actions"] = torch.from_numpy(rng.uniform(-1, 1, (3, 8, 7)).astype(np.float32))
        batch["action_mask"] = torch.from_numpy(np.arange(8) < np.array([[8], [5], [2]]))
        loss, info = policy.loss(to_device(batch, policy.device))
        opt.zero_grad()
        loss.backward()
        opt.step()
        actions = policy.eval().act(obs)
    assert audit.calls == [], audit.calls
    assert np.isfinite(info["loss"]) and actions.shape == (3, 8, 7)
