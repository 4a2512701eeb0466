"""Strict weight checks shared by every checkpoint loader: a mismatch is one clear line, not a trace."""

from __future__ import annotations

from collections.abc import Mapping

import torch

from savla.errors import SavlaError


def check_state_dict(expected: Mapping[str, torch.Tensor], state: Mapping[str, torch.Tensor], where: str, hint: str) -> None:
    """Fail unless ``state`` has exactly the keys of ``expected`` with the same shapes.

    ``where`` names the checkpoint (e.g. "policy checkpoint 'DIR'"); ``hint`` says what to do.
    """
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        what = f"missing {missing[:3]}" if missing else f"unexpected {unexpected[:3]}"
        raise SavlaError(f"{where} does not match its config ({what}); {hint}")
    for k, v in state.items():
        if v.shape != expected[k].shape:
            raise SavlaError(f"{where}: weight {k} has shape {tuple(v.shape)}, config gives {tuple(expected[k].shape)}; {hint}")
