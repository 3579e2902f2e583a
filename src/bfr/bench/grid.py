"""The robustness grid runner (``bfr grid``): a host and its repaired variants on identical inputs.

For every cell (corruption, severity) of a suite, plus the clean cell, the frames are corrupted
once (on the fly with fixed seeds through :func:`bfr.corrupt.apply`, or read from a KITTI-C-layout
folder) and every model scores the *same* corrupted frames, so comparisons are paired. Each
(model, cell) result is written atomically to its own file; a rerun skips finished files, and
``--shard i/n`` (or the world size under torchrun) splits the cells over processes and machines.

Run folder::

    RUN/grid.json                                  models, frames, cells of this run
    RUN/cells/<corruption>_s<severity>/gt.json     ground truth of the cell's frames
    RUN/cells/<corruption>_s<severity>/<model>.json  metrics, per-frame detections (KITTI annos plus
                                                   ``boxes_lidar``), timing, diagnostics
"""
from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import torch
from tqdm import tqdm

import bfr
from bfr.corrupt import apply, names, parse_severities
from bfr.data._io import atomic_write_text
from bfr.repair.gates import Routing

log = logging.getLogger(__name__)

CLEAN = "clean"
#: The metric the paper's KITTI-C tables report: Car 3D AP_R40 at moderate difficulty.
PRIMARY_METRIC = "Car_3d/moderate_R40"


@dataclasses.dataclass
class ModelSpec:
    """One scored model: the bare host (``repair=None``) or the host with a saved repair."""

    name: str
    repair: str | None = None


@dataclasses.dataclass
class GridConfig:
    """What a grid run scores (saved to ``RUN/grid.json``; a rerun must match it).

    Attributes:
        host: host checkpoint folder. models: the host and repaired variants. data: KITTI root.
        suite: corruption suite (``bfr.corrupt.names``). severities: severities to run.
        out: run folder. split: ImageSets split. kittic: read corrupted frames from this KITTI-C
        root instead of corrupting on the fly. max_frames: first N frames only (0: all).
        holdout: score only the last N frames of the split, the ones ``bfr repair --holdout N`` left
        out of training for model selection (0: all).
        batch_size: frames per forward. seed: corruption seed. classes: evaluated classes.
        corruptions: only these corruptions of the suite (None: all).
    """

    host: str
    models: list[ModelSpec]
    data: str
    suite: str = "kitti-c"
    severities: tuple[int, ...] = (2,)
    out: str = "runs/grid"
    split: str = "val"
    kittic: str | None = None
    max_frames: int = 0
    holdout: int = 0
    batch_size: int = 8
    seed: int = 0
    classes: tuple[str, ...] = ("Car",)
    corruptions: list[str] | None = None

    def cells(self) -> list[tuple[str, int]]:
        """The clean cell first, then every (corruption, severity) of the suite."""
        suite = names(self.suite)
        chosen = suite if self.corruptions is None else list(self.corruptions)
        unknown = [c for c in chosen if c not in suite]
        if unknown:
            raise ValueError(f"corruption(s) {unknown} are not in suite {self.suite!r}: {', '.join(suite)}")
        return [(CLEAN, 0)] + [(n, s) for n in chosen for s in self.severities]

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["severities"], d["classes"] = list(self.severities), list(self.classes)
        return d


def cell_dir(run: str | os.PathLike, corruption: str, severity: int) -> Path:
    return Path(run) / "cells" / f"{corruption}_s{severity}"


def parse_shard(text: str | None) -> tuple[int, int]:
    """``"i/n"`` -> (i, n); None -> the torchrun rank and world size, or (0, 1)."""
    if text is None:
        return int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise ValueError(f"--shard {text!r}: expected i/n, e.g. 0/4") from None
    if not 0 <= i < n:
        raise ValueError(f"--shard {text!r}: need 0 <= i < n")
    return i, n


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


class Diagnostics:
    """Forward hooks that record the paper's §4.4 diagnostics of a repaired model.

    * BFR-C: per level, the residual-to-feature amplitude ||delta_l||_2 / ||C_l||_2;
    * BFR-L: the mean routing weight of each source (anchor first), and the mean rho
      (normalized entropy, w_0) over sites.
    """

    def __init__(self, repaired: bfr.RepairedHost) -> None:
        self.sums: dict[str, np.ndarray] = {}
        self.counts: dict[str, int] = {}
        self.handles = []
        if repaired.camera_branch is not None:
            self.handles.append(repaired.camera_branch.module.register_forward_hook(self._camera))
        for branch in repaired.lidar_branches:
            self.handles.append(branch.module.router.register_forward_hook(self._router(branch.name)))

    def _add(self, key: str, value: np.ndarray) -> None:
        self.sums[key] = self.sums.get(key, 0) + value
        self.counts[key] = self.counts.get(key, 0) + 1

    def _camera(self, module: Any, args: tuple, out: list[torch.Tensor]) -> None:
        ratios = [float(d.norm() / x.norm().clamp_min(1e-12)) for x, d in zip(args[0], module.deltas)]
        self._add("camera_amplitude", np.asarray(ratios))

    def _router(self, name: str):
        def hook(_m: Any, _args: tuple, routing: Routing) -> None:
            self._add(f"{name}_weights", routing.weights.detach().flatten(1).mean(1).double().numpy())
            self._add(f"{name}_rho", routing.rho.detach().movedim(1, 0).flatten(1).mean(1).double().numpy())
        return hook

    def result(self) -> dict[str, list[float]]:
        for h in self.handles:
            h.remove()
        return {k: (self.sums[k] / self.counts[k]).tolist() for k in self.sums}


def load_models(cfg: GridConfig) -> dict[str, Any]:
    """Name -> model (a fresh host per model, so every repair sits on its own host copy)."""
    from bfr.models.checkpoint import load_host
    from bfr.runs import resolve_repair_dir

    models: dict[str, Any] = {}
    for spec in cfg.models:
        host = load_host(cfg.host).eval()
        models[spec.name] = host if spec.repair is None else bfr.load_repair(host, resolve_repair_dir(spec.repair)).eval()
    return models


def model_specs(repairs: Sequence[str]) -> list[ModelSpec]:
    """``["NAME=DIR" | "DIR", ...]`` -> specs, the bare host first; unnamed repairs are named by variant."""
    from bfr.runs import resolve_repair_dir

    specs = [ModelSpec("host")]
    for text in repairs:
        name, sep, path = text.partition("=")
        if not sep:
            path = name
            meta = json.loads((resolve_repair_dir(path) / "repair.json").read_text())
            name = "BFR-" + meta["variant"].upper()
        if any(s.name == name for s in specs):
            raise ValueError(f"two models are named {name!r}; name them with NAME=DIR")
        specs.append(ModelSpec(name, path))
    return specs


def _frames_of(cfg: GridConfig, corruption: str, severity: int) -> Iterable[Any]:
    from bfr.data.kitti import KittiDataset

    if corruption != CLEAN and cfg.kittic:
        ds = KittiDataset(cfg.kittic, split=cfg.split, corruption=corruption, severity=severity)
    else:
        ds = KittiDataset(cfg.data, split=cfg.split)
    first = max(len(ds) - cfg.holdout, 0) if cfg.holdout else 0
    n = len(ds) - first if not cfg.max_frames else min(cfg.max_frames, len(ds) - first)
    for i in range(first, first + n):
        frame = ds[i]
        if corruption != CLEAN and not cfg.kittic:
            frame = apply(frame, corruption, severity, seed=cfg.seed)
        yield frame


def run_cell(cfg: GridConfig, models: Mapping[str, Any], corruption: str, severity: int,
             progress: bool = True) -> None:
    """Score every model that has no result yet on the cell's (identically corrupted) frames."""
    from bfr.eval.kitti import evaluate
    from bfr.data.kitti import frame_annos

    folder = cell_dir(cfg.out, corruption, severity)
    todo = [m for m in models if not (folder / f"{m}.json").is_file()]
    if not todo:
        return
    diags = {m: Diagnostics(models[m]) for m in todo if isinstance(models[m], bfr.RepairedHost)}
    dts: dict[str, list[dict[str, np.ndarray]]] = {m: [] for m in todo}
    seconds = {m: 0.0 for m in todo}
    gts, ids, batch_frames = [], [], []
    label = f"{corruption} s{severity}" if corruption != CLEAN else CLEAN

    def flush() -> None:
        for m in todo:
            model = models[m]
            t0 = time.perf_counter()
            with torch.no_grad():
                preds = model.predict(model.preprocess(batch_frames))
            seconds[m] += time.perf_counter() - t0
            dts[m] += preds
        batch_frames.clear()

    for frame in tqdm(_frames_of(cfg, corruption, severity), desc=label, leave=False, disable=not progress):
        gts.append(frame_annos(frame))
        ids.append(frame.frame_id)
        batch_frames.append(frame)
        if len(batch_frames) == cfg.batch_size:
            flush()
    if batch_frames:
        flush()
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_text(folder / "gt.json", json.dumps({"frame_ids": ids, "gt": [annos_to_json(g) for g in gts]}))
    for m in todo:
        metrics = evaluate(gts, dts[m], classes=cfg.classes)
        record = {"model": m, "corruption": corruption, "severity": severity, "frame_ids": ids,
                  "metrics": metrics, "seconds": seconds[m],
                  "diagnostics": diags[m].result() if m in diags else {},
                  "detections": [annos_to_json(d) for d in dts[m]]}
        atomic_write_text(folder / f"{m}.json", json.dumps(record))
        log.info("%s %s: %s = %.2f", m, label, PRIMARY_METRIC, metrics.get(PRIMARY_METRIC, float("nan")))


def run_grid(cfg: GridConfig, shard: tuple[int, int] = (0, 1), progress: bool = True) -> Path:
    """Run (or resume) this shard's cells; returns the run folder."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    spec_path = out / "grid.json"
    spec = {"config": cfg.to_dict(), "cells": [list(c) for c in cfg.cells()]}
    if spec_path.is_file():
        old = json.loads(spec_path.read_text())
        if old["config"] != spec["config"]:
            raise ValueError(f"{spec_path}: this run folder holds a grid with another configuration; "
                             "use a new --out (or delete the folder)")
    elif shard[0] == 0:
        atomic_write_text(spec_path, json.dumps(spec, indent=2))
    models = load_models(cfg)
    i, n = shard
    mine = cfg.cells()[i::n]
    log.info("grid %s: %d models (%s), %d of %d cells in shard %d/%d", out, len(models), ", ".join(models),
             len(mine), len(cfg.cells()), i, n)
    for corruption, severity in tqdm(mine, desc="cells", disable=not progress):
        run_cell(cfg, models, corruption, severity, progress)
    return out


# --- CLI ------------------------------------------------------------------------------------------


def register(sub: Any) -> None:
    p = sub.add_parser(
        "grid", help="score a host and its repairs over a corruption grid",
        description="Score the frozen host and every repaired variant on identical corrupted inputs, one "
        "result file per (model, corruption, severity); a rerun resumes. Under torchrun each rank takes "
        "its share of the cells.")
    p.add_argument("--host", required=True, help="host checkpoint folder")
    p.add_argument("--repair", action="append", default=[], metavar="[NAME=]DIR",
                   help="a repair folder or training run (repeatable); NAME defaults to BFR-<variant>")
    p.add_argument("--data", required=True, help="clean KITTI-layout root")
    p.add_argument("--suite", default="kitti-c", help="corruption suite (default kitti-c)")
    p.add_argument("--severities", default="2", help="e.g. 2 or 1-5 (default 2)")
    p.add_argument("--names", default=None, help="only these corruptions of the suite, comma separated")
    p.add_argument("--out", required=True, help="run folder (RUN)")
    p.add_argument("--split", default="val", help="ImageSets split (default val)")
    p.add_argument("--kittic", default=None, help="read corrupted frames from this KITTI-C root")
    p.add_argument("--max-frames", type=int, default=0, help="first N frames only (default: all)")
    p.add_argument("--holdout", type=int, default=0,
                   help="score only the last N frames of --split: the frames `bfr repair --holdout N` left out "
                   "(model selection on the training side; default 0: all)")
    p.add_argument("--batch-size", type=int, default=8, help="frames per forward (default 8)")
    p.add_argument("--seed", type=int, default=0, help="corruption seed (default 0)")
    p.add_argument("--classes", default="Car", help="evaluated classes, comma separated (default Car)")
    p.add_argument("--shard", default=None, metavar="i/n", help="run only cells i, i+n, ... (default: torchrun rank)")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    p.set_defaults(func=run)


def run(args: Any) -> int:
    torch.set_num_threads(args.threads)
    cfg = GridConfig(host=args.host, models=model_specs(args.repair), data=args.data, suite=args.suite,
                     severities=parse_severities(args.severities), out=args.out, split=args.split,
                     kittic=args.kittic, max_frames=args.max_frames, holdout=args.holdout, batch_size=args.batch_size,
                     seed=args.seed, classes=tuple(args.classes.split(",")),
                     corruptions=args.names.split(",") if args.names else None)
    run_grid(cfg, parse_shard(args.shard))
    return 0
