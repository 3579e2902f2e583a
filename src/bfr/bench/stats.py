"""The numbers of a KITTI grid's report: per model AP per corruption, AP_clean, AP_cor and RCE
(:func:`summary`), each model against the host with paired bootstrap intervals over frames
(:func:`grid_bootstrap`, :func:`deltas`), and the best / second-best ranks tables mark (:func:`ranks`)."""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from bfr.bench.layout import CLEAN
from bfr.bench.load import REPORTED_METRICS, Run
from bfr.bench.paper import PRIMARY_METRIC, grouped_corruptions
from bfr.eval.bootstrap import bootstrap_delta
from bfr.eval.robustness import ap_cor, rce


def summary(run: Run, metric: str = PRIMARY_METRIC) -> dict[str, dict[str, Any]]:
    """Per model: AP per corruption (mean over severities), AP_clean, AP_cor, RCE (and s2 figures)."""
    out = {}
    for m in run.models:
        grid = run.grid(m, metric)
        clean = run.ap(m, CLEAN, 0, metric)
        row: dict[str, Any] = {"clean": clean, "per_corruption": {c: float(np.mean(list(v.values())))
                                                                   for c, v in grid.items()}}
        if grid and clean is not None:
            row["ap_cor"] = ap_cor(grid)
            row["rce"] = rce(clean, row["ap_cor"]) if clean else float("nan")
        out[m] = row
    return out


def grid_bootstrap(run: Run, model_a: str, model_b: str, cells: Sequence[tuple[str, int]], n: int = 1000,
                   seed: int = 0, metric: str = PRIMARY_METRIC) -> tuple[float, float, float]:
    """Paired bootstrap of mean_cells AP(b) - AP(a): the same frame resample in every cell.

    Built on :func:`bfr.eval.bootstrap.bootstrap_delta` and ``KittiEvaluator`` (matching computed once per
    cell and model; a resample re-weights frames). Returns (delta, lo, hi), 95 % percentile.
    """
    evs = [(run.evaluator(model_a, c, s, metric), run.evaluator(model_b, c, s, metric)) for c, s in cells]

    def delta(w: np.ndarray | None) -> float:
        return float(np.mean([b.metric(metric, w) - a.metric(metric, w) for a, b in evs]))

    return tuple(bootstrap_delta(delta, run.n_frames(), n, seed))


def deltas(run: Run, n: int = 1000, seed: int = 0, bar: Any = None) -> dict[str, dict[str, Any]]:
    """Each repaired model vs the host, paired bootstrap (delta, lo, hi) per quantity.

    Per model: ``clean`` and ``ap_cor`` in the primary metric, ``per_corruption`` {corruption:
    triple} in the primary metric, and ``metrics`` {metric: {"clean": triple, "ap_cor": triple}} for
    every ``REPORTED_METRICS`` entry. ``bar`` (a tqdm bar) grows by and advances once per delta.
    """
    host = run.models[0]
    corrupted = [(c, s) for c in run.grid(host) for s in run.severities()]
    out = {}
    todo = [m for m in run.models[1:] if run.grid(m)]
    if bar is not None:
        bar.total += len(todo) * (len(REPORTED_METRICS) * 2 + len(run.grid(host)))
        bar.refresh()

    def boot(m: str, cells: Sequence[tuple[str, int]], metric: str = PRIMARY_METRIC) -> tuple[float, float, float]:
        result = grid_bootstrap(run, host, m, cells, n, seed, metric)
        if bar is not None:
            bar.update()
        return result

    for m in todo:
        per_metric = {k: {"clean": boot(m, [(CLEAN, 0)], k), "ap_cor": boot(m, corrupted, k)} for k in REPORTED_METRICS}
        out[m] = {"clean": per_metric[PRIMARY_METRIC]["clean"], "ap_cor": per_metric[PRIMARY_METRIC]["ap_cor"],
                  "per_corruption": {c: boot(m, [(c, s) for s in run.severities()])
                                     for names in grouped_corruptions(list(run.grid(m))).values() for c in names},
                  "metrics": per_metric}
    return out


def ranks(values: list[float | None], higher: bool) -> list[int]:
    """0 = best, 1 = second best, 2 = other (ties share a rank)."""
    finite = sorted({v for v in values if v is not None and np.isfinite(v)}, reverse=higher)
    return [finite.index(v) if v is not None and v in finite[:2] else 2 for v in values]
