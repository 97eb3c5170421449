"""The SAC-yardstick arithmetic: window means and moving averages of a training curve."""
from __future__ import annotations

import json

import numpy as np
import pytest

from ptrl.analysis.curves import best_moving_average, read_curve, window_means


def test_window_means_take_episodes_ending_in_the_window():
    curve = np.array([[5, 1.0], [10, 3.0], [12, 5.0], [25, 7.0]])
    got = window_means(curve, [10, 20, 30], window=10)
    assert got[0] == 2.0 and got[1] == 5.0 and got[2] == 7.0
    assert np.isnan(window_means(curve, [50], window=10)[0])


def test_best_moving_average_respects_the_budget():
    curve = np.column_stack([np.arange(1, 21) * 10, np.arange(20, dtype=float)])
    assert best_moving_average(curve, n=5) == pytest.approx(17.0)         # mean of 15..19
    assert best_moving_average(curve, n=5, until=100) == pytest.approx(7.0)  # episodes 1..10 → mean of 5..9
    assert np.isnan(best_moving_average(curve, n=50))


def test_read_curve_reads_both_formats(tmp_path):
    csv = tmp_path / "curve.csv"
    csv.write_text("env_steps,episode_return,episode_length,wall_s,alpha\n26,18.4,26,0.1,1.0\n99,109.9,73,0.5,0.9\n")
    meta = tmp_path / "meta.json"
    meta.write_text(json.dumps({"training_curve": {"columns": ["env_steps_at_episode_end", "episode_return"],
                                                   "rows": [[26, 18.4], [99, 109.9]]}}))
    np.testing.assert_array_equal(read_curve(csv), read_curve(meta))
    assert read_curve(csv).shape == (2, 2)
