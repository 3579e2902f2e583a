"""Paired bootstrap confidence interval of the AP difference of two detectors on the same frames.

The paper reports point estimates only; whether "+0.3 AP" is real depends on how much the AP moves
when the evaluation frames change. ``paired_bootstrap`` resamples frame ids with replacement (the
same resample for both detectors: a paired design, Efron & Tibshirani 1993, "An Introduction to
the Bootstrap", ch. 13 percentile intervals), recomputes both APs on every resample and returns
the full-set difference with the percentile interval of the resampled differences.

For KITTI metric keys the overlaps and the per-frame matching statistics of each detector are
computed once (``KittiEvaluator``); a resample only re-weights frames, so 1,000 resamples of a
KITTI-val-sized set take seconds. A detector compared with itself gives exactly [0, 0].
"""
from __future__ import annotations

import logging
from typing import Callable, NamedTuple, Sequence

import numpy as np
from tqdm import tqdm

from bfr.eval.kitti import KittiEvaluator, parse_metric

log = logging.getLogger(__name__)


class PairedDelta(NamedTuple):
    """``delta`` = metric(b) - metric(a) on all frames; [``lo``, ``hi``] its bootstrap interval."""

    delta: float
    lo: float
    hi: float


def resample_weights(n_frames: int, n: int, seed: int) -> np.ndarray:
    """(n, n_frames) int64 multiplicities of ``n`` resamples of ``n_frames`` frame ids with replacement."""
    rng = np.random.default_rng(seed)
    weights = np.zeros((n, n_frames), dtype=np.int64)
    for b in range(n):
        weights[b] = np.bincount(rng.integers(0, n_frames, n_frames), minlength=n_frames)
    return weights


def bootstrap_delta(delta: Callable[[np.ndarray | None], float], n_frames: int, n: int = 1000, seed: int = 0,
                    confidence: float = 0.95, progress: bool = False) -> PairedDelta:
    """``delta(None)`` (a difference on all frames) with the ``confidence`` percentile interval of
    ``delta(w)`` over ``n`` resamples, ``w`` the (n_frames,) multiplicities of ``resample_weights(n_frames,
    n, seed)``. A paired design: ``delta`` scores both detectors (or every cell) on the same ``w``."""
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    samples = np.array([delta(w) for w in tqdm(resample_weights(n_frames, n, seed), desc="bootstrap",
                                                disable=not progress)])
    tail = round((1 - confidence) * 50, 12)  # percent in each tail: 2.5 for 95 %
    lo, hi = np.percentile(samples, [tail, 100 - tail])
    return PairedDelta(float(delta(None)), float(lo), float(hi))


def paired_bootstrap(gt_annos: Sequence[dict], dt_a: Sequence[dict], dt_b: Sequence[dict],
                     metric: str | Callable[[Sequence[dict], Sequence[dict]], float] = "Car_3d/moderate_R40",
                     n: int = 1000, seed: int = 0, confidence: float = 0.95,
                     progress: bool = False) -> PairedDelta:
    """Delta = metric(dt_b) - metric(dt_a) with a ``confidence`` percentile interval over ``n``
    frame resamples (deterministic given ``seed``; ``bootstrap_delta``).

    ``metric`` is a KITTI key (``"Car_3d/moderate_R40"``, ``"Pedestrian_bev/hard_AP11"``, a named
    threshold ``"Car_3d@0.5/moderate_R40"``: ``parse_metric``; fast path) or any
    ``fn(gt_annos, dt_annos) -> float`` (recomputed from scratch on every resample, slow).
    """
    if not (len(gt_annos) == len(dt_a) == len(dt_b)):
        raise ValueError(f"paired bootstrap needs the same frames: {len(gt_annos)} gt, {len(dt_a)} and "
                         f"{len(dt_b)} detection frames")
    if isinstance(metric, str):
        c = parse_metric(metric).class_id
        ev_a, ev_b = (KittiEvaluator(gt_annos, dt, classes=(c,)) for dt in (dt_a, dt_b))

        def delta(w: np.ndarray | None) -> float:
            return ev_b.metric(metric, w) - ev_a.metric(metric, w)
    else:
        def delta(w: np.ndarray | None) -> float:
            idx = np.arange(len(gt_annos)) if w is None else np.repeat(np.arange(len(gt_annos)), w)
            gt = [gt_annos[i] for i in idx]
            return metric(gt, [dt_b[i] for i in idx]) - metric(gt, [dt_a[i] for i in idx])

    result = bootstrap_delta(delta, len(gt_annos), n, seed, confidence, progress)
    log.info("paired bootstrap of %s over %d frames, %d resamples (seed %d): delta %.4f [%.4f, %.4f]",
             metric if isinstance(metric, str) else getattr(metric, "__name__", "metric"),
             len(gt_annos), n, seed, *result)
    return result
