"""Arithmetic on training curves (env step, return) read from a run's curve.csv: window means and the
best moving average, as the SAC yardstick compares runs with each other (benchmarks/sac_yardstick.py)."""
from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["best_moving_average", "read_curve", "window_means"]


def read_curve(path: str | Path) -> np.ndarray:
    """A training curve as (episodes, 2): env steps at each episode end, and its return.

    Reads a `train_sac` curve.csv or, for a .json file, the SB3 meta.json `training_curve`."""

    path = Path(path)
    if path.suffix == ".json":
        return np.array(json.loads(path.read_text())["training_curve"]["rows"], dtype=float).reshape(-1, 2)
    rows = list(csv.DictReader(open(path)))
    return np.array([[float(r["env_steps"]), float(r["episode_return"])] for r in rows], dtype=float).reshape(-1, 2)


def window_means(curve: np.ndarray, steps: Sequence[int], window: int = 10_000) -> np.ndarray:
    """Mean return of the episodes that ended in (s − window, s], for each s (nan where none did)."""
    out = np.full(len(steps), np.nan)
    for i, s in enumerate(steps):
        sel = curve[(curve[:, 0] > s - window) & (curve[:, 0] <= s), 1]
        if sel.size:
            out[i] = sel.mean()
    return out


def best_moving_average(curve: np.ndarray, n: int = 10, until: float | None = None) -> float:
    """Highest mean of n consecutive training returns (episodes ending at or before `until`)."""
    r = curve[curve[:, 0] <= until, 1] if until is not None else curve[:, 1]
    if r.size < n:
        return float("nan")
    return float(np.convolve(r, np.ones(n) / n, mode="valid").max())
