"""Robustness aggregates on hand-computed grids and the paper's own reported numbers."""
from __future__ import annotations

import pytest

from bfr.eval import robustness as R

GRID = {"fog": {1: 80.0, 2: 70.0, 3: 60.0}, "snow": {1: 90.0, 2: 50.0, 3: 40.0}}


def test_ap_cor_and_rce_hand_values():
    assert R.ap_cor(GRID) == pytest.approx(65.0)
    assert R.rce(80.0, 65.0) == pytest.approx(18.75)
    assert R.ap_cor_s2(GRID) == pytest.approx(60.0)
    assert R.rce_s2(80.0, GRID) == pytest.approx(25.0)
    assert R.rce_per_corruption(80.0, GRID) == pytest.approx({"fog": 12.5, "snow": 25.0})


def test_rce_reproduces_the_papers_table():
    """Paper §4: Focals Conv-F AP_cor 73.65 / clean 85.92 -> RCE 14.29; BFR-CL 77.01 / 86.02 -> 10.46
    (inputs rounded to 2 decimals, hence 0.02 tolerance)."""
    assert R.rce(85.92, 73.65) == pytest.approx(14.29, abs=0.02)
    assert R.rce(86.02, 77.01) == pytest.approx(10.46, abs=0.02)


def test_performance_ratio():
    assert R.performance_ratio(70.0, {"beam": 63.0, "drop": 35.0}) == pytest.approx((90.0 + 50.0) / 2)


def test_multicorrupt_ra_and_rra():
    per, mra = R.resistance_ability(0.8, {"fog": {1: 0.8, 2: 0.6, 3: 0.4}, "snow": {1: 0.72, 2: 0.72, 3: 0.72}})
    assert per == pytest.approx({"fog": 0.75, "snow": 0.9})
    assert mra == pytest.approx(0.825)
    rra, mrra = R.relative_resistance_ability({"fog": {1: 0.6, 2: 0.6}}, {"fog": {1: 0.5, 2: 0.7}})
    assert rra["fog"] == pytest.approx(0.0) and mrra == pytest.approx(0.0)


def test_bad_grids_are_errors():
    with pytest.raises(ValueError, match="incomplete grid"):
        R.ap_cor({"fog": {1: 1.0, 2: 1.0}, "snow": {1: 1.0}})
    with pytest.raises(ValueError, match="severity 2 not in the grid"):
        R.ap_cor_s2({"fog": {1: 1.0}})
    with pytest.raises(ValueError, match="not finite"):
        R.ap_cor({"fog": {1: float("nan")}})
    with pytest.raises(ValueError, match="clean score of 0"):
        R.rce(0.0, 1.0)
