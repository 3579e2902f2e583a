"""The text tables of a KITTI grid's report: Table 1 in the paper's layout as Markdown, LaTeX and CSV
(:func:`table_rows`, :func:`render_table`), the three metrics (:func:`render_metrics`), the trained
parameters (:func:`render_parameters`), the deltas against the host with their intervals
(:func:`render_deltas`, :func:`render_delta_matrix`)."""
from __future__ import annotations

from typing import Any, Sequence

from bfr.bench.load import REPORTED_METRICS, Run
from bfr.bench.paper import grouped_corruptions, label
from bfr.bench.stats import ranks, summary
from bfr.eval.kitti import metric_label


def table_rows(run: Run, stats: dict[str, dict[str, Any]]) -> list[tuple[str, str, list[float | None], bool]]:
    """(group, row label, value per model, higher_is_better) in the paper's Table 1 order."""
    rows = [("", "None (AP_clean)", [stats[m]["clean"] for m in run.models], True)]
    for group, names in grouped_corruptions(run.corruptions()).items():
        for c in names:
            rows.append((group, label(c), [stats[m]["per_corruption"].get(c) for m in run.models], True))
    rows.append(("", average_label(run), [stats[m].get("ap_cor") for m in run.models], True))
    rows.append(("", "RCE (%)", [stats[m].get("rce") for m in run.models], False))
    return rows


def average_label(run: Run) -> str:
    """Row label of the mean over corruptions: AP_cor when the run covers its whole suite."""
    n, total = len(run.corruptions()), run.suite_size()
    if total is None or n >= total:
        return "Average (AP_cor)"
    return f"Average of {n} of {total} corruptions"


def render_table(run: Run, rows: list, fmt: str) -> str:
    """Table 1 as ``markdown``, ``latex`` or ``csv``: best bold, second underlined in LaTeX and in
    italics in Markdown (which has no underline); CSV is unmarked."""
    mark = {"markdown": ("**{}**", "*{}*"), "latex": ("\\textbf{{{}}}", "\\underline{{{}}}"),
            "csv": ("{}", "{}")}[fmt]
    sep = {"markdown": " | ", "latex": " & ", "csv": ","}[fmt]
    head = ["Group", "Corruption"] + run.models
    lines = []
    if fmt == "markdown":
        lines += ["| " + sep.join(head) + " |", "|" + "---|" * len(head)]
    elif fmt == "latex":
        lines += ["\\begin{tabular}{ll" + "c" * len(run.models) + "}", "\\toprule",
                  sep.join(head).replace("_", "\\_") + " \\\\", "\\midrule"]
    else:
        lines.append(sep.join(head))
    previous = None
    for group, name, values, higher in rows:
        ranks_ = ranks(values, higher)
        cells = []
        for v, r in zip(values, ranks_):
            text = "" if v is None else f"{v:.2f}"
            cells.append(mark[r].format(text) if r < 2 and text else text)
        shown = group if group != previous else ""
        previous = group
        body = sep.join([shown, name] + cells)
        if fmt == "markdown":
            lines.append("| " + body + " |")
        elif fmt == "latex":
            lines.append(body.replace("%", "\\%").replace("_", "\\_") + " \\\\")
        else:
            lines.append(body)
    if fmt == "latex":
        lines += ["\\bottomrule", "\\end{tabular}"]
    return "\n".join(lines) + "\n"


def ci(triple: Sequence[float]) -> str:
    delta, lo, hi = triple
    return f"{delta:+.2f} [{lo:+.2f}, {hi:+.2f}]"


def metric_name(metric: str) -> str:
    """Short column name of a reported metric: ``3D@0.7``, ``BEV@0.7``, ``3D@0.5``."""
    return metric_label(metric).split(" ")[1]


def render_metrics(run: Run, metrics: Sequence[str] = REPORTED_METRICS) -> str:
    """AP_clean and the mean over corruptions of every model in each metric (Markdown)."""
    avg = "AP_cor" if average_label(run) == "Average (AP_cor)" else "mean AP"
    head = ["model"] + [f"{metric_name(k)} {q}" for k in metrics for q in ("AP_clean", avg)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    stats = {k: summary(run, k) for k in metrics}
    for m in run.models:
        vals = [stats[k][m].get(q) for k in metrics for q in ("clean", "ap_cor")]
        lines.append("| " + " | ".join([m] + ["" if v is None else f"{v:.2f}" for v in vals]) + " |")
    return "\n".join(lines) + "\n"


def render_deltas(d: dict[str, dict[str, Any]]) -> str:
    """Delta AP_clean and delta AP_cor of each repaired model in each reported metric, with CIs (Markdown)."""
    metrics = list(next(iter(d.values()))["metrics"]) if d else list(REPORTED_METRICS)
    head = ["model", "quantity"] + [f"delta {metric_name(k)} [95% CI]" for k in metrics]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m, entry in d.items():
        for key, title in (("clean", "AP_clean"), ("ap_cor", "AP_cor")):
            lines.append("| " + " | ".join([m, title] + [ci(entry["metrics"][k][key]) for k in metrics]) + " |")
    return "\n".join(lines) + "\n"


def render_delta_matrix(d: dict[str, dict[str, Any]]) -> str:
    """Per-corruption delta AP (primary metric) of each repaired model with CIs: corruption x model."""
    models = list(d)
    lines = ["| corruption | " + " | ".join(models) + " |", "|" + "---|" * (len(models) + 1)]
    if models:
        for c in d[models[0]]["per_corruption"]:
            lines.append(f"| {label(c)} | " + " | ".join(ci(d[m]["per_corruption"][c]) for m in models) + " |")
    return "\n".join(lines) + "\n"


def render_parameters(run: Run) -> str:
    """Per model the parameters its method trains and all it runs (the grid's clean-cell records;
    Markdown): 0 for the frozen host, the repair's, all of a baseline host, Tent's norm affine ones."""
    lines = ["| model | trained parameters | all parameters | trained share |", "|---|---|---|---|"]
    for m in run.models:
        counts = next((c["parameters"] for (mm, _, _), c in run.cells.items() if mm == m and "parameters" in c), None)
        if counts is None:
            continue
        share = 100 * counts["trained"] / max(counts["total"], 1)
        lines.append(f"| {m} | {counts['trained']:,d} | {counts['total']:,d} | {share:.2f}% |")
    return "\n".join(lines) + "\n" if len(lines) > 2 else ""
