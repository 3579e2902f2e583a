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
* ``index.html`` — one static page with all of it, captions and the run's provenance;
* with ``--select`` (a dev grid only), ``selection.md`` / ``selection.json`` — the candidate the dev rule
  chooses (``bfr.bench.select``).

Classes or difficulties with fewer than 41 ground truths get a note: their AP_R40 is capped below
100 (``bfr.eval.kitti.ap_r40_ceiling``).

A grid on nuScenes data is reported in the layout of the paper's Tables 2 / 3 instead
(``bfr.bench.nuscenes_report``).

This module puts the report together and holds ``bfr report``; the parts live in ``bfr.bench.load`` (the
run folder read back), ``bfr.bench.stats`` (summaries, bootstrap intervals), ``bfr.bench.tables`` (Markdown,
LaTeX, CSV), ``bfr.bench.figures`` (matplotlib), ``bfr.bench.page`` (the HTML page) and
``bfr.bench.provenance``.
"""
from __future__ import annotations

import json
import logging
import shlex
import sys
from pathlib import Path
from typing import Any

from tqdm import tqdm

from bfr.bench.figures import (
    QUALITATIVE_SELECTIONS, figure_delta_heatmap, figure_diagnostics, figure_qualitative, figure_severity,
)
from bfr.bench.layout import REPORT_DIR
from bfr.bench.load import REPORTED_METRICS, Run, diagnose_result
from bfr.bench.nuscenes_report import write_nuscenes_report
from bfr.bench.page import render_html
from bfr.bench.paper import PRIMARY_METRIC
from bfr.bench.provenance import provenance
from bfr.bench.select import render_selection, select
from bfr.bench.stats import deltas, summary
from bfr.bench.tables import (
    average_label, render_delta_matrix, render_deltas, render_metrics, render_parameters, render_table, table_rows,
)
from bfr.cli_fields import bounded
from bfr.data._io import atomic_write_text, folder_written_whole, writer_lock

log = logging.getLogger(__name__)


def write_report(folder: str | Path, bootstrap: int = 1000, seed: int = 0, qualitative: str | None = None,
                 qualitative_selection: str = "random", command: str | None = None,
                 progress: bool = True, choose: bool = False) -> Path:
    """Write every table, figure and the HTML page of the run in ``folder``; returns ``RUN/report``.

    ``qualitative``: model of the bird's-eye figure (default: the last); ``qualitative_selection``:
    ``"random"`` (frames drawn with ``seed``) or ``"recovery"``; ``command``: shown as provenance;
    ``choose``: also apply the dev selection rule (``bfr.bench.select``; refused on a val grid).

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
    selection = select(run, bootstrap, seed) if choose else None
    out = run.folder / REPORT_DIR
    with writer_lock(run.folder, part="report"), folder_written_whole(out) as tmp:
        if selection is not None:
            atomic_write_text(tmp / "selection.md", render_selection(selection))
            atomic_write_text(tmp / "selection.json", json.dumps(selection, indent=2))
        if nuscenes:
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
    diagnostics = diagnose_result(run)
    if diagnostics is not None:
        # bfr.bench.diagnose imports torch: loaded only for a run folder that holds a diagnose.json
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
    p.add_argument("--select", action="store_true",
                   help="also choose among the run's candidates (every model but the host) by the dev rule: the "
                   "highest AP_cor (nuScenes: mAP_cor), ties within the paired 95 %% interval broken by the clean "
                   "score; writes report/selection.md (refused on a val grid; default off)")
    p.set_defaults(func=run)


def run(args: Any) -> int:
    command = shlex.join(["bfr"] + sys.argv[1:]) if sys.argv and sys.argv[0].endswith("bfr") else None
    out = write_report(args.run, args.bootstrap, args.seed, args.qualitative, args.qualitative_frames,
                       command=command, choose=args.select)
    print_report(out)
    return 0


def print_report(out: Path) -> None:
    """What ``bfr report`` and ``bfr demo`` print: Table 1, the three metrics, the deltas and the
    small-sample notes, as far as the report folder ``out`` holds them."""
    for name in ("table.md", "metrics.md", "parameters.md", "deltas.md", "diagnose.md", "selection.md"):
        if (out / name).is_file():
            print((out / name).read_text())
    if (out / "report.json").is_file():
        for note in json.loads((out / "report.json").read_text()).get("notes", []):
            print(f"note: {note}")
    print(f"report: {out / 'index.html'}")
