"""Robustness aggregates over a corruption x severity grid of scores.

Definitions and sources:

- ``ap_cor``: mean of the metric over every (corruption, severity) cell of the grid, and
  ``rce = 100 (1 - AP_cor / AP_clean)`` (the BFR paper, §4 "Evaluation": KITTI-C Car 3D AP_R40
  moderate, 20 corruptions x 5 severities). Per corruption, Dong et al. (CVPR 2023, "Benchmarking
  Robustness of 3D Object Detection to Common Corruptions in Autonomous Driving") define
  RCE_c = (AP_clean - AP_c) / AP_clean averaged over severities (``rce_per_corruption``, in %).
- ``ap_cor_s2`` / ``rce_s2``: the same restricted to severity 2 (the paper's AP_cor(s2), RCE(s2)).
- ``performance_ratio``: nuScenes-R ratio R = mean over the failures of 100 * corrupted / clean,
  for mAP or NDS (the paper's Table "nuScenes-R", caption: "R is the mean corrupted-to-clean
  performance ratio across the displayed failures").
- ``resistance_ability``: MultiCorrupt (Beemelmanns et al., IV 2024; README of
  ika-rwth-aachen/MultiCorrupt, "Metrics"): RA_{c,s} = MET_{c,s} / MET_clean, RA_c = mean over the
  severities, mRA = mean over corruptions (fractions, not percent; MET is NDS in their tables);
  ``relative_resistance_ability``: RRA_c = sum_s MET_{c,s} / sum_s MET^baseline_{c,s} - 1 and
  mRRA = mean over corruptions (their tables print 100 x RRA).

A grid is ``{corruption: {severity: value}}``; every corruption must have the same severities
(an incomplete grid is an error, since its mean would silently weight corruptions unequally).
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

Grid = Mapping[str, Mapping[int, float]]


def _check_grid(grid: Grid) -> list[int]:
    if not grid:
        raise ValueError("empty corruption grid")
    severities = None
    for name, cells in grid.items():
        levels = sorted(int(s) for s in cells)
        if not levels:
            raise ValueError(f"corruption {name!r} has no severities")
        if severities is None:
            severities, first = levels, name
        elif levels != severities:
            raise ValueError(f"incomplete grid: corruption {name!r} has severities {levels}, "
                             f"{first!r} has {severities}")
        for s, v in cells.items():
            if not np.isfinite(float(v)):
                raise ValueError(f"corruption {name!r} severity {s}: value {v!r} is not finite")
    return severities


def ap_cor(grid: Grid) -> float:
    """Mean score over every (corruption, severity) cell."""
    _check_grid(grid)
    return float(np.mean([float(v) for cells in grid.values() for v in cells.values()]))


def rce(ap_clean: float, ap_corrupted: float) -> float:
    """Relative corruption error in percent: ``100 * (1 - ap_corrupted / ap_clean)``."""
    if ap_clean == 0:
        raise ValueError("RCE is undefined for a clean score of 0")
    return float(100.0 * (1.0 - ap_corrupted / ap_clean))


def _at_severity(grid: Grid, severity: int) -> dict[str, float]:
    levels = _check_grid(grid)
    if severity not in levels:
        raise ValueError(f"severity {severity} not in the grid (severities {levels})")
    return {name: float(cells[severity]) for name, cells in grid.items()}


def ap_cor_s2(grid: Grid, severity: int = 2) -> float:
    """Mean score over corruptions at one severity (default 2: the paper's AP_cor(s2))."""
    return float(np.mean(list(_at_severity(grid, severity).values())))


def rce_s2(ap_clean: float, grid: Grid, severity: int = 2) -> float:
    """RCE of the severity-2 mean (the paper's RCE(s2))."""
    return rce(ap_clean, ap_cor_s2(grid, severity))


def rce_per_corruption(ap_clean: float, grid: Grid) -> dict[str, float]:
    """Dong et al.'s RCE per corruption (percent), averaged over its severities."""
    _check_grid(grid)
    return {name: rce(ap_clean, float(np.mean([float(v) for v in cells.values()]))) for name, cells in grid.items()}


def performance_ratio(clean: float, corrupted: Mapping[str, float]) -> float:
    """nuScenes-R performance ratio R = mean over failures of ``100 * corrupted / clean``."""
    if not corrupted:
        raise ValueError("no failure scores given")
    if clean == 0:
        raise ValueError("performance ratio is undefined for a clean score of 0")
    return float(np.mean([100.0 * float(v) / clean for v in corrupted.values()]))


def resistance_ability(clean: float, grid: Grid) -> tuple[dict[str, float], float]:
    """MultiCorrupt (RA_c per corruption, mRA): RA_c = mean_s MET_{c,s} / MET_clean."""
    _check_grid(grid)
    if clean == 0:
        raise ValueError("resistance ability is undefined for a clean score of 0")
    per = {name: float(np.mean([float(v) / clean for v in cells.values()])) for name, cells in grid.items()}
    return per, float(np.mean(list(per.values())))


def relative_resistance_ability(grid: Grid, baseline: Grid) -> tuple[dict[str, float], float]:
    """MultiCorrupt (RRA_c, mRRA): RRA_c = sum_s MET_{c,s} / sum_s MET^baseline_{c,s} - 1."""
    levels = _check_grid(grid)
    if _check_grid(baseline) != levels or set(baseline) != set(grid):
        raise ValueError("the baseline grid must have the same corruptions and severities")
    per = {name: float(sum(float(v) for v in cells.values()) / sum(float(v) for v in baseline[name].values()) - 1)
           for name, cells in grid.items()}
    return per, float(np.mean(list(per.values())))
