"""The ``device`` setting: resolution, clear errors, device-independent noise, pinned copies."""

from __future__ import annotations

import pytest
import torch

from savla.errors import SavlaError
from savla.utils.device import (check_device, cpu_has_native_bf16, precision_autocast, randint_on, randn_on, resolve_device,
                                resolve_precision, to_device)


def test_auto_and_cpu_resolve_on_this_machine() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto") == torch.device("cuda" if torch.cuda.is_available() else "cpu")


@pytest.mark.parametrize("bad", ["gpu", "cuda:", "cuda:x", "CPU", "", "mps"])
def test_a_bad_value_names_the_choices(bad: str) -> None:
    with pytest.raises(ValueError, match="auto, cpu, cuda or cuda:N"):
        check_device(bad)
    with pytest.raises(SavlaError, match="auto, cpu, cuda or cuda:N"):
        resolve_device(bad)


def test_cuda_without_a_gpu_says_what_to_set(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    for spec in ("cuda", "cuda:1"):
        with pytest.raises(SavlaError, match="no usable CUDA GPU; set device=cpu"):
            resolve_device(spec)


def test_a_missing_cuda_index_is_an_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    assert resolve_device("cuda:0") == torch.device("cuda:0")
    with pytest.raises(SavlaError, match="only 1 CUDA device"):
        resolve_device("cuda:1")


def test_generator_draws_match_plain_cpu_draws_and_land_on_the_device() -> None:
    a = randn_on((4, 3), "meta", torch.Generator().manual_seed(5))
    assert a.device.type == "meta" and a.shape == (4, 3)
    torch.testing.assert_close(randn_on((4, 3), "cpu", torch.Generator().manual_seed(5)),
                               torch.randn(4, 3, generator=torch.Generator().manual_seed(5)), rtol=0, atol=0)
    torch.testing.assert_close(randint_on(7, (5,), "cpu", torch.Generator().manual_seed(2)),
                               torch.randint(7, (5,), generator=torch.Generator().manual_seed(2)), rtol=0, atol=0)
    assert randint_on(7, (5,), "meta", None).device.type == "meta"


def test_to_device_moves_tensors_only() -> None:
    batch = {"x": torch.ones(2), "instruction": ["a", "b"]}
    out = to_device(batch, torch.device("meta"))
    assert out["x"].device.type == "meta" and out["instruction"] == ["a", "b"]
    assert to_device(batch, torch.device("cpu"))["x"] is batch["x"]


def test_precision_resolves_and_autocasts() -> None:
    lin = torch.nn.Linear(4, 4)
    cpu = torch.device("cpu")
    with precision_autocast("fp32", cpu):
        assert lin(torch.ones(1, 4)).dtype == torch.float32
    with precision_autocast("bf16", cpu):
        assert lin(torch.ones(1, 4)).dtype == torch.bfloat16
    assert resolve_precision("fp32", cpu) == "fp32" and resolve_precision("bf16", torch.device("meta")) == "bf16"
    assert resolve_precision("auto", torch.device("meta")) == "fp32"
    assert resolve_precision("auto", cpu) == ("bf16" if cpu_has_native_bf16() else "fp32")
    with pytest.raises(SavlaError, match="precision must be auto, fp32 or bf16"):
        resolve_precision("fp16", cpu)


@pytest.mark.parametrize("cls_path", ["savla.train.sft:SFTConfig", "savla.rl.config:RLConfig",
                                      "savla.train.spatial:SpatialPretrainConfig", "savla.eval.runner:EvalConfig"])
def test_every_training_and_eval_config_has_a_checked_device_field(cls_path: str) -> None:
    import importlib

    from savla.config import from_dict

    module, name = cls_path.split(":")
    cls = getattr(importlib.import_module(module), name)
    assert cls().device == "auto"
    assert from_dict(cls, {"device": "cuda:1"}).device == "cuda:1"
    with pytest.raises(SavlaError, match="auto, cpu, cuda or cuda:N"):
        from_dict(cls, {"device": "gpu0"})


CPUINFO = """processor\t: 0
vendor_id\t: {vendor}
model name\t: Some CPU
flags\t\t: fpu sse avx2 fma {flags}
"""


@pytest.mark.parametrize(
    ("vendor", "flags", "units"),
    [("GenuineIntel", "avx512f avx512_bf16 amx_bf16 amx_tile", "amx"),
     ("AuthenticAMD", "avx512f avx512_bf16 avx512_vnni", "avx512_bf16"),
     ("AuthenticAMD", "", "none")],
)
def test_bf16_units_and_vendor_are_read_from_cpuinfo(tmp_path, monkeypatch, vendor: str, flags: str, units: str) -> None:
    """auto precision turns bf16 on exactly where the CPU has bfloat16 units (AMX or AVX512-BF16)."""
    import builtins

    from savla.utils import device

    fake = tmp_path / "cpuinfo"
    fake.write_text(CPUINFO.format(vendor=vendor, flags=flags))
    real_open = builtins.open
    monkeypatch.setattr(builtins, "open", lambda f, *a, **k: real_open(fake if f == "/proc/cpuinfo" else f, *a, **k))
    assert device.cpu_vendor() == vendor
    assert device.cpu_bf16_matmul() == units
    assert device.cpu_has_native_bf16() is (units != "none")
    from savla.rl.rollout import prefix_in_bf16

    assert prefix_in_bf16("auto", "cpu") is (units != "none")
    assert prefix_in_bf16("auto", "meta") is False and prefix_in_bf16("fp32", "cpu") is False
