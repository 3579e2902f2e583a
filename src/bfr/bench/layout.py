"""The folder a ``bfr grid`` run writes, and how its files are read back.

This module is a leaf: it imports neither torch nor another ``bfr.bench`` module, so whatever reads a
run folder (``bfr report``, ``bfr.bench.paper.profile_of_run``) names its files through it without
loading the grid runner.

Run folder::

    RUN/grid.json                                    models, frames, cells, host and data fingerprints
    RUN/cells/<corruption>_s<severity>/gt.json       ground truth of the cell's frames
    RUN/cells/<corruption>_s<severity>/<model>.json  metrics, per-frame detections (KITTI annos plus
                                                     ``boxes_lidar``), timing, diagnostics, inputs
    RUN/diagnose.json                                ``bfr diagnose --out RUN``, when it was run there
    RUN/profile.json                                 ``bfr profile --json RUN/profile.json``, likewise
    RUN/report/                                      ``bfr report RUN``
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from bfr.data._io import read_json

CLEAN = "clean"
#: The model name of the grid's bare host, and the name of each cell's ground-truth file (``gt.json``).
HOST, GT = "host", "gt"
#: The model name of ``bfr grid --tent``.
TENT = "Tent"
#: Names no other model may have: a cell's files and folders are named by them.
RESERVED_NAMES = (GT, HOST, CLEAN)
#: The run's grid file, the files other commands may leave in a run folder, and the report's folder.
GRID_FILE, DIAGNOSE_FILE, PROFILE_FILE, REPORT_DIR = "grid.json", "diagnose.json", "profile.json", "report"


def cell_dir(run: str | os.PathLike, corruption: str, severity: int) -> Path:
    return Path(run) / "cells" / f"{corruption}_s{severity}"


#: The keys of a cell's result file that its readers need, and those of its ``gt.json``.
RESULT_KEYS = ("frame_ids", "metrics", "detections")
GT_KEYS = ("gt",)


def read_cell_file(path: str | os.PathLike, keys: Sequence[str] = RESULT_KEYS) -> dict[str, Any]:
    """A cell's result file (or, with ``keys=GT_KEYS``, its ``gt.json``); one that is truncated, empty or
    lacks a key is a ``ValueError`` naming the file and what is wrong (a rerun of ``bfr grid`` recomputes it)."""
    record = read_json(path, "cell file")
    missing = [k for k in keys if k not in record] if isinstance(record, dict) else list(keys)
    if missing:
        raise ValueError(f"{path}: not a complete cell file (no {', '.join(repr(k) for k in missing)})")
    return record


def annos_to_json(annos: Mapping[str, np.ndarray]) -> dict[str, list]:
    """A KITTI annos dict as JSON lists (float32 precision is kept: values are stored as floats)."""
    return {k: np.asarray(v).tolist() for k, v in annos.items()}


def annos_from_json(d: Mapping[str, list]) -> dict[str, np.ndarray]:
    """Inverse of :func:`annos_to_json`, with the dtypes the evaluator expects."""
    out = {}
    for k, v in d.items():
        if k == "name":
            out[k] = np.asarray(v, dtype=str) if v else np.zeros(0, dtype="<U10")
        elif k == "occluded":
            out[k] = np.asarray(v, dtype=np.int64)
        else:
            width = {"bbox": 4, "dimensions": 3, "location": 3, "boxes_lidar": 7}.get(k)
            arr = np.asarray(v, dtype=np.float64)
            out[k] = arr.reshape(-1, width) if width else arr
    return out
