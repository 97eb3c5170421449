"""Agreement statistics and majority vote, on hand-computed cases."""
from __future__ import annotations

import pytest

from ptrl.errors import ConfigError
from ptrl.label.export import LabelRow, agreement_report, cohen_kappa, fleiss_kappa, majority_value, report_csv
from ptrl.label.instructions import default_instructions
from ptrl.label.store import SKIP


def test_cohen_kappa_hand_computed():
    # po = 3/4; marginals a: {0: 2, 1: 2}, b: {0: 1, 1: 3} -> pe = (2 + 6) / 16 = 0.5 -> kappa 0.5
    assert cohen_kappa([0, 0, 1, 1], [0, 1, 1, 1]) == pytest.approx(0.5)
    assert cohen_kappa([0, 1, 0.5], [0, 1, 0.5]) == pytest.approx(1.0)
    assert cohen_kappa([1, 1], [1, 1]) is None  # chance agreement 1: undefined
    assert cohen_kappa([], []) is None


def test_fleiss_kappa_hand_computed():
    # P_i = 1, 1, 0 -> mean 2/3; p = (1/2, 1/2) -> Pe = 1/2 -> kappa = 1/3
    assert fleiss_kappa([[0, 0], [1, 1], [0, 1]]) == pytest.approx(1 / 3)
    assert fleiss_kappa([[0], [1]]) is None  # no item with two raters


def test_majority_value():
    assert majority_value([1.0, 1.0, 0.0]) == 1.0
    assert majority_value([1.0, 0.0]) == 0.5  # tie between values -> equal
    assert majority_value([SKIP, 0.0]) == 0.0
    assert majority_value([SKIP, SKIP]) == SKIP
    assert majority_value([0.5, 0.5, 1.0]) == 0.5


def test_report_skips_are_left_out_and_teacher_compared():
    rows = [LabelRow(0, 0, 10, "a", 0.0, 1.0), LabelRow(0, 0, 10, "b", 0.0, 1.0),
            LabelRow(1, 5, 15, "a", 1.0, 1.0), LabelRow(1, 5, 15, "b", SKIP, 1.0),
            LabelRow(2, 6, 16, "a", 0.5, 1.0), LabelRow(2, 6, 16, "b", 1.0, 1.0)]
    rep = agreement_report(rows, {0: 0.0, 1: 0.0, 2: 1.0}, "oracle")
    pair = rep["pairwise"][0]
    assert pair["n"] == 2 and pair["agreement"] == 0.5 and pair["n_strict"] == 1
    t = {r["annotator"]: r for r in rep["teacher_agreement"]}
    assert t["a"]["n"] == 3 and t["a"]["agreement"] == pytest.approx(1 / 3)
    assert t["a"]["n_strict"] == 2 and t["a"]["agreement_strict"] == 0.5
    assert t["b"]["agreement"] == 1.0 and t["majority"]["n"] == 3
    assert report_csv(rep).splitlines()[-1].startswith("fleiss,all,,2,")


def test_default_instructions_per_task():
    assert "forward" in default_instructions("hopper") and default_instructions("walker2d").startswith("Walker2d")
    assert "grasping" in default_instructions("lift") and "can" in default_instructions("pickplacecan")
    assert "flipping" in default_instructions("antmaze-medium") and "goal" in default_instructions("pointmaze-umaze")
    with pytest.raises(ConfigError, match="non-empty string"):
        default_instructions("")
