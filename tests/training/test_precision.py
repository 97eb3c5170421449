"""`precision="auto"`: bf16 only where the hardware has bf16 units (emulated bf16 is many times slower)."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from ptrl import precision as prec
from ptrl.errors import ConfigError
from ptrl.rl.iql import IQL, IQLConfig
from ptrl.training import TrainConfig


@pytest.mark.parametrize("units,expected", [(True, "bf16"), (False, "fp32")])
def test_auto_follows_the_cpu_bf16_units(monkeypatch, units, expected):
    monkeypatch.setattr(prec, "_cpu_has_bf16_units", lambda: units)
    assert prec.resolve_precision("auto") == expected
    assert prec.resolve_precision("fp32") == "fp32" and prec.resolve_precision("bf16") == "bf16"
    agent = IQL(4, 2, IQLConfig(hidden_dims=(8, 8), precision="auto"), seed=0)
    assert agent.precision == expected


def test_unknown_precision_is_a_config_error():
    with pytest.raises(ConfigError, match="field 'precision'.*'fp32', 'bf16' or 'auto'"):
        prec.resolve_precision("fp16")
    with pytest.raises(ConfigError, match="precision"):
        IQLConfig(precision="fp16")
    with pytest.raises(ConfigError, match="precision"):
        TrainConfig(precision="half")
    assert TrainConfig(precision="auto").precision == "auto"  # kept as given; resolved where training runs


def test_cpu_probe_agrees_with_the_kernel_flags():
    cpuinfo = Path("/proc/cpuinfo")
    if not cpuinfo.is_file():
        pytest.skip("no /proc/cpuinfo on this system")
    flags = cpuinfo.read_text().split()
    prec._cpu_has_bf16_units.cache_clear()
    assert prec._cpu_has_bf16_units() == ("amx_bf16" in flags or "avx512_bf16" in flags)


def test_cuda_without_a_gpu_is_not_fast():
    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    assert prec.bf16_is_fast("cuda") is False
    assert prec.resolve_precision("auto", "cuda") == "fp32"
