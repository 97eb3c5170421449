"""Which device a stage runs on: `auto` (CUDA when present, else the CPU), `cpu`, `cuda` or `cuda:N`.

Every stage takes the same spelling (`--device` on the CLI, `device` in configs and the Python
API), and every checkpoint is written so that it loads on any device (docs/training.md, "Devices").
"""
from __future__ import annotations

import re

import torch

from ptrl.errors import ConfigError

__all__ = ["DEVICE_HELP", "resolve_device"]

DEVICE_HELP = "auto (CUDA when present, else CPU), cpu, cuda or cuda:N"
_SPELLING = re.compile(r"auto|cpu|cuda(:\d+)?")


def resolve_device(device: str | torch.device | None = "auto") -> torch.device:
    """The torch.device for a user's spelling; a clear error for a CUDA device this machine lacks."""
    if isinstance(device, torch.device):
        device = str(device)
    name = "auto" if device is None else str(device).strip().lower()
    if not _SPELLING.fullmatch(name):
        raise ConfigError("unknown device", field="device", found=repr(device), expected=DEVICE_HELP)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError("CUDA was asked for but this machine has no usable CUDA device", field="device",
                              found=name, expected="cpu or auto (or a machine with a CUDA GPU)")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError("no such CUDA device", field="device", found=name,
                              expected=f"cuda:0 … cuda:{torch.cuda.device_count() - 1}")
    return dev
