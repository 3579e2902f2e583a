"""The paper's reported numbers the embedded benchmark is compared with, and the comparison.

``KITTI_C_TABLE1``: Car 3D AP_R40 (moderate) of the paper's two reproduced frozen hosts on KITTI-C
("Repair Before You Fuse: Frozen-Host Adaptation for Corrupted-but-Present Sensors", Table 1,
columns "MVX-Net (repro.)" and "Focals Conv-F (repro.)"), keyed by this project's corruption names;
``"clean"`` is the None row. ``difficulty_profile`` puts a host's per-corruption drop (clean AP
minus corrupted AP) beside theirs with Spearman's rank correlation: whether the corruptions that
hurt real hosts most also hurt ours most.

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
from scipy.stats import spearmanr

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
    for ``nuscenes-r``, Table 1's (``bfr.bench.report.GROUPS``) otherwise."""
    if suite == "nuscenes-c":
        return NUSCENES_C_TABLE2
    if suite == "nuscenes-r":
        return {"Failures": tuple(NUSCENES_R_TABLE3)}
    from bfr.bench.report import GROUPS

    return GROUPS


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
    rho = {h: (float(spearmanr([drops[n] for n in names], [paper[h][n] for n in names]).statistic)
               if len(names) >= 3 else float("nan")) for h in PAPER_HOSTS}
    return {"rows": rows, "spearman": rho}


def format_profile(profile: dict) -> str:
    """A Markdown table of ``difficulty_profile``: the host's drop and the paper's per corruption."""
    lines = ["| corruption | this host: drop | MVX-Net (paper) | Focals Conv-F (paper) |", "|---|---|---|---|"]
    for r in profile["rows"]:
        lines.append(f"| {r['name']} | {r['drop']:.2f} | {r['MVX-Net']:.2f} | {r['Focals Conv-F']:.2f} |")
    rho = profile["spearman"]
    lines.append(f"| Spearman rho vs the host | | {rho['MVX-Net']:.3f} | {rho['Focals Conv-F']:.3f} |")
    return "\n".join(lines)


def profile_of_run(run: str | os.PathLike, severity: int = 2, model: str = "host") -> dict | None:
    """``difficulty_profile`` of ``model`` in a ``bfr grid`` folder from its clean cell and its
    KITTI-C cells at ``severity`` (Car 3D AP_R40 moderate); None when the clean cell or every
    Table 1 corruption cell is missing."""
    from bfr.bench.grid import CLEAN, PRIMARY_METRIC, cell_dir

    def ap(corruption: str, sev: int) -> float | None:
        path = cell_dir(run, corruption, sev) / f"{model}.json"
        return json.loads(path.read_text())["metrics"][PRIMARY_METRIC] if path.is_file() else None

    clean = ap(CLEAN, 0)
    corrupted = {n: v for n in KITTI_C_TABLE1 if n != "clean" and (v := ap(n, severity)) is not None}
    if clean is None or not corrupted:
        return None
    return difficulty_profile(clean, corrupted)
