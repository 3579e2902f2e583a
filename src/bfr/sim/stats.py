"""Statistics of generated labels: the KITTI difficulty split of one class.

The difficulty rules are the official evaluator's (``bfr.eval.kitti``: 2D height > 40 / 25 / 25 px,
occlusion <= 0 / 1 / 2, truncation <= 0.15 / 0.3 / 0.5; cumulative), applied unchanged.
"""
from __future__ import annotations

from typing import Iterable, Mapping

import numpy as np

from bfr.eval.kitti import DIFFICULTIES, MAX_OCCLUSION, MAX_TRUNCATION, MIN_HEIGHT

#: Plausible shares of the Easy and Moderate sets within the Hard set (cumulative) for KITTI-like
#: data, as (low, high) bounds. Chosen by hand: the exact per-difficulty counts of KITTI's Car labels
#: could not be looked up offline, so the generator is checked against a range, not a number.
KITTI_LIKE_SHARES = {"easy": (0.2, 0.6), "moderate": (0.55, 0.95)}


def difficulty_counts(annos_list: Iterable[Mapping[str, np.ndarray]], name: str = "Car") -> dict[str, int]:
    """Counts of ``name`` objects: ``labelled`` (all rows) and, cumulatively, ``easy``,
    ``moderate``, ``hard`` (KITTI's definitions, evaluation.md §2.2)."""
    counts = {"labelled": 0, **{d: 0 for d in DIFFICULTIES}}
    for annos in annos_list:
        rows = np.asarray(annos["name"]) == name
        height = annos["bbox"][rows, 3] - annos["bbox"][rows, 1]
        occ, trunc = annos["occluded"][rows], annos["truncated"][rows]
        counts["labelled"] += int(rows.sum())
        for d, key in enumerate(DIFFICULTIES):
            ok = (height > MIN_HEIGHT[d]) & (occ <= MAX_OCCLUSION[d]) & (trunc <= MAX_TRUNCATION[d])
            counts[key] += int(ok.sum())
    return counts
