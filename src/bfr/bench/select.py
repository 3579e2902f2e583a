"""Choosing among candidate models on a dev grid: ``bfr report RUN --select``.

The rule (BENCHMARKS.md, "Every attempt on the dev split"): the candidate with the highest robust score wins
(KITTI: AP_cor, Car 3D AP_R40 moderate at IoU 0.7, the mean over every corrupted cell; nuScenes-C: mAP_cor);
a candidate whose paired 95 % bootstrap interval of (its score - the best's) reaches 0 is a tie with the best
(the same resample of frames in every cell for both), and among the tied candidates the higher clean score
decides. Every model of the run except the first (the host) is a candidate, and every one must have all its
cells. Selection reads the dev split (or train frames a ``--holdout`` kept out of training), never val or test.
"""
from __future__ import annotations

from typing import Any, Callable, Mapping

from bfr.bench.load import Run
from bfr.bench.nuscenes_report import CellScores, is_table3, quantities
from bfr.bench.paper import PRIMARY_METRIC
from bfr.bench.stats import grid_bootstrap, summary
from bfr.eval.bootstrap import bootstrap_delta

#: Splits that results are reported on: selection never reads them.
HELD_OUT = ("val", "test")


def choose(robust: Mapping[str, float], clean: Mapping[str, float],
           paired: Callable[[str, str], tuple[float, float, float]]) -> tuple[str, list[dict[str, Any]]]:
    """(the chosen candidate, one row per candidate): ``robust`` / ``clean`` scores per candidate;
    ``paired(best, m)`` the (delta, lo, hi) of robust(m) - robust(best) on shared resamples. Rows:
    name, robust, clean, delta / lo / hi against the best (0 for the best itself), tie, chosen."""
    if not robust:
        raise ValueError("no candidate to choose from: the run holds the host only")
    best = max(robust, key=lambda m: robust[m])
    rows = []
    for m in robust:
        delta, lo, hi = (0.0, 0.0, 0.0) if m == best else paired(best, m)
        rows.append({"name": m, "robust": robust[m], "clean": clean[m], "delta": delta, "lo": lo, "hi": hi,
                     "tie": m == best or hi >= 0.0})
    chosen = max((r for r in rows if r["tie"]), key=lambda r: r["clean"])["name"]
    for r in rows:
        r["chosen"] = r["name"] == chosen
    return chosen, rows


def select(run: Run, n: int = 1000, seed: int = 0) -> dict[str, Any]:
    """The rule applied to a grid run: ``{"chosen", "rows", "robust", "clean", "split", "bootstrap"}``.
    Raises ``ValueError`` for a run on any split but dev (or a train holdout), a run whose host or a candidate
    lacks cells, and a nuScenes-R run."""
    split = str(run.config.get("split", ""))
    if split in HELD_OUT:
        raise ValueError(f"{run.folder}: a grid on the {split!r} split; candidates are chosen on dev, never on "
                         f"{split} (run the grid with --split dev)")
    if split != "dev" and not (split == "train" and run.config.get("holdout", 0)):
        raise ValueError(f"{run.folder}: a grid on split {split or '(none recorded)'!r}; selection reads the dev "
                         "split (or train frames kept out with --holdout)")
    listed = [m["name"] for m in run.config.get("models", [])]
    left_out = [m for m in listed if m not in run.models]
    if left_out:
        raise ValueError(f"{run.folder}: {', '.join(left_out)} lack cells; run `bfr grid` again to finish before "
                         "choosing")
    candidates = run.models[1:]
    if run.config.get("format") == "nuscenes":
        if is_table3(run):
            raise ValueError(f"{run.folder}: a nuscenes-r grid; choose on a nuscenes-c dev grid (mAP_cor)")
        scores, qs = CellScores(run), quantities(run)
        robust_q, clean_q = qs[("cor", "mean_ap")], qs[("clean", "mean_ap")]

        def score(q: Any, m: str, w: Any = None) -> float:
            return q(lambda cell: scores(m, cell, w))

        robust = {m: score(robust_q, m) for m in candidates}
        clean = {m: score(clean_q, m) for m in candidates}

        def paired(best: str, m: str) -> tuple[float, float, float]:
            return tuple(bootstrap_delta(lambda w: score(robust_q, m, w) - score(robust_q, best, w),
                                         run.n_frames(), n, seed))
        names = ("mAP_cor", "mAP clean")
    else:
        stats = summary(run)
        robust = {m: stats[m]["ap_cor"] for m in candidates if "ap_cor" in stats[m]}
        clean = {m: stats[m]["clean"] for m in robust}
        corrupted = [(c, s) for c in run.grid(run.models[0]) for s in run.severities()]

        def paired(best: str, m: str) -> tuple[float, float, float]:
            return grid_bootstrap(run, best, m, corrupted, n, seed, PRIMARY_METRIC)
        names = ("AP_cor", "AP clean")
    chosen, rows = choose(robust, clean, paired)
    return {"chosen": chosen, "rows": rows, "robust": names[0], "clean": names[1], "split": split, "bootstrap": n}


def render_selection(result: Mapping[str, Any]) -> str:
    """The selection as Markdown: one row per candidate, the chosen one in bold."""
    lines = [f"Chosen on `{result['split']}` ({result['robust']} highest; a paired 95 % interval of the difference "
             f"to the best that reaches 0 is a tie; among ties the higher {result['clean']}; {result['bootstrap']} "
             "resamples): **" + result["chosen"] + "**", "",
             f"| candidate | {result['robust']} | {result['clean']} | {result['robust']} - best [95 % CI] | tie | "
             "chosen |", "|---|---|---|---|---|---|"]
    for r in result["rows"]:
        name = f"**{r['name']}**" if r["chosen"] else r["name"]
        lines.append(f"| {name} | {r['robust']:.2f} | {r['clean']:.2f} | {r['delta']:+.2f} [{r['lo']:+.2f}, "
                     f"{r['hi']:+.2f}] | {'yes' if r['tie'] else 'no'} | {'yes' if r['chosen'] else ''} |")
    return "\n".join(lines) + "\n"
