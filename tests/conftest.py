"""Shared test fixtures: paths to ../shared (golden fixtures, real datasets) with clear skips."""
from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("PTRL_SHARED", REPO.parent / "shared"))


@pytest.fixture(scope="session")
def golden_dir() -> Path:
    d = SHARED / "golden"
    if not d.is_dir():
        pytest.skip(f"golden fixtures not found at {d} (they live in ../shared/golden beside the checkout)")
    return d


@pytest.fixture(scope="session")
def datasets_dir() -> Path:
    d = SHARED / "datasets"
    if not d.is_dir():
        pytest.skip(f"real MuJoCo datasets not found at {d} (they live in ../shared/datasets beside the checkout)")
    return d


@pytest.fixture(scope="session")
def device() -> torch.device:
    """Where the device-aware tests (the golden ones) compute: PTRL_TEST_DEVICE (default cpu).

    `benchmarks/gpu_check.sh` runs them with PTRL_TEST_DEVICE=cuda on a GPU machine.
    """
    name = os.environ.get("PTRL_TEST_DEVICE", "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        pytest.skip(f"PTRL_TEST_DEVICE={name} but this machine has no CUDA device")
    return torch.device(name)
