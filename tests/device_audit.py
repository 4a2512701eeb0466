"""A torch function mode that records tensor factories called from savla code without ``device=``.

On a CPU-only machine a tensor created on the CPU by mistake goes unnoticed; on CUDA it meets the
model's tensors and fails. Under :class:`FactoryAudit` every such call (``torch.randn(shape)``,
``torch.zeros(n)``, ...) made directly by a ``savla.*`` module is recorded with its place, so a
test can require none in the training, rollout and evaluation steps.
"""

from __future__ import annotations

import sys
from typing import Any

import torch
from torch.overrides import TorchFunctionMode

FACTORIES = {
    torch.randn, torch.rand, torch.randint, torch.randperm, torch.normal, torch.zeros, torch.ones, torch.full,
    torch.empty, torch.arange, torch.linspace, torch.eye, torch.tensor,
}


class FactoryAudit(TorchFunctionMode):
    """``with FactoryAudit() as audit: ...``; then ``audit.calls`` lists 'module:line factory'."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[str] = []

    def __torch_function__(self, func: Any, types: Any, args: tuple = (), kwargs: dict | None = None) -> Any:
        kwargs = kwargs or {}
        if func in FACTORIES and "device" not in kwargs:
            caller = sys._getframe(1)  # factories are C functions: frame 1 is the code that called them
            module = str(caller.f_globals.get("__name__", ""))
            if module.startswith("savla."):
                self.calls.append(f"{module}:{caller.f_lineno} torch.{func.__name__}")
        return func(*args, **kwargs)
