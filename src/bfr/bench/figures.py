"""The matplotlib figures of a KITTI grid's report, sized for a paper column or page at ``PAPER_DPI``: the
delta-AP heat map, AP against severity, the paper's §4.4 diagnostics (BFR-C residual-to-feature
amplitude per level, BFR-L routing weights and rho) and a bird's-eye qualitative comparison (the
paper's Figure 3 rules: score >= 0.5, centre distance <= 1.5 m; frames drawn at random with a seed
unless asked for the largest recoveries), in the bird's-eye orientation every such view of bfr uses
(:func:`bfr.data.plot.bev_coords`)."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.lines import Line2D

from bfr.bench.layout import CLEAN
from bfr.bench.load import Run
from bfr.bench.paper import PRIMARY_METRIC, grouped_corruptions, label
from bfr.corrupt import apply
from bfr.data._io import atomic_savefig
from bfr.data.boxes import Boxes3D
from bfr.data.kitti import KittiDataset
from bfr.data.plot import bev_coords, label_bev_axes
from bfr.eval.kitti import metric_label

#: Figure 3 of the paper: a detection counts at score >= 0.5 within 1.5 m (BEV centre distance).
QUALITATIVE_SCORE, QUALITATIVE_DISTANCE = 0.5, 1.5
#: Figure widths (inches) of a two-column paper's column and page, and the resolution figures are saved at.
COLUMN_WIDTH, PAGE_WIDTH, PAPER_DPI = 3.5, 7.0, 300
#: How the bird's-eye figure picks its frames: at random with a seed, or those where the repair
#: recovers most host misses (a best case, said so in its caption).
QUALITATIVE_SELECTIONS = ("random", "recovery")


def _plt():
    """pyplot on the Agg backend (set when a figure is drawn, not when this module is imported) with the
    paper's font sizes."""
    matplotlib.use("Agg")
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
            cor = np.array([v["camera_amplitude"] for (c, _), v in diag.items()
                            if c != CLEAN and "camera_amplitude" in v])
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


def qualitative_frames(run: Run, model: str, frames: int, selection: str, seed: int) -> list[tuple[str, int, int]]:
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
    (:func:`qualitative_frames`), the paper's Figure 3 rules; orientation of ``bev_coords``."""
    host = run.models[0]
    chosen = qualitative_frames(run, model, frames, selection, seed)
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
    if not len(boxes):
        return
    corners = Boxes3D(np.asarray(boxes, dtype=np.float32)).corners()[:, :4, :2]
    for c in corners:
        loop = np.vstack([c, c[:1]])
        ax.plot(*bev_coords(loop[:, 0], loop[:, 1]), color=color, lw=0.7)
