"""Paper-style reports of a grid run (``bfr report RUN``).

Writes into ``RUN/report/``:

* ``table.md`` / ``table.tex`` / ``table.csv`` / ``report.json`` — the layout of the paper's Table 1
  in the primary metric (Car 3D AP_R40 at IoU 0.7, moderate): rows are the corruptions grouped
  Weather / Sensor / Motion / Object, columns the models, then AP_clean, AP_cor and RCE; the best
  value of a row in bold, the second best underlined (LaTeX, HTML) or in italics (Markdown);
* ``metrics.md`` — AP_clean and AP_cor of every model in the three reported metrics
  (``REPORTED_METRICS``: 3D@0.7, BEV@0.7, 3D@0.5, moderate);
* ``parameters.md`` — per model the parameters its method trains and all it runs (the frozen host:
  none; a repair: its own; a baseline host such as a fine-tuned one: all; Tent: the normalization
  layers' affine parameters);
* ``deltas.md`` — each other model (repairs and baselines) against the host: delta AP_clean and delta AP_cor in each
  reported metric with a 95 % paired bootstrap interval over frames (the same resampled frames in
  every cell); ``delta_matrix.md`` — the per-corruption deltas as a corruption x model matrix;
* ``figures/*.png`` (matplotlib, sized for a paper column or page at ``PAPER_DPI``) — the delta-AP
  heat map, AP against severity, a bird's-eye qualitative comparison (the paper's Figure 3 rules:
  score >= 0.5, centre distance <= 1.5 m; frames drawn at random with a seed unless asked for the
  largest recoveries), and the paper's §4.4 diagnostics (BFR-C residual-to-feature amplitude per level,
  BFR-L routing weights and rho);
* ``index.html`` — one static page with all of it, captions and the run's provenance.

Classes or difficulties with fewer than 41 ground truths get a note: their AP_R40 is capped below
100 (``bfr.eval.kitti.ap_r40_ceiling``).

A grid on nuScenes data is reported in the layout of the paper's Tables 2 / 3 instead
(``bfr.bench.nuscenes_report``).
"""
from __future__ import annotations

import dataclasses
import hashlib
import html
import json
import logging
import shlex
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from tqdm import tqdm

from bfr.bench.grid import (
    CLEAN, GT, GT_KEYS, KITTI_CLASSES, PRIMARY_METRIC, GridConfig, annos_from_json, cell_dir, read_cell_file,
)
from bfr.cli_fields import bounded, command_line
from bfr.data._io import atomic_savefig, atomic_write_text, folder_written_whole, read_json, writer_lock

log = logging.getLogger(__name__)

#: Row groups of the paper's Table 1 (KITTI-C corruption names of ``bfr.corrupt``).
GROUPS: dict[str, tuple[str, ...]] = {
    "Weather": ("snow", "rain", "fog", "strong_sunlight"),
    "Sensor": ("density", "cutout", "crosstalk", "gaussian_l", "uniform_l", "impulse_l",
               "gaussian_c", "uniform_c", "impulse_c"),
    "Motion": ("moving_object", "motion_blur"),
    "Object": ("local_density", "local_cutout", "local_gaussian", "local_uniform", "local_impulse"),
}
#: Display names as in the paper's table.
LABELS = {"strong_sunlight": "S.L.", "gaussian_l": "Gaussian (L)", "uniform_l": "Uniform (L)",
          "impulse_l": "Impulse (L)", "gaussian_c": "Gaussian (C)", "uniform_c": "Uniform (C)",
          "impulse_c": "Impulse (C)", "moving_object": "Moving Obj.", "motion_blur": "Motion Blur"}
#: Figure 3 of the paper: a detection counts at score >= 0.5 within 1.5 m (BEV centre distance).
QUALITATIVE_SCORE, QUALITATIVE_DISTANCE = 0.5, 1.5
#: Metrics of the summary and delta tables: the primary one (3D at IoU 0.7), BEV at 0.7, 3D at 0.5.
REPORTED_METRICS = (PRIMARY_METRIC, "Car_bev/moderate_R40", "Car_3d@0.5/moderate_R40")
#: Figure widths (inches) of a two-column paper's column and page, and the resolution figures are saved at.
COLUMN_WIDTH, PAGE_WIDTH, PAPER_DPI = 3.5, 7.0, 300
#: How the bird's-eye figure picks its frames: at random with a seed, or those where the repair
#: recovers most host misses (a best case, said so in its caption).
QUALITATIVE_SELECTIONS = ("random", "recovery")


def label(name: str) -> str:
    return LABELS.get(name, name.replace("_", " ").title())


@dataclasses.dataclass
class Run:
    """A grid run read back: per (model, corruption, severity) the cell record."""

    folder: Path
    config: dict[str, Any]
    models: list[str]
    cells: dict[tuple[str, str, int], dict[str, Any]]

    @classmethod
    def load(cls, folder: str | Path) -> "Run":
        folder = Path(folder)
        spec_path = folder / "grid.json"
        if not spec_path.is_file():
            raise FileNotFoundError(f"{spec_path}: missing (is {folder} a `bfr grid` run folder?)")
        spec = read_json(spec_path, "grid run file")
        try:
            models = [m["name"] for m in spec["config"]["models"]]
            spec_cells = [(str(c), int(s)) for c, s in spec["cells"]]
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{spec_path}: not a grid run file ({type(exc).__name__}: {exc})") from None
        cells: dict[tuple[str, str, int], dict[str, Any]] = {}
        missing = []
        for corruption, severity in spec_cells:
            for m in models:
                path = cell_dir(folder, corruption, severity) / f"{m}.json"
                if path.is_file():
                    try:
                        cells[(m, corruption, severity)] = read_cell_file(path)
                    except ValueError as exc:
                        raise ValueError(f"{exc}; rerun `bfr grid` on {folder} to recompute it") from None
                else:
                    missing.append(f"{m}/{corruption}_s{severity}")
        if missing:
            incomplete = list(dict.fromkeys(m.split("/")[0] for m in missing))
            log.warning("%s: %d cell result(s) missing (run `bfr grid` again to finish), e.g. %s; "
                        "left out of the report: %s", folder, len(missing), ", ".join(missing[:3]),
                        ", ".join(incomplete))
            models = [m for m in models if m not in incomplete]
            cells = {k: v for k, v in cells.items() if k[0] in models}
            if not models:
                raise ValueError(f"{folder}: no model has every cell yet (run `bfr grid` again to finish)")
        return cls(folder, spec["config"], models, cells)

    def corruptions(self) -> list[str]:
        seen = dict.fromkeys(c for (_, c, _) in self.cells if c != CLEAN)
        return list(seen)

    def severities(self) -> list[int]:
        return sorted({s for (_, c, s) in self.cells if c != CLEAN})

    _evaluators: dict = dataclasses.field(default_factory=dict, repr=False)

    def ap(self, model: str, corruption: str, severity: int, metric: str = PRIMARY_METRIC) -> float | None:
        """One metric of a cell: as the grid recorded it, else evaluated from the stored detections
        (the grid records OpenPCDet's strict-set keys; ``Car_3d@0.5/...`` comes from the detections)."""
        cell = self.cells.get((model, corruption, severity))
        if cell is None:
            return None
        if metric in cell["metrics"]:
            return float(cell["metrics"][metric])
        return self.evaluator(model, corruption, severity, metric).metric(metric)

    def evaluator(self, model: str, corruption: str, severity: int, metric: str = PRIMARY_METRIC) -> Any:
        """The (cached) ``KittiEvaluator`` of a cell's stored detections for the metric's class."""
        from bfr.eval.kitti import KittiEvaluator, parse_metric

        c = parse_metric(metric).class_id
        key = (model, corruption, severity, c)
        if key not in self._evaluators:
            dets = self.detections(model, corruption, severity)
            self._evaluators[key] = KittiEvaluator(self.gt(corruption, severity), dets, classes=(c,))
        return self._evaluators[key]

    def n_frames(self) -> int:
        return len(next(iter(self.cells.values()))["frame_ids"]) if self.cells else 0

    def suite_size(self) -> int | None:
        """Corruptions in the run's suite (None when the suite is unknown)."""
        from bfr.corrupt import names

        try:
            return len(names(self.config.get("suite", "")))
        except (KeyError, ValueError):
            return None

    def ceiling_notes(self, metrics: Sequence[str] = REPORTED_METRICS) -> list[str]:
        """``bfr.eval.kitti.ceiling_notes`` of the clean cell for the metrics' classes / difficulties."""
        from bfr.eval.kitti import CLASS_NAMES, DIFFICULTIES, ceiling_notes, parse_metric

        host = self.models[0]
        if (host, CLEAN, 0) not in self.cells or not self.cells[(host, CLEAN, 0)].get("detections"):
            return []
        counts = {}
        for m in metrics:
            k = parse_metric(m)
            what = f"{CLASS_NAMES[k.class_id]} {DIFFICULTIES[k.difficulty]}"
            counts[what] = self.evaluator(host, CLEAN, 0, m).n_gt(k.class_id, k.difficulty)
        return ceiling_notes(counts)

    def grid(self, model: str, metric: str = PRIMARY_METRIC) -> dict[str, dict[int, float]]:
        """``{corruption: {severity: AP}}`` of the complete corruptions of ``model``."""
        out = {}
        for c in self.corruptions():
            vals = {s: self.ap(model, c, s, metric) for s in self.severities()}
            if all(v is not None for v in vals.values()):
                out[c] = vals
        return out

    def gt_json(self, corruption: str, severity: int) -> list[dict[str, list]]:
        """The cell's ground truth as stored (one JSON annos dict per frame)."""
        path = cell_dir(self.folder, corruption, severity) / f"{GT}.json"
        try:
            return read_cell_file(path, GT_KEYS)["gt"]
        except ValueError as exc:
            raise ValueError(f"{exc}; rerun `bfr grid` on {self.folder} to recompute it") from None

    def gt(self, corruption: str, severity: int) -> list[dict[str, np.ndarray]]:
        return [annos_from_json(g) for g in self.gt_json(corruption, severity)]

    def detections(self, model: str, corruption: str, severity: int) -> list[dict[str, np.ndarray]]:
        return [annos_from_json(d) for d in self.cells[(model, corruption, severity)]["detections"]]


# --- numbers ---------------------------------------------------------------------------------------


def summary(run: Run, metric: str = PRIMARY_METRIC) -> dict[str, dict[str, Any]]:
    """Per model: AP per corruption (mean over severities), AP_clean, AP_cor, RCE (and s2 figures)."""
    from bfr.eval.robustness import ap_cor, rce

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
    from bfr.eval.bootstrap import bootstrap_delta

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


# --- tables ----------------------------------------------------------------------------------------


def grouped_corruptions(corruptions: Sequence[str]) -> dict[str, list[str]]:
    """The run's corruptions in the paper's row groups and order (others last, under "Other")."""
    grouped = {g: [c for c in names if c in corruptions] for g, names in GROUPS.items()}
    other = [c for c in corruptions if not any(c in v for v in grouped.values())]
    if other:
        grouped["Other"] = other
    return {g: v for g, v in grouped.items() if v}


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


def _ranks(values: list[float | None], higher: bool) -> list[int]:
    """0 = best, 1 = second best, 2 = other (ties share a rank)."""
    finite = sorted({v for v in values if v is not None and np.isfinite(v)}, reverse=higher)
    return [finite.index(v) if v is not None and v in finite[:2] else 2 for v in values]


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
        ranks = _ranks(values, higher)
        cells = []
        for v, r in zip(values, ranks):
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


def _ci(triple: Sequence[float]) -> str:
    delta, lo, hi = triple
    return f"{delta:+.2f} [{lo:+.2f}, {hi:+.2f}]"


def metric_name(metric: str) -> str:
    """Short column name of a reported metric: ``3D@0.7``, ``BEV@0.7``, ``3D@0.5``."""
    from bfr.eval.kitti import metric_label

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
            lines.append("| " + " | ".join([m, title] + [_ci(entry["metrics"][k][key]) for k in metrics]) + " |")
    return "\n".join(lines) + "\n"


def render_delta_matrix(d: dict[str, dict[str, Any]]) -> str:
    """Per-corruption delta AP (primary metric) of each repaired model with CIs: corruption x model."""
    models = list(d)
    lines = ["| corruption | " + " | ".join(models) + " |", "|" + "---|" * (len(models) + 1)]
    if models:
        for c in d[models[0]]["per_corruption"]:
            lines.append(f"| {label(c)} | " + " | ".join(_ci(d[m]["per_corruption"][c]) for m in models) + " |")
    return "\n".join(lines) + "\n"


# --- figures ---------------------------------------------------------------------------------------


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.size": 7, "axes.titlesize": 7, "axes.labelsize": 7, "legend.fontsize": 6,
                         "xtick.labelsize": 6, "ytick.labelsize": 6, "figure.titlesize": 8})
    return plt


def _save(fig: Any, path: Path) -> Path:
    """Save at ``PAPER_DPI`` (the size in inches is the figure's printed size) and close."""
    atomic_savefig(fig, path, dpi=PAPER_DPI)
    _plt().close(fig)
    return path


def figure_delta_heatmap(d: dict[str, dict[str, Any]], path: Path, metric: str = PRIMARY_METRIC,
                      average: str = "Average (AP_cor)") -> Path | None:
    """Heat map of delta AP per corruption (rows, paper order, between AP_clean and ``average``, the
    mean over corruptions) and repaired model (columns), each cell the delta and its 95 % interval;
    a paper column wide for up to three models, a page wide beyond."""
    if not d:
        return None
    from bfr.eval.kitti import metric_label

    plt = _plt()
    models = list(d)
    corruptions = list(d[models[0]]["per_corruption"])
    rows = [("clean", "None (AP_clean)")] + [(c, label(c)) for c in corruptions] + [("ap_cor", average)]
    vals = np.array([[(d[m][key] if key in ("clean", "ap_cor") else d[m]["per_corruption"][key]) for m in models]
                     for key, _ in rows])  # (rows, models, 3)
    width = COLUMN_WIDTH if len(models) <= 3 else PAGE_WIDTH
    fig, ax = plt.subplots(figsize=(width, 1.0 + 0.27 * len(rows)), layout="constrained")
    limit = max(float(np.abs(vals[..., 0]).max()), 0.5)
    image = ax.imshow(vals[..., 0], cmap="RdBu", vmin=-limit, vmax=limit, aspect="auto")
    for i in range(len(rows)):
        for j in range(len(models)):
            delta, lo, hi = vals[i, j]
            strong = lo > 0 or hi < 0  # the interval excludes 0
            ax.text(j, i, f"{delta:+.2f}\n[{lo:+.2f}, {hi:+.2f}]", ha="center", va="center", fontsize=5,
                    fontweight="bold" if strong else "normal",
                    color="white" if abs(delta) > 0.6 * limit else "black")
    ax.set_xticks(range(len(models)), models)
    ax.xaxis.tick_top()
    ax.set_yticks(range(len(rows)), [name for _, name in rows])
    ax.axhline(0.5, color="black", lw=0.6)
    ax.axhline(len(rows) - 1.5, color="black", lw=0.6)
    fig.colorbar(image, ax=ax, shrink=0.6, label="delta AP vs host (points)")
    fig.suptitle(f"Delta AP against the host\n{metric_label(metric)}\ncell: delta [95% paired bootstrap interval]; "
                 "bold: excludes 0")
    return _save(fig, path)


def figure_severity(run: Run, path: Path, metric: str = PRIMARY_METRIC) -> Path | None:
    """AP against severity, one panel per corruption in up to four columns, one legend above."""
    from bfr.eval.kitti import metric_label

    sev = run.severities()
    if len(sev) < 2:
        return None
    plt = _plt()
    corruptions = [c for names in grouped_corruptions(run.corruptions()).values() for c in names]
    cols = min(4, len(corruptions))
    rows = int(np.ceil(len(corruptions) / cols))
    width = PAGE_WIDTH if cols > 2 else COLUMN_WIDTH
    fig, axes = plt.subplots(rows, cols, figsize=(width, 0.6 + 1.35 * rows), squeeze=False, sharex=True,
                             sharey=True, layout="constrained")
    for ax, c in zip(axes.flat, corruptions):
        for m in run.models:
            ys = [run.ap(m, c, s, metric) for s in sev]
            if all(y is not None for y in ys):
                ax.plot(sev, ys, marker="o", ms=2.5, lw=1, label=m)
        ax.set_title(label(c))
        ax.set_xticks(sev)
        ax.grid(alpha=0.3, lw=0.4)
    for ax in list(axes.flat)[len(corruptions):]:
        ax.axis("off")
    for ax in axes[:, 0]:
        ax.set_ylabel("AP_R40 (%)")
    for j in range(cols):
        column = [axes[i, j] for i in range(rows) if i * cols + j < len(corruptions)]
        column[-1].set_xlabel("severity")
        column[-1].xaxis.set_tick_params(labelbottom=True)
    handles, names = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, names, loc="outside lower center", ncol=len(names), frameon=False)
    fig.suptitle(f"{metric_label(metric)} against corruption severity")
    return _save(fig, path)


def figure_diagnostics(run: Run, path: Path) -> Path | None:
    """The paper's §4.4: BFR-C amplitude per level (clean vs corrupted), BFR-L routing per corruption."""
    plt = _plt()
    panels = []
    for m in run.models[1:]:
        diag = {(c, s): run.cells[(m, c, s)].get("diagnostics", {}) for (mm, c, s) in run.cells if mm == m}
        if any("camera_amplitude" in v for v in diag.values()):
            panels.append(("camera", m, diag))
        lidar_keys = sorted({k[:-8] for v in diag.values() for k in v if k.endswith("_weights")})
        for key in lidar_keys:
            panels.append((key, m, diag))
    if not panels:
        return None
    fig, axes = plt.subplots(len(panels), 1, figsize=(PAGE_WIDTH, 2.3 * len(panels)), squeeze=False,
                             layout="constrained")
    order = [CLEAN] + [c for names in grouped_corruptions(run.corruptions()).values() for c in names]
    for ax, (kind, m, diag) in zip(axes[:, 0], panels):
        if kind == "camera":
            clean = np.array(diag.get((CLEAN, 0), {}).get("camera_amplitude", []))
            cor = np.array([v["camera_amplitude"] for (c, _), v in diag.items() if c != CLEAN and "camera_amplitude" in v])
            x = np.arange(max(len(clean), cor.shape[1] if cor.size else 0))
            if clean.size:
                ax.bar(x - 0.2, clean, 0.4, label="clean")
            if cor.size:
                ax.bar(x + 0.2, cor.mean(0), 0.4, label="corrupted (mean over cells)")
            ax.set_xticks(x, [f"level {i}" for i in x])
            ax.set_xlabel("camera feature level")
            ax.set_ylabel("||delta_l|| / ||C_l||")
            ax.set_title(f"{m}: camera residual-to-feature amplitude")
        else:
            cells = sorted((k for k in diag if f"{kind}_weights" in diag[k]), key=lambda k: (order.index(k[0]), k[1]))
            w = np.array([diag[k][f"{kind}_weights"] for k in cells])
            bottom = np.zeros(len(cells))
            for e in range(w.shape[1]):
                ax.bar(range(len(cells)), w[:, e], bottom=bottom, label="anchor" if e == 0 else f"candidate {e}")
                bottom += w[:, e]
            ax.set_ylim(0, 1)
            ax.set_ylabel("mean routing weight")
            rho_ax = ax.twinx()
            rho = np.array([diag[k][f"{kind}_rho"] for k in cells])
            rho_ax.plot(range(len(cells)), rho[:, 0], "k.-", lw=0.8, ms=3, label="rho")
            rho_ax.set_ylim(0, 1)
            rho_ax.set_ylabel("rho (normalized entropy)")
            names = [label(c) if c != CLEAN else "clean" for c, _ in cells]
            if len(set(s for _, s in cells if s)) > 1:
                names = [f"{n} s{s}" if s else n for n, (_, s) in zip(names, cells)]
            ax.set_xticks(range(len(cells)), names, rotation=60, ha="right")
            ax.set_title(f"{m}: LiDAR routing at {kind.replace('_', ' ')}")
            extra = rho_ax.get_legend_handles_labels()
            handles, labels = ax.get_legend_handles_labels()
            ax.legend(handles + extra[0], labels + extra[1], loc="upper left", bbox_to_anchor=(1.08, 1.0),
                      frameon=False)
            continue
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.suptitle("Repair diagnostics (paper §4.4)")
    return _save(fig, path)


def _matches(gt_xy: np.ndarray, det_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Greedy one-to-one matching within 1.5 m (BEV centre distance): (GT matched (G,), det is TP (D,))."""
    gm, dm = np.zeros(len(gt_xy), bool), np.zeros(len(det_xy), bool)
    if len(gt_xy) and len(det_xy):
        dist = np.linalg.norm(gt_xy[:, None] - det_xy[None], axis=-1)
        for flat in np.argsort(dist, axis=None):
            g, k = np.unravel_index(flat, dist.shape)
            if dist[g, k] > QUALITATIVE_DISTANCE:
                break
            if not gm[g] and not dm[k]:
                gm[g] = dm[k] = True
    return gm, dm


def _figure3_matches(gt: dict[str, Any], det: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Figure-3 matching of one frame in the camera's BEV plane (x, z of ``location``).

    Returns (rows of the GT Cars in ``gt``, GT matched (G,), indices of the kept detections, TP mask).
    """
    cars = np.flatnonzero(np.asarray(gt["name"]) == "Car")
    gt_xz = np.asarray(gt["location"], dtype=float).reshape(-1, 3)[cars][:, [0, 2]]
    keep = np.flatnonzero(np.asarray(det["score"], dtype=float) >= QUALITATIVE_SCORE)
    det_xz = np.asarray(det["location"], dtype=float).reshape(-1, 3)[keep][:, [0, 2]]
    gm, dm = _matches(gt_xz, det_xz)
    return cars, gm, keep, dm


def bev_coords(forward: np.ndarray, left: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Plot coordinates of every bird's-eye view bfr draws (the report, ``bfr corrupt show``):
    horizontal = metres to the right, vertical = metres forward, so the scene looks as from above
    and behind the vehicle. ``forward`` / ``left``: LiDAR x and y (KITTI)."""
    return -np.asarray(left), np.asarray(forward)


def label_bev_axes(ax: Any) -> None:
    """Axis labels and equal scaling of a ``bev_coords`` plot."""
    ax.set_xlabel("right (m)")
    ax.set_ylabel("forward (m)")
    ax.set_aspect("equal")


def _qualitative_frames(run: Run, model: str, frames: int, selection: str, seed: int) -> list[tuple[str, int, int]]:
    """(corruption, severity, frame index) of the bird's-eye figure: ``frames`` drawn at random with
    ``seed`` among every corrupted cell's frames, or those where ``model`` recovers most host misses."""
    host = run.models[0]
    candidates = [(c, s, i) for (m, c, s), cell in sorted(run.cells.items())
                  if m == model and c != CLEAN and (host, c, s) in run.cells for i in range(len(cell["frame_ids"]))]
    if not candidates:
        return []
    if selection == "random":
        pick = np.random.default_rng(seed).choice(len(candidates), min(frames, len(candidates)), replace=False)
        return [candidates[k] for k in sorted(pick)]
    if selection != "recovery":
        raise ValueError(f"qualitative selection {selection!r}: expected one of {', '.join(QUALITATIVE_SELECTIONS)}")
    gts = {(c, s): run.gt_json(c, s) for c, s, _ in candidates}
    recovered = []
    for c, s, i in candidates:
        _, host_gm, _, _ = _figure3_matches(gts[c, s][i], run.cells[(host, c, s)]["detections"][i])
        _, rep_gm, _, _ = _figure3_matches(gts[c, s][i], run.cells[(model, c, s)]["detections"][i])
        recovered.append(int((rep_gm & ~host_gm).sum()))
    order = np.argsort(-np.asarray(recovered), kind="stable")[:frames]
    return [candidates[k] for k in order]


def qualitative_caption(selection: str, seed: int) -> str:
    """How the bird's-eye figure chose its frames (shown under the figure and in its title)."""
    if selection == "recovery":
        return ("frames where the repair recovers the most host misses (a best case, not a random sample)")
    return f"frames drawn uniformly at random from every corrupted cell (seed {seed})"


def figure_qualitative(run: Run, model: str, path: Path, frames: int = 3, selection: str = "random",
                       seed: int = 0) -> Path | None:
    """Host (top row) vs ``model`` (bottom row) in bird's-eye view on frames chosen by ``selection``
    (``_qualitative_frames``), the paper's Figure 3 rules; orientation of ``bev_coords``."""
    from matplotlib.lines import Line2D

    from bfr.corrupt import apply
    from bfr.data.kitti import KittiDataset

    host = run.models[0]
    chosen = _qualitative_frames(run, model, frames, selection, seed)
    if not chosen:
        return None
    plt = _plt()
    fig, axes = plt.subplots(2, len(chosen), figsize=(PAGE_WIDTH, 5.2), squeeze=False, sharex=True, sharey=True,
                             layout="constrained")
    ds = KittiDataset(run.config["data"], split=run.config["split"])
    for col, (c, s, i) in enumerate(chosen):
        gt = run.gt_json(c, s)[i]
        frame = apply(ds[run.cells[(host, c, s)]["frame_ids"][i]], c, s, seed=run.config["seed"])
        lidar_gt = np.asarray(frame.boxes, dtype=float).reshape(-1, 7)  # rows align with the GT annos
        host_gm = None
        for row, m in enumerate((host, model)):
            ax = axes[row, col]
            det = run.cells[(m, c, s)]["detections"][i]
            cars, gm, keep, dm = _figure3_matches(gt, det)
            boxes = np.asarray(det.get("boxes_lidar", []), dtype=float).reshape(-1, 7)[keep]
            ax.scatter(*bev_coords(frame.points[:, 0], frame.points[:, 1]), s=0.2, c="0.55", linewidths=0,
                       rasterized=True)
            _draw_boxes(ax, lidar_gt[cars], "black")
            _draw_boxes(ax, boxes[dm], "green")
            _draw_boxes(ax, boxes[~dm], "red")
            if row == 0:
                host_gm = gm
            else:
                for g in np.flatnonzero(gm & ~host_gm):
                    x, y = bev_coords(*lidar_gt[cars[g], :2])
                    ax.add_patch(plt.Circle((x, y), 3.0, fill=False, ls="--", color="blue"))
            ax.set_xlim(-40, 40)
            ax.set_ylim(0, 70)
            label_bev_axes(ax)
            ax.label_outer()
            ax.set_title(f"{m}: {label(c)} s{s}, frame {frame.frame_id}")
    handles = [Line2D([], [], color="black", label="ground truth (Car)"),
               Line2D([], [], color="green", label=f"true positive (score >= {QUALITATIVE_SCORE})"),
               Line2D([], [], color="red", label="false positive"),
               Line2D([], [], color="blue", ls="--", label="host miss recovered by the repair")]
    fig.legend(handles=handles, loc="outside lower center", ncol=4, frameon=False)
    fig.suptitle(f"Bird's-eye view, host (top) vs {model} (bottom), match = centre distance <= "
                 f"{QUALITATIVE_DISTANCE} m\n{qualitative_caption(selection, seed)}")
    return _save(fig, path)


def _draw_boxes(ax: Any, boxes: np.ndarray, color: str) -> None:
    """Draw (M, 7) LiDAR boxes as BEV rectangles in ``bev_coords``."""
    from bfr.data.boxes import Boxes3D

    if not len(boxes):
        return
    corners = Boxes3D(np.asarray(boxes, dtype=np.float32)).corners()[:, :4, :2]
    for c in corners:
        loop = np.vstack([c, c[:1]])
        ax.plot(*bev_coords(loop[:, 0], loop[:, 1]), color=color, lw=0.7)


# --- the report ------------------------------------------------------------------------------------


#: ``bfr grid`` flags the report's command always writes, changed from the default or not.
GRID_COMMAND_FIELDS = ("host", "data", "suite", "severities", "out", "split", "seed", "classes")


def grid_command(config: dict[str, Any]) -> str:
    """A ``bfr grid`` command line that reproduces the run's configuration (``RUN/grid.json``'s ``config``):
    the :class:`~bfr.bench.grid.GridConfig` flags (:func:`bfr.cli_fields.command_line`), then one
    ``--repair`` / ``--baseline`` / ``--tent`` per scored model."""
    args = []
    for m in config["models"]:
        if m.get("repair"):
            args += ["--repair", f"{m['name']}={m['repair']}"]
        if m.get("host"):
            args += ["--baseline", f"{m['name']}={m['host']}"]
        if m.get("tent_lr") is not None:
            args += ["--tent", "--tent-lr", str(m["tent_lr"])]
    cfg, always = GridConfig.from_dict(config), GRID_COMMAND_FIELDS
    if not cfg.classes:  # a nuScenes grid's "classes with ground truth": what leaving out --classes gives
        cfg, always = dataclasses.replace(cfg, classes=KITTI_CLASSES), tuple(f for f in always if f != "classes")
    flags = command_line("bfr grid", cfg, always=always, skip=("models",))
    return " ".join([flags, *map(shlex.quote, args)])


def _baseline_provenance(path: str) -> str:
    """Where a baseline host checkpoint came from: its folder, weights checksum and, for a fine-tuned
    host, the host it was fine-tuned from."""
    from bfr.models.checkpoint import WEIGHTS, read_host_meta
    from bfr.runs import resolve_host_dir

    try:
        folder = resolve_host_dir(path)
        source = read_host_meta(folder).get("finetuned_from")
        made = f"; fine-tuned from {source['host']} ({source['fingerprint'][:12]})" if source else ""
        return f"{folder}; weights sha256 {_sha256(folder / WEIGHTS)}{made}"
    except Exception as err:
        return f"{path} (not readable: {type(err).__name__}: {err})"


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


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def provenance(run: Run, bootstrap: int, seed: int, command: str | None,
               qualitative: tuple[str, str, int] | None) -> list[tuple[str, str]]:
    """(what, value) rows: versions, the host and repairs with fingerprints, data, seeds, commands."""
    import bfr

    cfg = run.config
    rows = [("bfr version", bfr.__version__)]
    if command:
        rows.append(("report command", command))
    if all(k in cfg for k in ("host", "data", "suite", "severities", "out", "split", "seed", "classes")):
        rows.append(("grid command (equivalent)", grid_command(cfg)))
        rows.append(("host", cfg["host"]))
        try:
            from bfr.host.freeze import fingerprint
            from bfr.models.checkpoint import load_host

            host_fp = fingerprint(load_host(cfg["host"]))
        except Exception as err:  # the report is still worth writing when the host moved
            host_fp = f"not computed ({type(err).__name__}: {err})"
        rows.append(("host fingerprint", host_fp))
        from bfr.runs import resolve_repair_dir

        for m in cfg["models"]:
            if not m.get("repair"):
                continue
            try:
                folder = resolve_repair_dir(m["repair"])
                meta = json.loads((folder / "repair.json").read_text())
                trained_on = meta.get("host", {}).get("fingerprint", "?")
                same = "the host above" if trained_on == host_fp else f"host {trained_on}"
                value = f"{folder}; weights sha256 {_sha256(folder / 'repair.safetensors')}; trained on {same}"
            except Exception as err:
                value = f"{m['repair']} (not readable: {type(err).__name__}: {err})"
            rows.append((f"repair {m['name']}", value))
        for m in cfg["models"]:
            if m.get("host"):
                rows.append((f"baseline {m['name']}", _baseline_provenance(m["host"])))
        ids = next(iter(run.cells.values()))["frame_ids"] if run.cells else []
        span = f" ({ids[0]} .. {ids[-1]})" if ids else ""
        rows += [("data", f"{cfg['data']}, split {cfg['split']}, {len(ids)} frames{span}"),
                 ("corruptions", f"suite {cfg['suite']}, {len(run.corruptions())} corruptions, severities "
                                 f"{', '.join(map(str, run.severities()))}; corruption seed {cfg['seed']}")]
    rows.append(("bootstrap", f"{bootstrap} frame resamples, seed {seed}, 95% percentile intervals"))
    if qualitative:
        model, selection, qseed = qualitative
        rows.append(("bird's-eye figure", f"{model}; {qualitative_caption(selection, qseed)}"))
    return rows


def write_report(folder: str | Path, bootstrap: int = 1000, seed: int = 0, qualitative: str | None = None,
                 qualitative_selection: str = "random", command: str | None = None,
                 progress: bool = True) -> Path:
    """Write every table, figure and the HTML page of the run in ``folder``; returns ``RUN/report``.

    ``qualitative``: model of the bird's-eye figure (default: the last); ``qualitative_selection``:
    ``"random"`` (frames drawn with ``seed``) or ``"recovery"``; ``command``: shown as provenance.

    The report is written into a temporary folder that then replaces ``RUN/report`` as a whole (a
    killed report leaves the previous one), holding the report's lock of the run folder; ``RUN/report``
    may not be a symbolic link.
    """
    if qualitative_selection not in QUALITATIVE_SELECTIONS:
        raise ValueError(f"qualitative selection {qualitative_selection!r}: expected one of "
                         f"{', '.join(QUALITATIVE_SELECTIONS)}")
    run = Run.load(folder)
    nuscenes = run.config.get("format") == "nuscenes"
    if nuscenes and qualitative is not None:
        raise ValueError(f"--qualitative {qualitative}: a nuScenes report has no bird's-eye figure")
    out = run.folder / "report"
    with writer_lock(run.folder, part="report"), folder_written_whole(out) as tmp:
        if nuscenes:
            from bfr.bench.nuscenes_report import write_nuscenes_report

            write_nuscenes_report(run, tmp, bootstrap, seed, command, progress)
        else:
            _write_kitti_report(run, tmp, bootstrap, seed, qualitative, qualitative_selection, command, progress)
    log.info("report written to %s", out)
    return out


def _write_kitti_report(run: Run, out: Path, bootstrap: int, seed: int, qualitative: str | None,
                        qualitative_selection: str, command: str | None, progress: bool) -> None:
    """The files of :func:`write_report` of a KITTI grid, into the folder ``out``."""
    # one bar (nested bars write cursor escapes into logs): 6 steps plus one per bootstrapped delta
    steps = tqdm(total=6, desc="report", unit="step", disable=not progress, leave=False)
    figs = out / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    stats = summary(run)
    rows = table_rows(run, stats)
    tables = {fmt: render_table(run, rows, fmt) for fmt in ("markdown", "latex", "csv")}
    metrics_md = render_metrics(run)
    parameters_md = render_parameters(run)
    notes = run.ceiling_notes()
    steps.update()
    d = deltas(run, bootstrap, seed, steps)
    target = qualitative or (run.models[-1] if len(run.models) > 1 else None)
    files = {"table.md": tables["markdown"], "table.tex": tables["latex"], "table.csv": tables["csv"],
             "metrics.md": metrics_md, "parameters.md": parameters_md, "deltas.md": render_deltas(d) if d else "",
             "delta_matrix.md": render_delta_matrix(d) if d else "",
             "report.json": json.dumps({"metric": PRIMARY_METRIC, "metrics": list(REPORTED_METRICS), "summary": stats,
                                        "summary_by_metric": {k: summary(run, k) for k in REPORTED_METRICS},
                                        "deltas": d, "notes": notes,
                                        "bootstrap": {"n": bootstrap, "seed": seed}}, indent=2)}
    diagnostics = _diagnose_result(run)
    if diagnostics is not None:
        from bfr.bench.diagnose import render_markdown

        files["diagnose.md"] = render_markdown(diagnostics)
    for name, text in files.items():
        atomic_write_text(out / name, text)
    figures = []
    for make in (lambda: figure_delta_heatmap(d, figs / "delta_ap.png", average=average_label(run)),
                 lambda: figure_severity(run, figs / "ap_vs_severity.png"),
                 lambda: figure_diagnostics(run, figs / "diagnostics.png"),
                 lambda: figure_qualitative(run, target, figs / "qualitative_bev.png", selection=qualitative_selection,
                                            seed=seed) if target else None):
        figures.append(make())
        steps.update()
    prov = provenance(run, bootstrap, seed, command, (target, qualitative_selection, seed) if target else None)
    atomic_write_text(out / "index.html", render_html(run, tables["markdown"], metrics_md, d, figures, prov, notes,
                                                      qualitative_selection, seed, parameters_md))
    steps.update()
    steps.close()


# --- HTML ------------------------------------------------------------------------------------------

_STYLE = ("body{font-family:sans-serif;max-width:1100px;margin:auto;padding:0 1em}"
          "table{border-collapse:collapse;margin:0.5em 0 1.5em}caption{caption-side:top;text-align:left;"
          "font-size:0.9em;padding:0.3em 0;color:#333}td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}"
          "td:first-child,th:first-child{text-align:left}figure{margin:1em 0}figure img{max-width:100%}"
          "figcaption{font-size:0.9em;color:#333}.prov td{text-align:left;font-family:monospace;font-size:0.85em;"
          "word-break:break-all}.note{background:#fff4d6;padding:0.5em}")


def render_html(run: Run, table_md: str, metrics_md: str, d: dict[str, dict[str, Any]], figures: list,
                prov: list[tuple[str, str]], notes: list[str], selection: str, seed: int,
                parameters_md: str = "") -> str:
    """The static report page: sections with titles, every table captioned, every figure in a
    ``<figure>`` with a caption, the run's provenance."""
    from bfr.eval.kitti import metric_label

    esc = html.escape
    primary = metric_label(PRIMARY_METRIC)
    fig = dict(zip(("delta", "severity", "diagnostics", "qualitative"), figures))
    avg = average_label(run)
    total = run.suite_size()
    subset = ("" if avg == "Average (AP_cor)" else
              f" Average (AP_cor) is the mean over all {total} corruptions of the suite; this run has "
              f"{len(run.corruptions())}, so its row is labelled \u201c{esc(avg)}\u201d and is not AP_cor.")
    page = ["<!doctype html><html lang='en'><head><meta charset='utf-8'><title>bfr robustness report</title>",
            f"<style>{_STYLE}</style></head><body>",
            "<h1>Robustness report</h1>",
            f"<p>{esc(str(run.folder))}: {len(run.models)} models ({esc(', '.join(run.models))}) on "
            f"{run.n_frames()} frames, {len(run.corruptions())} corruptions of suite "
            f"{esc(str(run.config.get('suite', '?')))} at severities {esc(', '.join(map(str, run.severities())))}. "
            f"Primary metric: {esc(primary)}.</p>"]
    if notes:
        page.append("<p class='note'><b>Small sample.</b> " + " ".join(esc(n) + "." for n in notes) + "</p>")
    page += ["<h2>Results in the layout of the paper's Table 1</h2>",
             _table_html(table_md, f"{primary} per model (columns) and corruption (rows; mean over severities), "
                         "then AP_clean, the mean over corruptions and the relative corruption error RCE "
                         f"(lower is better). Best of a row in bold, second best underlined.{subset}",
                         underline=True),
             "<h2>Three metrics</h2>",
             _table_html(metrics_md, "AP_clean and the mean over corruptions per model in Car 3D AP_R40 at IoU "
                         "0.7 (primary), BEV AP_R40 at IoU 0.7 and 3D AP_R40 at IoU 0.5, moderate difficulty.")]
    if parameters_md:
        page += ["<h2>Trained parameters</h2>",
                 _table_html(parameters_md, "Parameters each model's method trains, of all it runs: none of the "
                             "frozen host, the repair's, every parameter of a baseline host (e.g. fine-tuned), the "
                             "normalization layers' affine parameters Tent adapts at test time.")]
    if d:
        page += ["<h2>Differences against the host</h2>",
                 _table_html(render_deltas(d), "Delta AP_clean and delta AP_cor of each repaired model against the "
                             "frozen host in each metric, with a 95% paired bootstrap interval over frames (the "
                             "same resampled frames in every cell)."),
                 _matrix_html(d, f"Delta {primary} per corruption (rows) and repaired model (columns), 95% paired "
                              "bootstrap interval in brackets; blue: the repair helps, red: it hurts; bold: the "
                              "interval excludes 0.")]
    if fig.get("delta"):
        page.append(_figure_html(fig["delta"], "The delta matrix as a heat map (the same numbers as the table "
                                 "above)."))
    if fig.get("severity"):
        page += ["<h2>AP against severity</h2>",
                 _figure_html(fig["severity"], f"{primary} of every model at each severity, one panel per "
                              "corruption.")]
    profile = run.folder / "profile.json"
    if profile.is_file():
        from bfr.bench.profile import format_rows

        page += ["<h2>Efficiency</h2>",
                 _table_html(format_rows(json.loads(profile.read_text())),
                             "Efficiency of the host and its repairs (bfr profile, from profile.json in the run "
                             "folder): parameters, latency, FPS, peak memory, GFLOPs; compare with the paper's "
                             "Table 5.")]
    diagnostics = _diagnose_result(run)
    if diagnostics is not None:
        from bfr.bench.diagnose import markdown_tables

        page += ["<h2>Repair diagnostics</h2>",
                 f"<p>From diagnose.json in the run folder (<code>{esc(diagnostics['command'])}</code>), "
                 f"{diagnostics['frames']} frames.</p>"]
        page += [_table_html(table, caption) for caption, table in markdown_tables(diagnostics)]
    if fig.get("diagnostics"):
        page += ["<h2>Diagnostics</h2>",
                 _figure_html(fig["diagnostics"], "Paper §4.4: BFR-C residual-to-feature amplitude per camera "
                              "level (clean vs the mean over corrupted cells) and BFR-L mean routing weights per "
                              "source with rho, the normalized routing entropy, on its own axis.")]
    if fig.get("qualitative"):
        page += ["<h2>Qualitative bird's-eye view</h2>",
                 _figure_html(fig["qualitative"], f"Host (top) and repaired model (bottom) on "
                              f"{qualitative_caption(selection, seed)}. Ground-truth Cars black, true positives "
                              f"green, false positives red (score >= {QUALITATIVE_SCORE}, BEV centre distance <= "
                              f"{QUALITATIVE_DISTANCE} m, as in the paper's Figure 3); dashed blue circles mark "
                              "host misses the repair recovers. Forward is up, right is right.")]
    page += ["<h2>Provenance</h2>", "<table class='prov'><caption>What this report was computed from.</caption>"]
    page += [f"<tr><th>{esc(k)}</th><td>{esc(v)}</td></tr>" for k, v in prov]
    page += ["</table>", "</body></html>"]
    return "\n".join(page) + "\n"


def _diagnose_result(run: Run) -> dict[str, Any] | None:
    """The run folder's ``diagnose.json`` (written by ``bfr diagnose --out RUN``), or None."""
    path = run.folder / "diagnose.json"
    return json.loads(path.read_text()) if path.is_file() else None


def _figure_html(path: Path, caption: str) -> str:
    """A figure shown at its printed share of a page: a column figure at half the page's width."""
    from PIL import Image

    with Image.open(path) as img:
        inches = img.size[0] / img.info.get("dpi", (PAPER_DPI,))[0]
    share = min(100.0, 100.0 * inches / PAGE_WIDTH)
    return (f"<figure><img src='figures/{html.escape(path.name)}' alt='{html.escape(caption)}' "
            f"style='width:{share:.0f}%'><figcaption>{html.escape(caption)}</figcaption></figure>")


def _table_html(md: str, caption: str, underline: bool = False) -> str:
    """A Markdown table as HTML with a caption; ``**x**`` bold, ``*x*`` underlined (``underline``) or italic."""
    rows = [r.strip().strip("|").split("|") for r in md.strip().splitlines() if not r.startswith("|---")]
    out = ["<table>", f"<caption>{html.escape(caption)}</caption>"]
    for i, cells in enumerate(rows):
        tag = "th" if i == 0 else "td"
        body = "".join(f"<{tag}>{_inline(c.strip(), underline)}</{tag}>" for c in cells)
        out.append(f"<tr>{body}</tr>")
    return "\n".join(out + ["</table>"])


def _matrix_html(d: dict[str, dict[str, Any]], caption: str) -> str:
    """The per-corruption delta matrix with heat-map cell colours (blue > 0, red < 0)."""
    models = list(d)
    corruptions = list(d[models[0]]["per_corruption"])
    limit = max([abs(d[m]["per_corruption"][c][0]) for m in models for c in corruptions] + [0.5])
    out = ["<table>", f"<caption>{html.escape(caption)}</caption>",
           "<tr><th>corruption</th>" + "".join(f"<th>{html.escape(m)}</th>" for m in models) + "</tr>"]
    for c in corruptions:
        cells = []
        for m in models:
            delta, lo, hi = d[m]["per_corruption"][c]
            a = min(abs(delta) / limit, 1.0) * 0.6
            colour = f"rgba(33,102,172,{a:.2f})" if delta > 0 else f"rgba(178,24,43,{a:.2f})"
            text = html.escape(_ci((delta, lo, hi)))
            if lo > 0 or hi < 0:
                text = f"<b>{text}</b>"
            cells.append(f"<td style='background:{colour}'>{text}</td>")
        out.append(f"<tr><td>{html.escape(label(c))}</td>{''.join(cells)}</tr>")
    return "\n".join(out + ["</table>"])


def _inline(text: str, underline: bool = False) -> str:
    if text.startswith("**") and text.endswith("**") and len(text) > 4:
        return f"<b>{html.escape(text[2:-2])}</b>"
    if text.startswith("*") and text.endswith("*") and len(text) > 2:
        tag = "u" if underline else "i"
        return f"<{tag}>{html.escape(text[1:-1])}</{tag}>"
    return html.escape(text)


def register(sub: Any) -> None:
    p = sub.add_parser("report", help="write tables, figures and an HTML page for a grid run",
                       description="Markdown / LaTeX / CSV / JSON tables in the paper's layout, delta AP with "
                       "paired bootstrap CIs in three metrics, matplotlib figures sized for a paper and one static "
                       "HTML page with captions and provenance, under RUN/report/. A grid on nuScenes data gets the "
                       "paper's Table 2 (nuscenes-c) or Table 3 (nuscenes-r) in mAP and NDS with paired bootstrap "
                       "CIs over samples (about 13 ms per resample, cell and model on 48 samples).")
    p.add_argument("run", help="grid run folder (from `bfr grid`)")
    p.add_argument("--bootstrap", type=bounded(int, min=1), default=1000, help="bootstrap resamples (default 1000)")
    p.add_argument("--seed", type=bounded(int, min=0), default=0,
                   help="seed of the bootstrap and of the bird's-eye figure's random frames (default 0)")
    p.add_argument("--qualitative", default=None, help="model for the bird's-eye figure (default: the last)")
    p.add_argument("--qualitative-frames", default="random", choices=QUALITATIVE_SELECTIONS,
                   help="how the bird's-eye figure picks its frames: random (with --seed) or recovery (where the "
                   "repair recovers most host misses: a best case, said so in the caption); default random")
    p.set_defaults(func=run)


def run(args: Any) -> int:
    command = shlex.join(["bfr"] + sys.argv[1:]) if sys.argv and sys.argv[0].endswith("bfr") else None
    out = write_report(args.run, args.bootstrap, args.seed, args.qualitative, args.qualitative_frames,
                       command=command)
    print_report(out)
    return 0


def print_report(out: Path) -> None:
    """What ``bfr report`` and ``bfr demo`` print: Table 1, the three metrics, the deltas and the
    small-sample notes, as far as the report folder ``out`` holds them."""
    for name in ("table.md", "metrics.md", "parameters.md", "deltas.md", "diagnose.md"):
        if (out / name).is_file():
            print((out / name).read_text())
    if (out / "report.json").is_file():
        for note in json.loads((out / "report.json").read_text()).get("notes", []):
            print(f"note: {note}")
    print(f"report: {out / 'index.html'}")
