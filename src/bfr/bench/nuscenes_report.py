"""Reports of grids on nuScenes data (``bfr report RUN`` on a ``bfr grid`` run of a nuScenes root) in the
layout of the paper's nuScenes tables.

Writes into ``RUN/report/``:

* ``table.md`` / ``table.tex`` — on a ``nuscenes-r`` run the layout of Table 3 ("nuScenes-R robustness
  under structured sensor failures"): a row per model with clean mAP / NDS, the performance ratio R
  (``bfr.eval.robustness.performance_ratio``: the mean over the displayed failures of 100 x corrupted /
  clean, in mAP and in NDS) and each failure's mAP / NDS, LiDAR failures then camera failures; on any
  other suite (``nuscenes-c``) the layout of Table 2 ("nuScenes-C mAP under common corruptions"): rows
  per corruption in the paper's groups (``bfr.bench.paper.NUSCENES_C_TABLE2``; others under "Other"),
  columns per model in mAP and NDS, then the mean over corruptions (mAP_cor, NDS_cor: ``ap_cor``) and
  RCE (``rce``); the best value of a column group in bold, the second underlined (italics in Markdown);
* ``deltas.md`` — each other model against the host: the differences of those quantities with 95 %
  paired bootstrap intervals over samples (``bfr.eval.bootstrap.bootstrap_delta``; the same resampled
  samples in every cell, scored by ``bfr.eval.nuscenes.NuScenesEvaluator``);
* ``parameters.md``, ``report.json`` (every number) and ``index.html`` (the tables with captions and the
  run's provenance).

Scores are in percent (the devkit's mAP and NDS times 100), as the paper prints them.
"""
from __future__ import annotations

import hashlib
import html
import json
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from tqdm import tqdm

from bfr.bench.layout import CLEAN
from bfr.bench.load import Run
from bfr.bench.page import STYLE, table_html
from bfr.bench.paper import LABELS, NUSCENES_C_TABLE2, NUSCENES_R_TABLE3, PAPER_SUITES
from bfr.bench.provenance import provenance
from bfr.bench.stats import ranks
from bfr.bench.tables import ci, render_parameters
from bfr.corrupt import names as suite_corruptions
from bfr.data._io import atomic_write_text
from bfr.eval.bootstrap import bootstrap_delta
from bfr.eval.robustness import performance_ratio, rce


#: The devkit metrics of the tables, and their column names.
METRICS = {"mean_ap": "mAP", "nd_score": "NDS"}
#: Row names of Table 2 beyond Table 1's (``bfr.bench.paper.LABELS``).
NUSCENES_LABELS = {**LABELS, "fov_lost": "FOV Lost", "motion_compensation": "Compensation"}
#: Table 3's failures on the LiDAR side (the others are camera failures).
LIDAR_FAILURES = ("beam_reduction", "lidar_drop", "limited_fov", "object_failure")

Cell = tuple[str, int]
#: A quantity of one model: ``q(get)`` from ``get(cell) -> {"mean_ap", "nd_score"}`` (devkit fractions).
Quantity = Callable[[Callable[[Cell], Mapping[str, float]]], float]


def label(name: str) -> str:
    """A corruption's row name in Table 2, or its column head in Table 3."""
    if name in NUSCENES_R_TABLE3:
        return NUSCENES_R_TABLE3[name][1]
    return NUSCENES_LABELS.get(name, name.replace("_", " ").title())


class CellScores:
    """A run's cell metrics per model: as the grid stored them (all samples), or on re-weighted samples
    through a (cached) ``NuScenesEvaluator`` of the cell's stored boxes (a bootstrap resample)."""

    def __init__(self, run: Run) -> None:
        self.run = run
        self.classes = run.config.get("classes") or ()
        self.evaluators: dict[tuple[str, Cell], Any] = {}
        self.cache: dict[tuple[str, Cell, bytes], dict[str, float]] = {}
        self.ground_truth: dict[Cell, list[dict]] = {}

    def __call__(self, model: str, cell: Cell, weights: np.ndarray | None = None) -> Mapping[str, float]:
        if weights is None:
            return self.run.cells[(model, *cell)]["metrics"]
        key = (model, cell, hashlib.blake2b(weights.tobytes(), digest_size=16).digest())
        if key not in self.cache:
            self.cache[key] = self.evaluator(model, cell).metrics(weights)
        return self.cache[key]

    def evaluator(self, model: str, cell: Cell) -> Any:
        if (model, cell) not in self.evaluators:
            if cell not in self.ground_truth:
                self.ground_truth[cell] = self.run.gt_json(*cell)
            record = self.run.cells[(model, *cell)]
            # bfr.bench.grid imports torch, which `import bfr.bench.report` does without: loaded for a resample
            from bfr.bench.grid import nuscenes_metrics

            self.evaluators[(model, cell)] = nuscenes_metrics(record["frame_ids"], self.ground_truth[cell],
                                                              record["detections"], self.classes, evaluator=True)
        return self.evaluators[(model, cell)]


def is_table3(run: Run) -> bool:
    """A ``nuscenes-r`` run: reported as Table 3 (else as Table 2)."""
    return run.config.get("suite") == "nuscenes-r"


def corrupted_cells(run: Run) -> dict[str, list[Cell]]:
    """Corruption -> its cells (one per severity) of every model, in the run's order."""
    out: dict[str, list[Cell]] = {}
    for (_, c, s) in run.cells:
        if c != CLEAN and (c, s) not in out.setdefault(c, []):
            out[c].append((c, s))
    return out


def _mean(get: Callable[[Cell], Mapping[str, float]], cells: Sequence[Cell], metric: str) -> float:
    return float(np.mean([100.0 * get(cell)[metric] for cell in cells]))


def quantities(run: Run) -> dict[tuple[str, ...], Quantity]:
    """The reported numbers of one model as functions of its cell metrics, keyed ``(what, metric)`` or
    ``(what, corruption, metric)``: ``clean``; per ``corruption``; Table 2: ``cor`` (the mean over all
    corrupted cells: mAP_cor / NDS_cor) and ``rce``; Table 3: ``ratio`` (R) and ``mean`` (over failures)."""
    cells = corrupted_cells(run)
    every = [cell for group in cells.values() for cell in group]
    out: dict[tuple[str, ...], Quantity] = {}
    for metric in METRICS:
        out[("clean", metric)] = lambda get, k=metric: _mean(get, [(CLEAN, 0)], k)
    for metric in METRICS:
        if is_table3(run):
            out[("ratio", metric)] = lambda get, k=metric: performance_ratio(
                _mean(get, [(CLEAN, 0)], k), {c: _mean(get, g, k) for c, g in cells.items()})
            out[("mean", metric)] = lambda get, k=metric: _mean(get, every, k)
        else:
            out[("cor", metric)] = lambda get, k=metric: _mean(get, every, k)
            out[("rce", metric)] = lambda get, k=metric: rce(_mean(get, [(CLEAN, 0)], k), _mean(get, every, k))
    for c, group in cells.items():
        for metric in METRICS:
            out[("corruption", c, metric)] = lambda get, g=group, k=metric: _mean(get, g, k)
    return out


def summary(run: Run, scores: CellScores) -> dict[str, dict[tuple[str, ...], float]]:
    """Model -> every quantity on all samples (the stored cell metrics)."""
    qs = quantities(run)
    return {m: {key: q(lambda cell, m=m: scores(m, cell)) for key, q in qs.items()} for m in run.models}


def deltas(run: Run, scores: CellScores, n: int = 1000, seed: int = 0,
           bar: Any = None) -> dict[str, dict[tuple[str, ...], tuple[float, float, float]]]:
    """Each model after the first (the host) against the host: (delta, lo, hi) of every quantity, a paired
    bootstrap over samples (the same resample of samples in every cell and for both models)."""
    host, qs = run.models[0], quantities(run)
    out = {}
    for m in run.models[1:]:
        out[m] = {}
        for key, q in qs.items():
            def delta(w: np.ndarray | None, q: Quantity = q, m: str = m) -> float:
                return q(lambda cell: scores(m, cell, w)) - q(lambda cell: scores(host, cell, w))

            out[m][key] = tuple(bootstrap_delta(delta, run.n_frames(), n, seed))
            if bar is not None:
                bar.update()
    return out


# --- tables ----------------------------------------------------------------------------------------


def table2_rows(run: Run, stats: Mapping[str, Mapping[tuple[str, ...], float]]) -> list[tuple[str, str, str, bool]]:
    """(group, row label, quantity key prefix, higher is better) in Table 2's order."""
    present = list(corrupted_cells(run))
    rows = [("", "None (clean)", ("clean",), True)]
    grouped = {g: [c for c in names if c in present] for g, names in NUSCENES_C_TABLE2.items()}
    grouped["Other"] = [c for c in present if not any(c in v for v in grouped.values())]
    for group, names in grouped.items():
        rows += [(group, label(c), ("corruption", c), True) for c in names]
    rows.append(("", average_label(run), ("cor",), True))
    rows.append(("", "RCE (%)", ("rce",), False))
    return rows


def average_label(run: Run) -> str:
    """Row label of the mean over corruptions: mAP_cor / NDS_cor when the run covers its suite (Table
    2's 21 on ``nuscenes-c``)."""
    suite = run.config.get("suite", "")
    n, total = len(corrupted_cells(run)), len(PAPER_SUITES.get(suite) or suite_corruptions(suite))
    return "Average (mAP_cor, NDS_cor)" if n >= total else f"Average of {n} of {total} corruptions"


def _marked(values: list[float], higher: bool, fmt: str) -> list[str]:
    mark = {"markdown": ("**{}**", "*{}*"), "latex": ("\\textbf{{{}}}", "\\underline{{{}}}")}[fmt]
    marks = ranks(values, higher) if len(values) > 1 else [2] * len(values)
    return [mark[r].format(f"{v:.2f}") if r < 2 else f"{v:.2f}" for v, r in zip(values, marks)]


def render_table2(run: Run, stats: Mapping[str, Mapping[tuple[str, ...], float]], fmt: str) -> str:
    """Table 2 as ``markdown`` or ``latex``: per model an mAP and an NDS column."""
    rows = table2_rows(run, stats)
    cells_of = {}
    for _, name, key, higher in rows:
        cells_of[name] = []
        for metric in METRICS:
            values = [stats[m][(*key, metric)] for m in run.models]
            cells_of[name].append(_marked(values, higher, fmt))
    models = run.models
    if fmt == "markdown":
        head = ["Group", "Corruption"] + [f"{m} {METRICS[k]}" for m in models for k in METRICS]
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        previous = None
        for group, name, _, _ in rows:
            values = [cells_of[name][j][i] for i in range(len(models)) for j in range(len(METRICS))]
            lines.append("| " + " | ".join([group if group != previous else "", name] + values) + " |")
            previous = group
        return "\n".join(lines) + "\n"
    k = len(METRICS)
    lines = ["\\begin{tabular}{cc*{%d}{c}}" % (k * len(models)), "\\toprule",
             "\\multicolumn{2}{c}{\\textbf{Corruption}} & "
             + " & ".join(f"\\multicolumn{{{k}}}{{c}}{{{_tex(m)}}}" for m in models) + " \\\\",
             "".join(f"\\cmidrule(lr){{{3 + i * k}-{2 + (i + 1) * k}}}" for i in range(len(models))),
             " & & " + " & ".join(METRICS[j] for _ in models for j in METRICS) + " \\\\", "\\midrule"]
    middle = rows[1:-2]
    sections = ([rows[:1]] + [[r for r in middle if r[0] == g] for g in dict.fromkeys(r[0] for r in middle)]
                + [rows[-2:]])
    for section in sections:
        for i, (group, name, _, _) in enumerate(section):
            values = [cells_of[name][j][m] for m in range(len(models)) for j in range(len(METRICS))]
            if not group:  # a row of its own: clean, average, RCE
                head = f"\\multicolumn{{2}}{{c}}{{{_tex(name)}}}"
            else:
                head = ((f"\\multirow{{{len(section)}}}{{*}}{{\\textbf{{{group}}}}}" if i == 0 else "")
                        + " & " + _tex(name))
            lines.append(head + " & " + " & ".join(values) + " \\\\")
        lines.append("\\midrule")
    lines[-1:] = ["\\bottomrule", "\\end{tabular}"]
    return "\n".join(lines) + "\n"


def table3_columns(run: Run) -> list[tuple[str, tuple[str, ...]]]:
    """(column head, quantity key prefix): clean, R, then the run's failures in Table 3's order (others last)."""
    present = list(corrupted_cells(run))
    order = [c for c in NUSCENES_R_TABLE3 if c in present] + [c for c in present if c not in NUSCENES_R_TABLE3]
    return [("Clean", ("clean",)), ("Perf. ratio (R)", ("ratio",))] + [(label(c), ("corruption", c)) for c in order]


def render_table3(run: Run, stats: Mapping[str, Mapping[tuple[str, ...], float]], fmt: str) -> str:
    """Table 3 as ``markdown`` or ``latex``: a row per model, mAP and NDS per column group."""
    columns = table3_columns(run)
    body = {m: [] for m in run.models}
    for _, key in columns:
        for metric in METRICS:
            for m, text in zip(run.models, _marked([stats[m][(*key, metric)] for m in run.models], True, fmt)):
                body[m].append(text)
    if fmt == "markdown":
        head = ["Method"] + [f"{h} {METRICS[k]}" for h, _ in columns for k in METRICS]
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        lines += ["| " + " | ".join([m] + body[m]) + " |" for m in run.models]
        return "\n".join(lines) + "\n"
    k = len(METRICS)
    failures = [(h, key[1]) for h, key in columns[2:]]
    lidar = sum(c in LIDAR_FAILURES for _, c in failures)
    spans = [(f"\\multicolumn{{{k * lidar}}}{{c}}{{LiDAR failures}}", lidar),
             (f"\\multicolumn{{{k * (len(failures) - lidar)}}}{{c}}{{Camera failures}}", len(failures) - lidar)]
    group_row = " & ".join(["", "\\multicolumn{2}{c}{}", "\\multicolumn{2}{c}{}"] + [s for s, n in spans if n])
    names = " & ".join(["Method"] + [f"\\multicolumn{{{k}}}{{c}}{{{_tex(h)}}}" for h, _ in columns])
    lines = ["\\begin{tabular}{c*{%d}{cc}}" % len(columns), "\\toprule", group_row + " \\\\", names + " \\\\",
             "".join(f"\\cmidrule(lr){{{2 + i * k}-{1 + (i + 1) * k}}}" for i in range(len(columns))),
             " & " + " & ".join(METRICS[j] for _ in columns for j in METRICS) + " \\\\", "\\midrule"]
    lines += [_tex(m) + " & " + " & ".join(body[m]) + " \\\\" for m in run.models]
    lines += ["\\bottomrule", "\\end{tabular}"]
    return "\n".join(lines) + "\n"


def _tex(text: str) -> str:
    return text.replace("\\", "\\textbackslash{}").replace("%", "\\%").replace("_", "\\_").replace("&", "\\&")


QUANTITY_LABELS = {"clean": "clean", "cor": "mean over corruptions (cor)", "rce": "RCE (%)",
                   "ratio": "performance ratio R", "mean": "mean over failures"}


def render_deltas(d: Mapping[str, Mapping[tuple[str, ...], tuple[float, float, float]]]) -> str:
    """Per model and quantity the delta against the host in mAP and NDS with its 95 % interval (Markdown)."""
    head = ["model", "quantity"] + [f"delta {v} [95% CI]" for v in METRICS.values()]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m, entry in d.items():
        prefixes = list(dict.fromkeys(key[:-1] for key in entry))
        for prefix in prefixes:
            what = label(prefix[1]) if prefix[0] == "corruption" else QUANTITY_LABELS[prefix[0]]
            lines.append("| " + " | ".join([m, what] + [ci(entry[(*prefix, k)]) for k in METRICS]) + " |")
    return "\n".join(lines) + "\n"


def _keyed(d: Mapping[tuple[str, ...], Any]) -> dict[str, Any]:
    """Quantity keys as ``what/metric`` or ``corruption/name/metric`` strings (JSON)."""
    return {"/".join(k): v for k, v in d.items()}


def write_nuscenes_report(run: Run, out: Path, bootstrap: int = 1000, seed: int = 0, command: str | None = None,
                          progress: bool = True) -> Path:
    """Write Table 2 or 3 (Markdown, LaTeX), the deltas with CIs, the parameters, ``report.json`` and
    ``index.html`` of a nuScenes grid run into the folder ``out`` (``bfr.bench.report.write_report``
    gives it the temporary folder that becomes ``RUN/report``); returns ``out``."""
    scores = CellScores(run)
    table = "3" if is_table3(run) else "2"
    stats = summary(run, scores)
    render = render_table3 if table == "3" else render_table2
    tables = {fmt: render(run, stats, fmt) for fmt in ("markdown", "latex")}
    bar = tqdm(total=(len(run.models) - 1) * len(quantities(run)), desc="bootstrap", unit="delta",
               disable=not progress, leave=False)
    d = deltas(run, scores, bootstrap, seed, bar)
    bar.close()
    parameters_md = render_parameters(run)
    deltas_md = render_deltas(d) if d else ""
    files = {"table.md": tables["markdown"], "table.tex": tables["latex"], "deltas.md": deltas_md,
             "parameters.md": parameters_md,
             "report.json": json.dumps({"table": table, "metrics": list(METRICS), "scale": "percent",
                                        "summary": {m: _keyed(v) for m, v in stats.items()},
                                        "deltas": {m: _keyed(v) for m, v in d.items()},
                                        "bootstrap": {"n": bootstrap, "seed": seed}}, indent=2)}
    for name, text in files.items():
        atomic_write_text(out / name, text)
    prov = provenance(run, bootstrap, seed, command, None)
    atomic_write_text(out / "index.html", render_html(run, table, tables["markdown"], deltas_md, parameters_md, prov))
    return out


def render_html(run: Run, table: str, table_md: str, deltas_md: str, parameters_md: str,
                prov: list[tuple[str, str]]) -> str:
    """The static report page: the table, the deltas and the parameters with captions, the provenance."""
    esc = html.escape
    if table == "3":
        caption = ("nuScenes-R in the layout of the paper's Table 3: clean mAP / NDS, the performance ratio R "
                   "(the mean over the displayed failures of 100 x corrupted / clean) and each structured "
                   "failure, in percent. Best of a column in bold, second best underlined.")
    else:
        caption = ("nuScenes-C in the layout of the paper's Table 2: mAP and NDS per model (columns) and "
                   "corruption (rows, mean over severities), the mean over corruptions and RCE = 100 (1 - cor "
                   "/ clean) (lower is better), in percent. Best of a row in bold, second best underlined.")
    page = ["<!doctype html><html lang='en'><head><meta charset='utf-8'><title>bfr nuScenes robustness report"
            "</title>", f"<style>{STYLE}</style></head><body>", "<h1>Robustness report (nuScenes)</h1>",
            f"<p>{esc(str(run.folder))}: {len(run.models)} models ({esc(', '.join(run.models))}) on "
            f"{run.n_frames()} samples, {len(corrupted_cells(run))} corruptions of suite "
            f"{esc(str(run.config.get('suite', '?')))}.</p>",
            f"<h2>Results in the layout of the paper's Table {table}</h2>", table_html(table_md, caption, True)]
    if deltas_md:
        page += ["<h2>Differences against the host</h2>",
                 table_html(deltas_md, "Each model minus the frozen host, with a 95% paired bootstrap interval "
                             "over samples (the same resampled samples in every cell).")]
    if parameters_md:
        page += ["<h2>Trained parameters</h2>", table_html(parameters_md, "Parameters each model's method trains.")]
    page += ["<h2>Provenance</h2>", "<table class='prov'><caption>What this report was computed from.</caption>"]
    page += [f"<tr><th>{esc(k)}</th><td>{esc(v)}</td></tr>" for k, v in prov]
    page += ["</table>", "</body></html>"]
    return "\n".join(page) + "\n"
