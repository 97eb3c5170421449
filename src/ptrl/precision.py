"""Which numeric precision to train in: `fp32`, `bf16`, or `auto` (bf16 only where the hardware runs it fast).

bf16 autocast pays off only on hardware with bf16 matrix units: CPUs with AMX-BF16 or AVX512-BF16,
and CUDA GPUs that support bf16. Elsewhere PyTorch emulates bf16 GEMMs, and a step is many times
slower than in fp32 (BENCHMARKS.md, "bf16 without bf16 hardware": IQL 6.7 updates/s in bf16 against
81.5 in fp32 on an AVX2-only CPU; a paper-size PT step 64 s against 8.5 s). `auto` therefore resolves to
bf16 where it is fast and to fp32 everywhere else, so one config is the fast path on every machine.
"""
from __future__ import annotations

import functools
from pathlib import Path

import torch

from ptrl.errors import ConfigError

PRECISIONS = ("fp32", "bf16", "auto")


@functools.lru_cache(maxsize=None)
def _cpu_has_bf16_units() -> bool:
    """AMX-BF16 or AVX512-BF16 on this CPU (PyTorch's own probe, else the kernel's flag list)."""
    probes = [getattr(torch.cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
    if all(callable(p) for p in probes):
        try:
            return any(bool(p()) for p in probes)
        except RuntimeError:  # a build without the probe compiled in: fall through to /proc
            pass
    try:
        flags = Path("/proc/cpuinfo").read_text().split()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def bf16_is_fast(device: str | torch.device = "cpu") -> bool:
    """True where bf16 autocast is faster than fp32 on `device` (bf16 matrix units present)."""
    dev = torch.device(device)
    if dev.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    return dev.type == "cpu" and _cpu_has_bf16_units()


def resolve_precision(precision: str, device: str | torch.device = "cpu") -> str:
    """'auto' → 'bf16' where `bf16_is_fast(device)`, else 'fp32'; 'fp32' and 'bf16' pass through."""
    if precision not in PRECISIONS:
        raise ConfigError("unknown precision", field="precision", found=precision, expected="'fp32', 'bf16' or 'auto'")
    if precision == "auto":
        return "bf16" if bf16_is_fast(device) else "fp32"
    return precision
