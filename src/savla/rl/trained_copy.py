"""A copy of a policy that owns what RL trains and shares everything frozen.

Two parts of RL need the policy's trained weights held apart from the learner's: the anchor of
``ppo.ref_kl_coef`` (the starting weights, frozen) and the acting copy of ``engine.overlap_update``
(the weights of before the running update). Both share the frozen encoders (hundreds of MB in
pi0.5) with the learner instead of duplicating them.
"""

from __future__ import annotations

import copy
from typing import Any

from torch import nn


def trained_parts_copy(policy: nn.Module) -> nn.Module:
    """A copy of ``policy`` whose trainable parts (``requires_grad`` now, e.g. after
    ``freeze_for_rl``) are its own tensors and whose frozen parts are the policy's own objects.

    ``copy.deepcopy`` with a memo that maps every frozen subtree and frozen parameter to itself:
    the object graph (attributes that point at submodules included) is rebuilt around the
    trainable tensors only. Buffers of trainable modules are copied, so nothing the learner writes
    is read by the copy while the learner trains.
    """
    memo: dict[int, Any] = {}
    for module in policy.modules():
        if not any(p.requires_grad for p in module.parameters()):
            memo[id(module)] = module  # a frozen subtree (or a stateless module): the same object
    for p in policy.parameters():
        if not p.requires_grad:
            memo[id(p)] = p  # a frozen weight held by a module that also trains: the same tensor
    return copy.deepcopy(policy, memo)
