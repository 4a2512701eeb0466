"""Where tensors live: the ``device: auto|cpu|cuda|cuda:N`` setting of every training and evaluation config.

Configs store the setting as text (so a run folder replays on another machine) and check its form
in ``__post_init__``; :func:`resolve_device` turns it into a ``torch.device`` when the run starts,
so ``auto`` means "CUDA when this machine has it". Random draws that must replay exactly
(chain noise, minibatch order) come from seeded generators that stay on the CPU:
:func:`randn_on` draws on the generator's device and moves the result, so a run's noise
stream is the same on every device and CPU results are what they were before device support.
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Mapping
from typing import Any

import torch

from savla.errors import SavlaError

DEVICE_CHOICES = "auto, cpu, cuda or cuda:N"
_PATTERN = re.compile(r"auto|cpu|cuda(:\d+)?")


def check_device(spec: str) -> str:
    """``spec`` if it names a device savla can resolve; a ValueError naming the choices otherwise."""
    if not isinstance(spec, str) or not _PATTERN.fullmatch(spec):
        raise ValueError(f"device must be {DEVICE_CHOICES}, got {spec!r}")
    return spec


def resolve_device(spec: str | torch.device) -> torch.device:
    """``auto`` -> ``cuda`` when available, else ``cpu``; an explicit CUDA device must exist."""
    if isinstance(spec, torch.device):
        return spec
    try:
        check_device(spec)
    except ValueError as exc:
        raise SavlaError(str(exc)) from None
    if spec == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(spec)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise SavlaError(f"device={spec} but this machine has no usable CUDA GPU; set device=cpu (or auto)")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise SavlaError(f"device={spec} but only {torch.cuda.device_count()} CUDA device(s) exist; pick cuda:0..")
    return device


def randn_on(
    shape: tuple[int, ...], device: torch.device | str, generator: torch.Generator | None = None, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """N(0, 1) of ``shape`` on ``device``, drawn from ``generator`` on the generator's own device.

    A CPU generator cannot sample on CUDA; drawing on the CPU and moving keeps the stream (and so
    exact resume and replay) independent of where the model runs.
    """
    if generator is None:
        return torch.randn(shape, dtype=dtype, device=device)
    return torch.randn(shape, generator=generator, dtype=dtype, device=generator.device).to(device)


def randint_on(high: int, shape: tuple[int, ...], device: torch.device | str, generator: torch.Generator | None = None) -> torch.Tensor:
    """Uniform integers in [0, high) on ``device``, drawn as :func:`randn_on` draws."""
    if generator is None:
        return torch.randint(high, shape, device=device)
    return torch.randint(high, shape, generator=generator, device=generator.device).to(device)


def to_device(batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    """Tensors of ``batch`` on ``device`` (other values as they are); host -> CUDA copies go
    through pinned memory without blocking, so the copy overlaps the previous step's kernels."""
    cuda = device.type == "cuda"
    out: dict[str, Any] = {}
    for k, v in batch.items():
        if isinstance(v, torch.Tensor) and v.device != device:
            v = v.pin_memory().to(device, non_blocking=True) if cuda and v.device.type == "cpu" else v.to(device)
        out[k] = v
    return out


def resolve_precision(precision: str, device: torch.device) -> str:
    """A training step's ``precision`` (auto, fp32 or bf16) with ``auto`` resolved for this machine.

    bf16 autocasts the step's matmuls to bfloat16 (weights, gradients and optimiser state stay
    float32): fewer CPU seconds per step where the CPU has bfloat16 units (AMX tiles on Intel
    Sapphire Rapids and later, AVX512-BF16 on AMD Zen 4 and later; about half for SFT, 16% for the
    small spatial encoder: docs/results), slower where it has none,
    hence auto = bf16 on a CPU only when :func:`cpu_has_native_bf16`, and on CUDA when the GPU
    supports bfloat16. Evaluation always runs in float32.
    """
    if precision not in ("auto", "fp32", "bf16"):
        raise SavlaError(f"precision must be auto, fp32 or bf16, got {precision!r}")
    if precision != "auto":
        return precision
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_available() and torch.cuda.is_bf16_supported() else "fp32"
    if device.type != "cpu":
        return "fp32"
    return "bf16" if cpu_has_native_bf16() else "fp32"


def precision_autocast(precision: str, device: torch.device) -> contextlib.AbstractContextManager:
    """The autocast context of a resolved precision (a no-op for fp32)."""
    if precision == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def cpu_flags() -> set[str]:
    """The CPU feature flags of /proc/cpuinfo's first processor (empty where it cannot be read)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def cpu_vendor() -> str:
    """/proc/cpuinfo's ``vendor_id`` (``GenuineIntel``, ``AuthenticAMD``; ``unknown`` where unreadable):
    MKL and oneDNN pick kernels by vendor too, so float rounding can differ at equal flags."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("vendor_id"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def cpu_bf16_matmul() -> str:
    """Which bfloat16 matmul units the CPU has: ``amx`` (Intel AMX tiles, Sapphire Rapids and later),
    ``avx512_bf16`` (bfloat16 dot products in AVX-512: AMD Zen 4 and later, Intel Cooper Lake) or
    ``none``. The oneDNN kernels differ between the two, so their float rounding does too."""
    flags = cpu_flags()
    if "amx_bf16" in flags:
        return "amx"
    if "avx512_bf16" in flags:
        return "avx512_bf16"
    return "none"


def cpu_has_native_bf16() -> bool:
    """Whether bfloat16 matmuls run on native units here (AMX or AVX512-BF16): the CPUs on which they
    were measured to beat float32 (about 2x on both kinds); without them bfloat16 is emulated and slower."""
    return cpu_bf16_matmul() != "none"
