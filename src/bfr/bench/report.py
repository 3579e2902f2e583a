"""Paper-style reports of a grid run (``bfr report RUN``).

Writes into ``RUN/report/``:

* ``table.md`` / ``table.tex`` / ``table.csv`` / ``report.json`` — the layout of the paper's Table 1:
  rows are the corruptions grouped Weather / Sensor / Motion / Object, columns the models, then
  AP_clean, AP_cor and RCE; the best value of a row in bold, the second best underlined;
* ``deltas.md`` — each repaired model against the host: delta AP_clean and delta AP_cor with a 95 %
  paired bootstrap interval over frames (the same resampled frames in every cell), and per corruption;
* ``figures/*.png`` (matplotlib) — delta-AP bars per corruption, AP against severity, a bird's-eye
  qualitative comparison (the paper's Figure 3 rules: score >= 0.5, centre distance <= 1.5 m), and the
  §4.4 diagnostics (BFR-C residual-to-feature amplitude per level, BFR-L routing weights and rho);
* ``index.html`` — one static page with all of it.
"""
from __future__ import annotations

import dataclasses
import html
import json
import logging
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from bfr.bench.grid import CLEAN, PRIMARY_METRIC, annos_from_json, cell_dir
from bfr.data._io import atomic_write_text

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
        spec = json.loads(spec_path.read_text())
        models = [m["name"] for m in spec["config"]["models"]]
        cells: dict[tuple[str, str, int], dict[str, Any]] = {}
        missing = []
        for corruption, severity in spec["cells"]:
            for m in models:
                path = cell_dir(folder, corruption, severity) / f"{m}.json"
                if path.is_file():
                    cells[(m, corruption, int(severity))] = json.loads(path.read_text())
                else:
                    missing.append(f"{m}/{corruption}_s{severity}")
        if missing:
            log.warning("%s: %d cell result(s) missing (run `bfr grid` again to finish), e.g. %s",
                        folder, len(missing), ", ".join(missing[:3]))
        return cls(folder, spec["config"], models, cells)

    def corruptions(self) -> list[str]:
        seen = dict.fromkeys(c for (_, c, _) in self.cells if c != CLEAN)
        return list(seen)

    def severities(self) -> list[int]:
        return sorted({s for (_, c, s) in self.cells if c != CLEAN})

    def ap(self, model: str, corruption: str, severity: int, metric: str = PRIMARY_METRIC) -> float | None:
        cell = self.cells.get((model, corruption, severity))
        return None if cell is None else float(cell["metrics"][metric])

    def grid(self, model: str, metric: str = PRIMARY_METRIC) -> dict[str, dict[int, float]]:
        """``{corruption: {severity: AP}}`` of the complete corruptions of ``model``."""
        out = {}
        for c in self.corruptions():
            vals = {s: self.ap(model, c, s, metric) for s in self.severities()}
            if all(v is not None for v in vals.values()):
                out[c] = vals
        return out

    def gt(self, corruption: str, severity: int) -> list[dict[str, np.ndarray]]:
        data = json.loads((cell_dir(self.folder, corruption, severity) / "gt.json").read_text())
        return [annos_from_json(g) for g in data["gt"]]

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

    Built on :mod:`bfr.eval.bootstrap` (resample weights) and ``KittiEvaluator`` (matching computed
    once per cell and model; a resample re-weights frames). Returns (delta, lo, hi), 95 % percentile.
    """
    from bfr.eval.bootstrap import resample_weights
    from bfr.eval.kitti import KittiEvaluator, parse_key

    c, difficulty, name, kind = parse_key(metric)
    which = 0 if kind == "AP11" else 1
    evs = []
    for corruption, severity in cells:
        gt = run.gt(corruption, severity)
        pair = [KittiEvaluator(gt, run.detections(m, corruption, severity), classes=(c,))
                for m in (model_a, model_b)]
        evs.append(pair)
    n_frames = len(run.cells[(model_a, cells[0][0], cells[0][1])]["frame_ids"])
    weights = resample_weights(n_frames, n, seed)

    def delta(w: np.ndarray | None) -> float:
        return float(np.mean([b.ap(c, difficulty, name, 0, w)[which] - a.ap(c, difficulty, name, 0, w)[which]
                              for a, b in evs]))

    full = delta(None)
    samples = np.array([delta(w) for w in weights])
    lo, hi = np.percentile(samples, [2.5, 97.5])
    return full, float(lo), float(hi)


def deltas(run: Run, n: int = 1000, seed: int = 0) -> dict[str, dict[str, Any]]:
    """Each repaired model vs the host: clean, AP_cor and per-corruption deltas with bootstrap CIs."""
    host = run.models[0]
    corrupted = [(c, s) for c in run.grid(host) for s in run.severities()]
    out = {}
    for m in run.models[1:]:
        if not run.grid(m):
            continue
        entry = {"clean": grid_bootstrap(run, host, m, [(CLEAN, 0)], n, seed),
                 "ap_cor": grid_bootstrap(run, host, m, corrupted, n, seed),
                 "per_corruption": {c: grid_bootstrap(run, host, m, [(c, s) for s in run.severities()], n, seed)
                                    for names in grouped_corruptions(list(run.grid(m))).values() for c in names}}
        out[m] = entry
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
    rows.append(("", "Average (AP_cor)", [stats[m].get("ap_cor") for m in run.models], True))
    rows.append(("", "RCE (%)", [stats[m].get("rce") for m in run.models], False))
    return rows


def _ranks(values: list[float | None], higher: bool) -> list[int]:
    """0 = best, 1 = second best, 2 = other (ties share a rank)."""
    finite = sorted({v for v in values if v is not None and np.isfinite(v)}, reverse=higher)
    return [finite.index(v) if v is not None and v in finite[:2] else 2 for v in values]


def render_table(run: Run, rows: list, fmt: str) -> str:
    """Table 1 as ``markdown``, ``latex`` or ``csv`` (best bold, second underlined where the format can)."""
    mark = {"markdown": ("**{}**", "<u>{}</u>"), "latex": ("\\textbf{{{}}}", "\\underline{{{}}}"),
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


def render_deltas(d: dict[str, dict[str, Any]]) -> str:
    lines = ["| model | quantity | delta AP | 95% CI |", "|---|---|---|---|"]
    for m, entry in d.items():
        for key, title in (("clean", "AP_clean"), ("ap_cor", "AP_cor")):
            delta, lo, hi = entry[key]
            lines.append(f"| {m} | {title} | {delta:+.2f} | [{lo:+.2f}, {hi:+.2f}] |")
        for c, (delta, lo, hi) in entry["per_corruption"].items():
            lines.append(f"| {m} | {label(c)} | {delta:+.2f} | [{lo:+.2f}, {hi:+.2f}] |")
    return "\n".join(lines) + "\n"


# --- figures ---------------------------------------------------------------------------------------


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def figure_delta_bars(d: dict[str, dict[str, Any]], path: Path) -> Path | None:
    if not d:
        return None
    plt = _plt()
    corruptions = list(next(iter(d.values()))["per_corruption"])
    fig, ax = plt.subplots(figsize=(max(6, 0.45 * len(corruptions) * len(d)), 3.6))
    width = 0.8 / len(d)
    x = np.arange(len(corruptions))
    for i, (m, entry) in enumerate(d.items()):
        vals = np.array([entry["per_corruption"][c] for c in corruptions])
        err = np.abs(vals[:, 1:] - vals[:, :1]).T
        ax.bar(x + i * width, vals[:, 0], width, yerr=err, capsize=2, label=m)
    ax.axhline(0, color="black", lw=0.8)
    ax.set_xticks(x + width * (len(d) - 1) / 2, [label(c) for c in corruptions], rotation=60, ha="right")
    ax.set_ylabel("delta AP vs host (95% CI)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def figure_severity(run: Run, path: Path) -> Path | None:
    sev = run.severities()
    if len(sev) < 2:
        return None
    plt = _plt()
    corruptions = run.corruptions()
    cols = 5
    rows = int(np.ceil(len(corruptions) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3 * cols, 2.4 * rows), squeeze=False, sharey=True)
    for ax, c in zip(axes.flat, corruptions):
        for m in run.models:
            ys = [run.ap(m, c, s) for s in sev]
            if all(y is not None for y in ys):
                ax.plot(sev, ys, marker="o", label=m)
        ax.set_title(label(c), fontsize=9)
        ax.set_xticks(sev)
    for ax in list(axes.flat)[len(corruptions):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.supxlabel("severity")
    fig.supylabel("Car 3D AP_R40 (moderate)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def figure_diagnostics(run: Run, path: Path) -> Path | None:
    """§4.4: BFR-C amplitude per level (clean vs corrupted) and BFR-L routing under each corruption."""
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
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.6), squeeze=False)
    for ax, (kind, m, diag) in zip(axes.flat, panels):
        if kind == "camera":
            clean = np.array(diag.get((CLEAN, 0), {}).get("camera_amplitude", []))
            cor = np.array([v["camera_amplitude"] for (c, _), v in diag.items() if c != CLEAN and "camera_amplitude" in v])
            x = np.arange(max(len(clean), cor.shape[1] if cor.size else 0))
            if clean.size:
                ax.bar(x - 0.2, clean, 0.4, label="clean")
            if cor.size:
                ax.bar(x + 0.2, cor.mean(0), 0.4, label="corrupted (mean)")
            ax.set_xticks(x, [f"level {i}" for i in x])
            ax.set_ylabel("||delta_l|| / ||C_l||")
            ax.set_title(f"{m}: BFR-C residual amplitude")
            ax.legend()
        else:
            order = [CLEAN] + [c for names in grouped_corruptions(run.corruptions()).values() for c in names]
            cells = sorted((k for k in diag if f"{kind}_weights" in diag[k]), key=lambda k: (order.index(k[0]), k[1]))
            w = np.array([diag[k][f"{kind}_weights"] for k in cells])
            bottom = np.zeros(len(cells))
            for e in range(w.shape[1]):
                ax.bar(range(len(cells)), w[:, e], bottom=bottom, label="anchor" if e == 0 else f"candidate {e}")
                bottom += w[:, e]
            rho = np.array([diag[k][f"{kind}_rho"] for k in cells])
            ax.plot(range(len(cells)), rho[:, 0], "k.-", label="rho: entropy")
            ax.set_xticks(range(len(cells)), [label(c) if c != CLEAN else "clean" for c, _ in cells],
                          rotation=70, ha="right", fontsize=7)
            ax.set_ylabel("mean routing weight")
            ax.set_title(f"{m}: BFR-L routing ({kind})")
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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


def figure_qualitative(run: Run, model: str, path: Path, frames: int = 3) -> Path | None:
    """Host vs ``model`` in bird's-eye view on the frames where ``model`` recovers most host misses."""
    from bfr.corrupt import apply
    from bfr.data.kitti import KittiDataset

    host = run.models[0]
    ranked: list[tuple[int, str, int, int]] = []
    for (m, c, s), cell in run.cells.items():
        if m != model or c == CLEAN or (host, c, s) not in run.cells:
            continue
        gts = json.loads((cell_dir(run.folder, c, s) / "gt.json").read_text())["gt"]
        for i, g in enumerate(gts):
            _, host_gm, _, _ = _figure3_matches(g, run.cells[(host, c, s)]["detections"][i])
            _, rep_gm, _, _ = _figure3_matches(g, cell["detections"][i])
            ranked.append((int((rep_gm & ~host_gm).sum()), c, s, i))
    if not ranked:
        return None
    ranked.sort(key=lambda t: -t[0])
    plt = _plt()
    chosen = ranked[:frames]
    fig, axes = plt.subplots(2, len(chosen), figsize=(4.5 * len(chosen), 8), squeeze=False)
    ds = KittiDataset(run.config["data"], split=run.config["split"])
    for col, (_, c, s, i) in enumerate(chosen):
        gt = json.loads((cell_dir(run.folder, c, s) / "gt.json").read_text())["gt"][i]
        frame = apply(ds[run.cells[(host, c, s)]["frame_ids"][i]], c, s, seed=run.config["seed"])
        lidar_gt = np.asarray(frame.boxes, dtype=float).reshape(-1, 7)  # rows align with the GT annos
        host_gm = None
        for row, m in enumerate((host, model)):
            ax = axes[row, col]
            det = run.cells[(m, c, s)]["detections"][i]
            cars, gm, keep, dm = _figure3_matches(gt, det)
            boxes = np.asarray(det.get("boxes_lidar", []), dtype=float).reshape(-1, 7)[keep]
            ax.scatter(frame.points[:, 1], frame.points[:, 0], s=0.05, c="0.6")
            _draw_boxes(ax, lidar_gt[cars], "black")
            _draw_boxes(ax, boxes[dm], "green")
            _draw_boxes(ax, boxes[~dm], "red")
            if row == 0:
                host_gm = gm
            else:
                for g in np.flatnonzero(gm & ~host_gm):
                    x, y = lidar_gt[cars[g], :2]
                    ax.add_patch(plt.Circle((y, x), 3.0, fill=False, ls="--", color="blue"))
            ax.set_xlim(40, -40)
            ax.set_ylim(0, 70)
            ax.set_aspect("equal")
            ax.set_title(f"{m}: {label(c)} s{s}, frame {frame.frame_id}", fontsize=9)
    fig.suptitle("ground truth black, true positives green, false positives red; dashed blue: host misses "
                 f"recovered (score >= {QUALITATIVE_SCORE}, centre distance <= {QUALITATIVE_DISTANCE} m)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _draw_boxes(ax: Any, boxes: np.ndarray, color: str) -> None:
    """Draw (M, 7) LiDAR boxes as BEV rectangles (x up, y to the left)."""
    from bfr.data.boxes import Boxes3D

    if not len(boxes):
        return
    corners = Boxes3D(np.asarray(boxes, dtype=np.float32)).corners()[:, :4, :2]
    for c in corners:
        loop = np.vstack([c, c[:1]])
        ax.plot(loop[:, 1], loop[:, 0], color=color, lw=1)


# --- the report ------------------------------------------------------------------------------------


def write_report(folder: str | Path, bootstrap: int = 1000, seed: int = 0, qualitative: str | None = None) -> Path:
    """Write every table, figure and the HTML page of the run in ``folder``; returns ``RUN/report``."""
    run = Run.load(folder)
    out = run.folder / "report"
    figs = out / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    stats = summary(run)
    rows = table_rows(run, stats)
    d = deltas(run, bootstrap, seed)
    tables = {fmt: render_table(run, rows, fmt) for fmt in ("markdown", "latex", "csv")}
    atomic_write_text(out / "table.md", tables["markdown"])
    atomic_write_text(out / "table.tex", tables["latex"])
    atomic_write_text(out / "table.csv", tables["csv"])
    atomic_write_text(out / "deltas.md", render_deltas(d))
    atomic_write_text(out / "report.json", json.dumps({"metric": PRIMARY_METRIC, "summary": stats, "deltas": d,
                                                       "bootstrap": {"n": bootstrap, "seed": seed}}, indent=2))
    target = qualitative or (run.models[-1] if len(run.models) > 1 else None)
    figures = [figure_delta_bars(d, figs / "delta_ap.png"), figure_severity(run, figs / "ap_vs_severity.png"),
               figure_diagnostics(run, figs / "diagnostics.png"),
               figure_qualitative(run, target, figs / "qualitative_bev.png") if target else None]
    page = ["<!doctype html><html><head><meta charset='utf-8'><title>bfr report</title>",
            "<style>body{font-family:sans-serif;max-width:1100px;margin:auto}table{border-collapse:collapse}"
            "td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}</style></head><body>",
            f"<h1>Robustness report: {html.escape(str(run.folder))}</h1>",
            f"<p>Metric: {PRIMARY_METRIC}; suite {html.escape(run.config['suite'])}; severities "
            f"{run.severities()}; {len(next(iter(run.cells.values()))['frame_ids']) if run.cells else 0} frames.</p>",
            "<h2>Table</h2>", _markdown_to_html(tables["markdown"]),
            "<h2>Deltas against the host (paired bootstrap, 95% CI)</h2>", _markdown_to_html(render_deltas(d))]
    for f in figures:
        if f is not None:
            page.append(f"<h2>{html.escape(f.stem.replace('_', ' '))}</h2><img src='figures/{f.name}' width='100%'>")
    page.append("</body></html>")
    atomic_write_text(out / "index.html", "\n".join(page))
    log.info("report written to %s", out)
    return out


def _markdown_to_html(md: str) -> str:
    rows = [r.strip().strip("|").split("|") for r in md.strip().splitlines() if not r.startswith("|---")]
    out = ["<table>"]
    for i, cells in enumerate(rows):
        tag = "th" if i == 0 else "td"
        body = "".join(f"<{tag}>{_inline(c.strip())}</{tag}>" for c in cells)
        out.append(f"<tr>{body}</tr>")
    return "\n".join(out + ["</table>"])


def _inline(text: str) -> str:
    if text.startswith("**") and text.endswith("**"):
        return f"<b>{html.escape(text[2:-2])}</b>"
    if text.startswith("<u>") and text.endswith("</u>"):
        return f"<u>{html.escape(text[3:-4])}</u>"
    return html.escape(text)


def register(sub: Any) -> None:
    p = sub.add_parser("report", help="write tables, figures and an HTML page for a grid run",
                       description="Markdown / LaTeX / CSV / JSON tables in the paper's layout, delta AP with "
                       "paired bootstrap CIs, matplotlib figures and one static HTML page, under RUN/report/.")
    p.add_argument("run", help="grid run folder (from `bfr grid`)")
    p.add_argument("--bootstrap", type=int, default=1000, help="bootstrap resamples (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    p.add_argument("--qualitative", default=None, help="model for the bird's-eye figure (default: the last)")
    p.set_defaults(func=run)


def run(args: Any) -> int:
    out = write_report(args.run, args.bootstrap, args.seed, args.qualitative)
    print((out / "table.md").read_text())
    print((out / "deltas.md").read_text())
    print(f"report: {out / 'index.html'}")
    return 0
