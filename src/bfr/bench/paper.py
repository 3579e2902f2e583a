"""The paper's reported numbers the embedded benchmark is compared with, and the comparison.

``KITTI_C_TABLE1``: Car 3D AP_R40 (moderate) of the paper's two reproduced frozen hosts on KITTI-C
("Repair Before You Fuse: Frozen-Host Adaptation for Corrupted-but-Present Sensors", Table 1,
columns "MVX-Net (repro.)" and "Focals Conv-F (repro.)"), keyed by this project's corruption names;
``"clean"`` is the None row. ``difficulty_profile`` puts a host's per-corruption drop (clean AP
minus corrupted AP) beside theirs with Spearman's rank correlation: whether the corruptions that
hurt real hosts most also hurt ours most.

``KITTI_C_GROUPS`` and ``LABELS``: Table 1's row groups and row names, in which ``bfr report`` lays out
a KITTI grid (``grouped_corruptions``, ``label``); ``PRIMARY_METRIC``: the metric Table 1 reports.

``NUSCENES_C_TABLE2`` and ``NUSCENES_R_TABLE3``: the corruptions of the paper's nuScenes tables (Table
2, "nuScenes-C mAP under common corruptions", and Table 3, "nuScenes-R robustness under structured
sensor failures"), which the ``nuscenes-c`` / ``nuscenes-r`` grids run (``PAPER_SUITES``,
``paper_cells``) and ``bfr report`` lays out.
"""
from __future__ import annotations

import json
import os
from typing import Mapping, Sequence

import numpy as np

from bfr.bench.layout import CLEAN, HOST, cell_dir

#: The metric the paper's KITTI-C tables report: Car 3D AP_R40 at moderate difficulty.
PRIMARY_METRIC = "Car_3d/moderate_R40"

#: name -> (MVX-Net repro., Focals Conv-F repro.), Table 1 of the paper.
KITTI_C_TABLE1: dict[str, tuple[float, float]] = {
    "clean": (78.59, 85.92),
    "snow": (27.29, 34.56), "rain": (43.85, 41.99), "fog": (63.03, 45.08), "strong_sunlight": (73.80, 80.04),
    "density": (77.08, 84.96), "cutout": (72.80, 80.46), "crosstalk": (77.46, 85.83),
    "gaussian_l": (72.20, 81.45), "uniform_l": (77.37, 85.21), "impulse_l": (78.32, 85.98),
    "gaussian_c": (70.48, 81.37), "uniform_c": (75.60, 83.00), "impulse_c": (70.65, 80.59),
    "moving_object": (25.08, 28.20), "motion_blur": (74.95, 81.12),
    "local_density": (75.68, 83.39), "local_cutout": (63.21, 76.70), "local_gaussian": (75.35, 82.15),
    "local_uniform": (78.12, 85.03), "local_impulse": (78.35, 85.81),
}
#: The paper's hosts, in the column order of ``KITTI_C_TABLE1``.
PAPER_HOSTS = ("MVX-Net", "Focals Conv-F")
#: Row groups of the paper's Table 1 (KITTI-C corruption names of ``bfr.corrupt``).
KITTI_C_GROUPS: dict[str, tuple[str, ...]] = {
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


def label(name: str) -> str:
    return LABELS.get(name, name.replace("_", " ").title())


def grouped_corruptions(corruptions: Sequence[str]) -> dict[str, list[str]]:
    """The run's corruptions in the paper's row groups and order (others last, under "Other")."""
    grouped = {g: [c for c in names if c in corruptions] for g, names in KITTI_C_GROUPS.items()}
    other = [c for c in corruptions if not any(c in v for v in grouped.values())]
    if other:
        grouped["Other"] = other
    return {g: v for g, v in grouped.items() if v}


#: Rows of the paper's Table 2, in its groups and order: "the 21-corruption subset of RoboFusion Table 15"
#: (§4, "Common corruptions"), scored at severity 2 (``NUSCENES_C_SEVERITY``); the registry's
#: ``nuscenes-c`` suite less ``moving_object``, which the table does not show.
NUSCENES_C_TABLE2: dict[str, tuple[str, ...]] = {
    "Weather": ("snow", "rain", "fog", "strong_sunlight"),
    "Sensor": ("density", "cutout", "crosstalk", "fov_lost", "gaussian_l", "uniform_l", "impulse_l",
               "gaussian_c", "uniform_c", "impulse_c"),
    "Motion": ("motion_compensation", "motion_blur"),
    "Object": ("local_density", "local_cutout", "local_gaussian", "local_uniform", "local_impulse"),
}
NUSCENES_C_SEVERITY = 2
#: Columns of the paper's Table 3 (nuScenes-R), in its order: failure -> (the severity of its registry
#: entry that gives the table's setting, the column head). The first four are LiDAR failures, the last
#: two camera failures ("The six nuScenes-R cells follow the official composition", §4).
NUSCENES_R_TABLE3: dict[str, tuple[int, str]] = {
    "beam_reduction": (1, "Beam reduction (4 beams)"), "lidar_drop": (1, "LiDAR drop (all)"),
    "limited_fov": (1, "Limited FOV [-60, 60]"), "object_failure": (1, "Object failure (rate 0.5)"),
    "camera_view_drop": (6, "View drop (6 drops)"), "occlusion": (1, "Occlusion (w/ obstacle)"),
}
#: Suite -> the corruptions a grid of it runs by default: the paper's tables'.
PAPER_SUITES: dict[str, tuple[str, ...]] = {
    "nuscenes-c": tuple(n for group in NUSCENES_C_TABLE2.values() for n in group),
    "nuscenes-r": tuple(NUSCENES_R_TABLE3),
}


def suite_groups(suite: str) -> dict[str, tuple[str, ...]]:
    """The row groups of a suite's table: Table 2's for ``nuscenes-c``, Table 3's failures as one group
    for ``nuscenes-r``, Table 1's (``KITTI_C_GROUPS``) otherwise."""
    if suite == "nuscenes-c":
        return NUSCENES_C_TABLE2
    if suite == "nuscenes-r":
        return {"Failures": tuple(NUSCENES_R_TABLE3)}
    return KITTI_C_GROUPS


def paper_cells(suite: str, corruptions: Sequence[str], severities: Sequence[int]) -> list[tuple[str, int]]:
    """The (corruption, severity) cells of a grid: every corruption at every severity, except on
    ``nuscenes-r``, whose failures each have one setting (``NUSCENES_R_TABLE3``)."""
    if suite == "nuscenes-r":
        return [(n, NUSCENES_R_TABLE3[n][0]) for n in corruptions]
    return [(n, s) for n in corruptions for s in severities]


def paper_drops(host: str) -> dict[str, float]:
    """Corruption name -> clean AP minus corrupted AP of one of ``PAPER_HOSTS`` (Table 1)."""
    j = PAPER_HOSTS.index(host)
    clean = KITTI_C_TABLE1["clean"][j]
    return {name: round(clean - aps[j], 2) for name, aps in KITTI_C_TABLE1.items() if name != "clean"}


def spearman(a: Sequence[float], b: Sequence[float]) -> float:
    """Spearman's rank correlation of two (N,) samples: the Pearson correlation of their ranks, tied
    values sharing their mean rank (Spearman, Am. J. Psychol. 15, 1904; ``scipy.stats.spearmanr``'s
    definition). NaN when either sample is constant. Written out so that scoring a grid does not import
    scipy.stats (about a second of start-up)."""
    ra, rb = _mean_ranks(a), _mean_ranks(b)
    if len(ra) != len(rb):
        raise ValueError(f"spearman: samples of {len(ra)} and {len(rb)} values")
    ra, rb = ra - ra.mean(), rb - rb.mean()
    norm = np.sqrt((ra * ra).sum() * (rb * rb).sum())
    return float((ra * rb).sum() / norm) if norm > 0 else float("nan")


def _mean_ranks(x: Sequence[float]) -> np.ndarray:
    """(N,) 1-based ranks of ``x``, ties given the mean of the ranks they span."""
    _, inverse, counts = np.unique(np.asarray(x, dtype=np.float64), return_inverse=True, return_counts=True)
    last = np.cumsum(counts)
    return (last - (counts - 1) / 2.0)[inverse]


def difficulty_profile(clean: float, corrupted: Mapping[str, float]) -> dict:
    """A host's drop per corruption beside the paper's hosts'.

    Args:
        clean: the host's clean AP. corrupted: corruption name -> AP (names of ``KITTI_C_TABLE1``).
    Returns:
        ``{"rows": [{"name", "drop", "MVX-Net", "Focals Conv-F"}, ...], "spearman": {host: rho}}``,
        rho over the corruptions present in ``corrupted`` (NaN with fewer than 3).
    """
    unknown = sorted(set(corrupted) - set(KITTI_C_TABLE1) - {"clean"})
    if unknown:
        raise ValueError(f"corruptions {unknown} are not in the paper's Table 1")
    names = [n for n in KITTI_C_TABLE1 if n in corrupted]
    drops = {n: clean - corrupted[n] for n in names}
    paper = {h: paper_drops(h) for h in PAPER_HOSTS}
    rows = [{"name": n, "drop": drops[n], **{h: paper[h][n] for h in PAPER_HOSTS}} for n in names]
    rho = {h: (spearman([drops[n] for n in names], [paper[h][n] for n in names])
               if len(names) >= 3 else float("nan")) for h in PAPER_HOSTS}
    return {"rows": rows, "spearman": rho}


#: Table 1's weather rows whose retention (AP corrupted / AP clean) a reference host is held to.
RETENTION_ROWS = ("snow", "rain", "fog")
#: Rows that cost the paper's hosts at most ~1 AP (Crosstalk 0.1-1.1, Impulse (L) -0.1-0.3) and the
#: camera noise rows that cost them 2.9-8.1: the targets a realistic host meets (``profile_targets``).
CHEAP_ROWS, CAMERA_NOISE_ROWS = ("crosstalk", "impulse_l"), ("gaussian_c", "uniform_c", "impulse_c")
#: Target bounds: Spearman with Focals Conv-F, the most a cheap row may cost, the least a camera noise
#: row costs, and how far the retention band is widened beyond the paper's two hosts on each side.
MIN_SPEARMAN, MAX_CHEAP_DROP, MIN_CAMERA_DROP, RETENTION_MARGIN = 0.6, 5.0, 2.0, 0.1


def retention_band(name: str, margin: float = RETENTION_MARGIN) -> tuple[float, float]:
    """The range of AP corrupted / AP clean the paper's two hosts span on ``name`` (Table 1), widened by
    ``margin`` on each side: snow (0.25, 0.50), rain (0.39, 0.66), fog (0.42, 0.90)."""
    ratios = [KITTI_C_TABLE1[name][j] / KITTI_C_TABLE1["clean"][j] for j in range(len(PAPER_HOSTS))]
    return min(ratios) - margin, max(ratios) + margin


def profile_targets(profile: dict, clean: float) -> list[dict]:
    """Whether a host breaks the way the paper's hosts do: one ``{"target", "value", "want", "ok"}`` per
    check of a ``difficulty_profile`` (rows missing from the profile are left out)."""
    drops = {r["name"]: r["drop"] for r in profile["rows"]}
    out = [{"target": "Spearman with Focals Conv-F", "value": profile["spearman"]["Focals Conv-F"],
            "want": f">= {MIN_SPEARMAN}", "ok": profile["spearman"]["Focals Conv-F"] >= MIN_SPEARMAN}]
    for name in RETENTION_ROWS:
        if name in drops:
            low, high = retention_band(name)
            value = (clean - drops[name]) / clean if clean else float("nan")
            out.append({"target": f"{name} retention", "value": value, "want": f"{low:.2f}-{high:.2f}",
                        "ok": low <= value <= high})
    out += [{"target": f"{n} drop", "value": drops[n], "want": f"<= {MAX_CHEAP_DROP:g}",
             "ok": drops[n] <= MAX_CHEAP_DROP} for n in CHEAP_ROWS if n in drops]
    out += [{"target": f"{n} drop", "value": drops[n], "want": f">= {MIN_CAMERA_DROP:g}",
             "ok": drops[n] >= MIN_CAMERA_DROP} for n in CAMERA_NOISE_ROWS if n in drops]
    return out


def format_targets(targets: list[dict]) -> str:
    """A Markdown table of ``profile_targets``."""
    lines = ["| target | value | wanted | met |", "|---|---|---|---|"]
    lines += [f"| {t['target']} | {t['value']:.2f} | {t['want']} | {'yes' if t['ok'] else '**no**'} |" for t in targets]
    return "\n".join(lines)


def format_profile(profile: dict) -> str:
    """A Markdown table of ``difficulty_profile``: the host's drop and the paper's per corruption."""
    lines = ["| corruption | this host: drop | MVX-Net (paper) | Focals Conv-F (paper) |", "|---|---|---|---|"]
    for r in profile["rows"]:
        lines.append(f"| {r['name']} | {r['drop']:.2f} | {r['MVX-Net']:.2f} | {r['Focals Conv-F']:.2f} |")
    rho = profile["spearman"]
    lines.append(f"| Spearman rho vs the host | | {rho['MVX-Net']:.3f} | {rho['Focals Conv-F']:.3f} |")
    return "\n".join(lines)


def profile_of_run(run: str | os.PathLike, severities: Sequence[int] = (2,), model: str = HOST) -> dict | None:
    """``difficulty_profile`` of ``model`` in a ``bfr grid`` folder from its clean cell and its KITTI-C
    cells (Car 3D AP_R40 moderate), each corruption's AP the mean over ``severities`` (the paper's Table 1
    rows are means over severities 1-5; a corruption missing one of them is left out); the result also
    holds ``"clean"`` and ``"severities"``. None when the clean cell or every Table 1 row is missing."""
    def ap(corruption: str, sev: int) -> float | None:
        path = cell_dir(run, corruption, sev) / f"{model}.json"
        return json.loads(path.read_text())["metrics"][PRIMARY_METRIC] if path.is_file() else None

    clean = ap(CLEAN, 0)
    corrupted = {}
    for name in KITTI_C_TABLE1:
        aps = [ap(name, s) for s in severities] if name != "clean" else [None]
        if all(a is not None for a in aps):
            corrupted[name] = float(np.mean(aps))
    if clean is None or not corrupted:
        return None
    return {**difficulty_profile(clean, corrupted), "clean": clean, "severities": list(severities)}
