"""The robustness grid runner (``bfr grid``): a host, its repaired variants and the baselines they are
weighed against, on identical inputs.

For every cell (corruption, severity) of a suite, plus the clean cell, the frames are corrupted
once (on the fly with fixed seeds through :func:`bfr.corrupt.apply`, or read from a KITTI-C-layout
folder) and every model scores the *same* corrupted frames, so comparisons are paired.

The data is a KITTI-layout root (Car AP_R40, ``bfr.eval.kitti``) or a nuScenes release in the table
layout (``bfr sim --format nuscenes``; mAP / NDS / per-class AP through the devkit,
``bfr.eval.nuscenes``): :func:`bfr.data.layout.detect` tells them apart from the root's ``bfr_sim.json``
manifest or its layout, and a :class:`KittiFormat` / :class:`NuScenesFormat` reads the frames, writes the ground
truth and detections and scores a cell. Suite ``nuscenes-c`` runs the paper's Table 2 subset of 21
corruptions and ``nuscenes-r`` the six failures of Table 3 at their table settings
(``bfr.bench.paper``). The models
are the host, the host with each saved repair (``--repair``), other host checkpoints such as a
fine-tuned host (``--baseline``), and the host adapted at test time by Tent (``--tent``,
:mod:`bfr.baselines.tent`: the adaptation starts from the host's weights in every cell). Each
(model, cell) result is written atomically to its own file; a rerun skips finished files, and
``--shard i/n`` (or the world size under torchrun) splits the cells over processes and machines.

Each result records the fingerprints of what it was computed from (:func:`cell_inputs`: the host's
weights, the repair's weights and config, the corruption seed, the data files). A rerun recomputes
a result whose repair changed; a run folder whose host, data or settings changed is refused, naming
the keys that differ. A run folder can be extended: a rerun with more models, corruptions or
severities reuses every finished cell and adds the new ones to ``grid.json``.

Run folder::

    RUN/grid.json                                  models, frames, cells, host and data fingerprints
    RUN/cells/<corruption>_s<severity>/gt.json     ground truth of the cell's frames
    RUN/cells/<corruption>_s<severity>/<model>.json  metrics, per-frame detections (KITTI annos plus
                                                   ``boxes_lidar``), timing, diagnostics, inputs

On nuScenes data ``gt.json`` holds per frame the devkit ground-truth box dicts (global frame) and the
LiDAR ego position, a result's ``detections`` the devkit submission box dicts and its ``metrics`` the
devkit's serialized ``DetectionMetrics`` (``mean_ap``, ``nd_score``, ``mean_dist_aps``, ...).
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import hashlib
import json
import logging
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any, Iterable, Mapping, Protocol, Sequence

import numpy as np
import torch
from tqdm import tqdm

import bfr
from bfr.bench.layout import (
    CLEAN, GRID_FILE, GT, GT_KEYS, HOST, RESERVED_NAMES, RESULT_KEYS, TENT, annos_to_json, cell_dir, read_cell_file,
)
from bfr.bench.paper import (
    PAPER_SUITES, PRIMARY_METRIC, format_profile, format_targets, paper_cells, profile_of_run, profile_targets,
)
from bfr.cli_fields import add_config_arguments, bounded, check_fields, config_field, config_from_args, parse_names
from bfr.corrupt import apply, names, parse_severities
from bfr.data._io import (
    atomic_write_text, check_name, check_output_folder, read_json, refuse_symlink, writer_lock,
)
from bfr.data.layout import DataLayout, detect
from bfr.host.prefix import SharedPrefix
from bfr.repair.gates import Routing

log = logging.getLogger(__name__)

#: The classes a KITTI grid evaluates by default.
KITTI_CLASSES = ("Car",)


@dataclasses.dataclass
class ModelSpec:
    """One scored model: the grid's host (all defaults), the host with a saved repair (``repair``),
    another host checkpoint (``host``, a baseline such as a fine-tuned host), the grid's host adapted by
    Tent at this Adam learning rate (``tent_lr``), or a repair on the grid's host with Tent adapting that
    host's normalization layers at test time (``repair`` and ``tent_lr``)."""

    name: str
    repair: str | None = None
    host: str | None = None
    tent_lr: float | None = dataclasses.field(default=None, metadata={"above": 0})

    def __post_init__(self) -> None:
        check_fields(self)
        check_name(self.name, "model name")  # it names the model's result file in every cell
        bare = self.repair is None and self.host is None and self.tent_lr is None
        if self.name.casefold() in RESERVED_NAMES and not (bare and self.name == HOST):
            raise ValueError(f"model name {self.name!r} is reserved ({', '.join(RESERVED_NAMES)} name a grid's "
                             "own files); choose another NAME")
        if self.host is not None and (self.repair is not None or self.tent_lr is not None):
            raise ValueError(f"model {self.name!r}: a baseline host takes no repair and no Tent")


@dataclasses.dataclass
class GridConfig:
    """What a grid run scores (saved to ``RUN/grid.json``; a rerun must match it); each field's ``help``
    is its ``bfr grid`` flag's help. ``models`` (the host, repaired variants and baselines) comes from
    ``--repair`` / ``--baseline`` / ``--tent``."""

    host: str = config_field(help="host checkpoint folder, or a shipped host's name (`bfr models`)")
    models: list[ModelSpec] = config_field(help="the scored models")
    data: str = config_field(help="clean KITTI-layout root or nuScenes release (table layout)")
    suite: str = config_field("kitti-c", help="corruption suite (`bfr corrupt list`; nuscenes-c: the paper's "
                              "Table 2 corruptions, nuscenes-r: its Table 3 failures at their settings)")
    severities: tuple[int, ...] = config_field((2,), help="severities, e.g. 2 or 1-5", parse=parse_severities, min=1)
    out: str = config_field("runs/grid", help="run folder (RUN)")
    split: str = config_field("val", help="ImageSets split, or a split of a nuScenes root's splits.json")
    kittic: str | None = config_field(None, help="read corrupted frames from this KITTI-C root (none: corrupt on "
                                      "the fly with --seed)")
    max_frames: int = config_field(0, help="first N frames only (0: all)", min=0)
    holdout: int = config_field(0, help="score only the last N frames of --split: the frames `bfr repair "
                                "--holdout N` left out (model selection on the training side; 0: all)", min=0)
    batch_size: int = config_field(8, help="frames per forward", min=1)
    seed: int = config_field(0, help="corruption seed", min=0)
    classes: tuple[str, ...] = config_field(KITTI_CLASSES, help="evaluated classes, comma separated (on nuScenes "
                                            "data the default means the detection classes with ground truth in "
                                            "the frames)", parse=parse_names)
    corruptions: list[str] | None = config_field(None, help="only these corruptions of the suite, comma separated "
                                                 "(none: all; on nuscenes-c / nuscenes-r the paper's Table 2 / 3 "
                                                 "corruptions, bfr.bench.paper.PAPER_SUITES)", flag="--names",
                                                 parse=parse_names)
    format: str | None = config_field(
        None, help="dataset format of --data: kitti or nuscenes (none: from its bfr_sim.json manifest or layout)")
    version: str | None = config_field(
        None, help="nuScenes table folder under --data (none: the one folder holding sample.json)")

    def __post_init__(self) -> None:
        check_fields(self)

    def cells(self) -> list[tuple[str, int]]:
        """The clean cell first, then every (corruption, severity) of the suite; the paper's suites
        (``nuscenes-c``, ``nuscenes-r``) default to its tables' corruptions, ``nuscenes-r`` at the
        severity of each failure's table setting (``severities`` does not apply to it)."""
        suite = names(self.suite)
        chosen = list(PAPER_SUITES.get(self.suite, suite)) if self.corruptions is None else list(self.corruptions)
        unknown = [c for c in chosen if c not in suite]
        if unknown:
            raise ValueError(f"corruption(s) {unknown} are not in suite {self.suite!r}: {', '.join(suite)}")
        return [(CLEAN, 0)] + paper_cells(self.suite, chosen, self.severities)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["severities"], d["classes"] = list(self.severities), list(self.classes)
        for key in ("format", "version"):  # a KITTI grid's grid.json keeps the keys it always had
            if d[key] is None:
                del d[key]
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "GridConfig":
        return cls(**{**d, "models": [ModelSpec(**m) for m in d["models"]]})


#: Settings a run folder may grow in: a rerun adds models, corruptions or severities.
EXTENSIBLE = ("models", "corruptions", "severities")
#: Settings that do not change a result (where the folder is named from).
NOT_COMPARED = ("out",)


def merge_configs(old: GridConfig, new: GridConfig, where: str | os.PathLike) -> GridConfig:
    """The run folder's configuration after a run of ``new`` in a folder holding ``old``: the union
    of models (a model's repair folder may change: its cells are then recomputed), corruptions and
    severities. Raises ``ValueError`` naming the keys that differ when anything else changed."""
    a, b = old.to_dict(), new.to_dict()
    diff = [f"{k} {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b))
            if k not in EXTENSIBLE + NOT_COMPARED and a.get(k) != b.get(k)]
    if diff:
        raise ValueError(f"{where}: this run folder holds a grid with another configuration ("
                         f"{'; '.join(diff)}); only {', '.join(EXTENSIBLE)} may be added to a run folder; "
                         "use a new --out")
    models = {m.name: m for m in old.models} | {m.name: m for m in new.models}
    corruptions = None if old.corruptions is None or new.corruptions is None else \
        list(dict.fromkeys(old.corruptions + new.corruptions))
    return dataclasses.replace(new, models=list(models.values()), corruptions=corruptions,
                               severities=tuple(sorted(set(old.severities) | set(new.severities))))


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
    """Name -> model (a fresh host per model, so every repair and Tent sits on its own host copy).
    A baseline host must detect the grid host's classes, in the same heatmap order."""
    from bfr.baselines.tent import Tent
    from bfr.models.base import HostConfig
    from bfr.models.checkpoint import load_host, read_host_meta
    from bfr.runs import resolve_host_dir, resolve_repair_dir

    models: dict[str, Any] = {}
    for spec in cfg.models:
        host = load_host(resolve_host_dir(spec.host) if spec.host else cfg.host).eval()
        model = host if spec.repair is None else bfr.load_repair(host, resolve_repair_dir(spec.repair)).eval()
        models[spec.name] = model if spec.tent_lr is None else Tent(model, spec.tent_lr)
    reference = read_host_meta(cfg.host)["config"].get("classes", HostConfig.classes)
    for spec in cfg.models:
        if spec.host and tuple(models[spec.name].config.classes) != tuple(reference):
            raise ValueError(f"--baseline {spec.name}={spec.host}: it detects "
                             f"{list(models[spec.name].config.classes)}, the host {cfg.host} detects "
                             f"{list(reference)}; a baseline needs the same classes")
    return models


def parameter_counts(spec: ModelSpec, model: Any) -> dict[str, int]:
    """``{"trained", "total"}`` parameters of a scored model: 0 of the grid's host (frozen), the
    repair's, every parameter of a baseline host (it was trained as a whole), the normalization
    layers' affine parameters of Tent (adapted at test time)."""
    if hasattr(model, "parameter_counts"):  # a repaired host, Tent
        trained, total = model.parameter_counts()
        return {"trained": trained, "total": total}
    total = sum(p.numel() for p in model.parameters())
    return {"trained": total if spec.host else 0, "total": total}


def repair_fingerprint(repair: str | os.PathLike) -> str:
    """SHA-256 of a saved repair's weights checksum and config (what its predictions depend on)."""
    from bfr.runs import resolve_repair_dir

    meta = json.loads((resolve_repair_dir(repair) / "repair.json").read_text())
    key = json.dumps({"weights": meta["weights"]["sha256"], "config": meta["config"]}, sort_keys=True)
    return hashlib.sha256(key.encode()).hexdigest()


def data_fingerprint(ds: Any) -> str:
    """SHA-256 over a dataset's frame ids and the size and modification time of each of their files
    (a quick check as rsync's: the files are not read again on every rerun): a KITTI dataset's split
    file and frame files, a ``NuScenesDataset``'s tables, split file and the sample data of its samples."""
    if hasattr(ds, "nusc"):
        return NuScenesFormat.fingerprint(ds)
    h = hashlib.sha256(str(ds.imageset.resolve()).encode())
    for fid in ds.frame_ids:
        for part, path in sorted(ds.paths(fid).items()):
            st = path.stat()
            h.update(f"|{fid}|{part}|{path.resolve()}|{st.st_size}|{st.st_mtime_ns}".encode())
    return h.hexdigest()


def cell_inputs(cfg: GridConfig, models: Mapping[str, Any], host_fp: str, data_fp: str) -> dict[str, dict]:
    """Model name -> the fingerprints its results are computed from (stored in each result file):
    a baseline's own host fingerprint, Tent's learning rate besides the host's."""
    from bfr.host.freeze import fingerprint

    inputs = {}
    for s in cfg.models:
        if s.name not in models:
            continue
        inputs[s.name] = {"host": fingerprint(models[s.name]) if s.host else host_fp,
                          "repair": repair_fingerprint(s.repair) if s.repair else None,
                          "seed": cfg.seed, "data": data_fp}
        if s.tent_lr is not None:
            inputs[s.name]["tent_lr"] = s.tent_lr
    return inputs


def model_specs(repairs: Sequence[str], baselines: Sequence[str] = (), tent_lr: float | None = None,
                tent_with: Sequence[str] = ()) -> list[ModelSpec]:
    """The bare host first, then ``repairs`` (``"NAME=DIR" | "DIR"``: unnamed repairs are named by
    variant), ``baselines`` (``"NAME=HOST_DIR"``), Tent when ``tent_lr`` is given, and each repair named in
    ``tent_with`` adapted by Tent as well (model ``NAME+Tent``, at ``tent_lr``)."""
    from bfr.runs import resolve_repair_dir

    specs = [ModelSpec(HOST)]

    def add(spec: ModelSpec) -> None:
        if any(s.name == spec.name for s in specs):
            raise ValueError(f"two models are named {spec.name!r}; name them with NAME=DIR")
        specs.append(spec)

    for text in repairs:
        name, sep, path = text.partition("=")
        if not sep:
            path = name
            meta = read_json(resolve_repair_dir(path) / "repair.json", "repair config")
            if not isinstance(meta, dict) or not isinstance(meta.get("variant"), str):
                raise ValueError(f"{resolve_repair_dir(path) / 'repair.json'}: no key 'variant'; name the repair "
                                 "with NAME=DIR")
            name = "BFR-" + meta["variant"].upper()
        add(ModelSpec(name, repair=path))
    for text in baselines:
        name, sep, path = text.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"--baseline {text!r}: expected NAME=HOST_DIR")
        add(ModelSpec(name, host=path))
    if tent_lr is not None:
        add(ModelSpec(TENT, tent_lr=tent_lr))
    repaired = {s.name: s.repair for s in specs if s.repair is not None}
    for name in tent_with:
        if name not in repaired:
            raise ValueError(f"--tent-with {name!r}: no repair of that name (the repairs: "
                             f"{', '.join(repaired) or 'none'})")
        if tent_lr is None:
            raise ValueError(f"--tent-with {name!r}: give --tent as well (Tent's learning rate is shared)")
        add(ModelSpec(f"{name}+{TENT}", repair=repaired[name], tent_lr=tent_lr))
    return specs


class FrameSettings(Protocol):
    """The frame fields of a config that reads cells the grid's way (:class:`GridConfig`, ``bfr diagnose``'s
    ``DiagnoseConfig``): the clean root and its nuScenes release, the split and which of its frames, and
    where the corrupted frames come from. A ``format`` attribute, where the config has one, is used too."""

    data: str
    version: str | None
    split: str
    kittic: str | None
    max_frames: int
    holdout: int
    seed: int


def dataset_of(cfg: FrameSettings, corruption: str, severity: int) -> Any:
    """The dataset a cell reads: the clean one, or the KITTI-C copy of the corruption.

    ``cfg``: a :class:`GridConfig`, or any config with its frame fields ``data``, ``split``, ``kittic``,
    ``max_frames``, ``holdout`` and ``seed`` (``bfr diagnose`` reads frames the same way)."""
    return format_of(cfg).dataset(cfg, corruption, severity)


class KittiFormat:
    """KITTI layout: ``KittiDataset`` frames (or a KITTI-C copy), KITTI annos, ``bfr.eval.kitti.evaluate``
    (the grid's ``classes``, default Car; the log shows ``PRIMARY_METRIC``)."""

    name = "kitti"
    primary_metric = PRIMARY_METRIC

    @staticmethod
    def dataset(cfg: FrameSettings, corruption: str, severity: int) -> Any:
        from bfr.corrupt.cli import check_copy
        from bfr.data.kitti import KittiDataset

        if corruption != CLEAN and cfg.kittic:
            check_copy(cfg.kittic, cfg.data, cfg.split)  # made from the frames the clean cell reads
            return KittiDataset(cfg.kittic, split=cfg.split, corruption=corruption, severity=severity)
        return KittiDataset(cfg.data, split=cfg.split)

    @staticmethod
    def ground_truth(frame: Any) -> dict[str, np.ndarray]:
        from bfr.data.kitti import frame_annos

        return frame_annos(frame)

    @staticmethod
    def detections(frame: Any, prediction: Mapping[str, np.ndarray]) -> Mapping[str, np.ndarray]:
        return prediction

    to_json = staticmethod(annos_to_json)

    @staticmethod
    def evaluate(cfg: GridConfig, gts: Sequence[Any], dts: Sequence[Any], ids: Sequence[str]) -> dict[str, Any]:
        from bfr.eval.kitti import evaluate

        return evaluate(gts, dts, classes=cfg.classes)


class NuScenesFormat:
    """nuScenes table layout: ``NuScenesDataset`` frames of ``cfg.split`` (``splits.json``), corrupted on
    the fly; per frame the devkit ground-truth boxes (``frame_gt_boxes``) with the LiDAR ego position,
    a host's detections (the nuScenes host contract: ``boxes``, ``scores``, ``names``, ``velocity``) as
    submission boxes (``detection_boxes``); devkit mAP / NDS (``evaluate_nuscenes``) over ``cfg.classes``
    (empty: the detection classes with ground truth in the frames)."""

    name = "nuscenes"
    primary_metric = "mean_ap"

    @staticmethod
    def dataset(cfg: FrameSettings, corruption: str, severity: int) -> Any:
        if getattr(cfg, "kittic", None):
            raise ValueError(f"--kittic {cfg.kittic}: a KITTI-C copy cannot hold nuScenes frames; nuScenes "
                             "cells are corrupted on the fly")
        version = layout_of(cfg).version
        tables = Path(cfg.data).resolve() / version
        return _nuscenes_dataset(str(tables.parent), version, cfg.split, (tables / "sample.json").stat().st_mtime_ns)

    @staticmethod
    def fingerprint(ds: Any) -> str:
        nusc = ds.nusc
        root, version = Path(nusc.dataroot), nusc.version
        h = hashlib.sha256(f"{root.resolve()}|{version}".encode())
        from bfr.data.nuscenes import SPLITS_FILE, sample_data_path

        paths = sorted((root / version).glob("*.json")) + [root / SPLITS_FILE]
        for token in ds.frame_ids:
            sample = nusc.get("sample", token)
            paths += [sample_data_path(nusc, sd) for _, sd in sorted(sample["data"].items())]
        for path in paths:
            st = path.stat()
            h.update(f"|{path.resolve()}|{st.st_size}|{st.st_mtime_ns}".encode())
        return h.hexdigest()

    @staticmethod
    def ground_truth(frame: Any) -> dict[str, Any]:
        from bfr.eval.nuscenes import frame_gt_boxes

        return {"boxes": frame_gt_boxes(frame), "ego": frame.calib.ego2global[:3, 3].tolist()}

    @staticmethod
    def detections(frame: Any, prediction: Mapping[str, Any]) -> list[dict]:
        from bfr.eval.nuscenes import detection_boxes

        return detection_boxes(frame, prediction)

    @staticmethod
    def to_json(record: Any) -> Any:
        return record

    @staticmethod
    def evaluate(cfg: GridConfig, gts: Sequence[dict], dts: Sequence[list], ids: Sequence[str]) -> dict[str, Any]:
        return nuscenes_metrics(ids, gts, dts, cfg.classes)


def nuscenes_metrics(ids: Sequence[str], gts: Sequence[dict], dts: Sequence[list], classes: Sequence[str] = (),
                     evaluator: bool = False) -> Any:
    """Devkit metrics of one cell from its stored records (``NuScenesFormat``): ``evaluate_nuscenes``'s
    serialized metrics, or with ``evaluator`` a ``NuScenesEvaluator`` (re-weightable, a bootstrap's).
    ``classes``: empty for those with ground truth in ``gts``."""
    from bfr.data.nuscenes import DETECTION_CLASSES
    from bfr.eval.nuscenes import NuScenesEvaluator, evaluate_nuscenes

    if not classes:
        present = {b["detection_name"] for g in gts for b in g["boxes"]}
        classes = [name for name in DETECTION_CLASSES if name in present]
        if not classes:
            raise ValueError("no ground-truth box of a detection class in these frames; give --classes")
    gt = {i: g["boxes"] for i, g in zip(ids, gts)}
    pred = dict(zip(ids, dts))
    ego = {i: g["ego"] for i, g in zip(ids, gts)}
    return (NuScenesEvaluator if evaluator else evaluate_nuscenes)(gt, pred, ego_positions=ego, classes=classes)


@functools.lru_cache(maxsize=4)
def _nuscenes_dataset(root: str, version: str, split: str, stamp: int) -> Any:
    """One ``NuScenesDataset`` per (root, version, split) and process: the devkit reads the tables once
    (``stamp``: the modification time of the sample table, so that rewritten tables are read again)."""
    from bfr.data.nuscenes import NuScenesDataset

    return NuScenesDataset(root, version, split=split)


#: Dataset formats a grid reads, by ``GridConfig.format``.
FORMATS = {"kitti": KittiFormat, "nuscenes": NuScenesFormat}


def layout_of(cfg: FrameSettings) -> DataLayout:
    """The format and nuScenes release of a config's data (:func:`bfr.data.layout.detect`, from its
    ``format`` and ``version`` when set)."""
    return detect(cfg.data, getattr(cfg, "format", None), cfg.version, version_flag="--version")


def format_of(cfg: FrameSettings) -> type:
    """The :data:`FORMATS` entry of a config's data (:func:`layout_of`)."""
    return FORMATS[layout_of(cfg).format]


def resolve_format(cfg: GridConfig) -> GridConfig:
    """``cfg`` with its data format settled: a KITTI grid as it always was (format and version None, so
    its ``grid.json`` keeps its keys), a nuScenes grid with ``format``, ``version`` and ``classes`` (the
    KITTI default Car becomes empty: the classes with ground truth) recorded."""
    layout = layout_of(cfg)
    if layout.format == KittiFormat.name:
        return dataclasses.replace(cfg, format=None)
    classes = () if tuple(cfg.classes) == KITTI_CLASSES else tuple(cfg.classes)
    return dataclasses.replace(cfg, format=layout.format, version=layout.version, classes=classes)


def frame_range(cfg: FrameSettings, n_frames: int) -> range:
    """Which of a split's ``n_frames`` frames a cell scores: the ``holdout`` last, then the first
    ``max_frames`` of those."""
    first = max(n_frames - cfg.holdout, 0) if cfg.holdout else 0
    n = n_frames - first if not cfg.max_frames else min(cfg.max_frames, n_frames - first)
    return range(first, first + n)


def frames_of(cfg: FrameSettings, corruption: str, severity: int, ds: Any = None) -> Iterable[Any]:
    """The frames of a cell (``ds``: its :func:`dataset_of`, opened here when None), corrupted on the fly
    with ``cfg.seed`` unless read from a KITTI-C copy."""
    ds = dataset_of(cfg, corruption, severity) if ds is None else ds
    for i in frame_range(cfg, len(ds)):
        frame = ds[i]
        if corruption != CLEAN and not cfg.kittic:
            frame = apply(frame, corruption, severity, seed=cfg.seed)
        yield frame


def _stale(path: Path, inputs: Mapping[str, Any] | None, keys: Sequence[str] = RESULT_KEYS) -> bool:
    """The cell file is missing, unreadable (truncated, incomplete: a warning names it), or was computed
    from other inputs than ``inputs`` (None: any inputs)."""
    if not path.is_file():
        return True
    try:
        record = read_cell_file(path, keys)
    except ValueError as exc:
        log.warning("%s; recomputing it", exc)
        return True
    if inputs is None:
        return False
    recorded = record.get("inputs")
    if recorded is None:  # written before results carried fingerprints: reused as it is
        log.warning("%s: no input fingerprints (an older bfr wrote it); reusing it", path)
        return False
    changed = sorted(k for k in set(recorded) | set(inputs) if recorded.get(k) != inputs.get(k))
    if changed:
        log.warning("%s: recomputing, its %s changed", path, ", ".join(changed))
    return bool(changed)


def run_cell(cfg: GridConfig, models: Mapping[str, Any], corruption: str, severity: int,
             progress: bool = True, inputs: Mapping[str, dict] | None = None) -> None:
    """Score every model that has no up-to-date result yet on the cell's (identically corrupted)
    frames, Tent from the host's weights. ``inputs``: model -> fingerprints (:func:`cell_inputs`),
    stored with each result and compared with a stored result's; ``None`` recomputes only missing
    results."""
    from bfr.baselines.tent import Tent

    fmt = format_of(cfg)
    folder = refuse_symlink(cell_dir(cfg.out, corruption, severity), cfg.out)
    if inputs is not None and corruption != CLEAN and cfg.kittic:  # the cell reads its own KITTI-C files
        data_fp = data_fingerprint(dataset_of(cfg, corruption, severity))
        inputs = {m: {**v, "data": data_fp} for m, v in inputs.items()}
    todo = [m for m in models if _stale(folder / f"{m}.json", None if inputs is None else inputs[m])]
    if not todo and not _stale(folder / f"{GT}.json", None, GT_KEYS):
        return
    for m in todo:
        if isinstance(models[m], Tent):
            models[m].reset()  # every cell adapts from the host's weights
    diags = {m: Diagnostics(models[m]) for m in todo if isinstance(models[m], bfr.RepairedHost)}
    dts: dict[str, list[Any]] = {m: [] for m in todo}
    seconds = {m: 0.0 for m in todo}
    gts, ids, batch_frames = [], [], []
    label = f"{corruption} s{severity}" if corruption != CLEAN else CLEAN

    shared = SharedPrefix({m: models[m] for m in todo})  # the host's prefix once per batch for all its copies

    def flush() -> None:
        with torch.no_grad():
            preds = shared.call("predict", lambda model: model.preprocess(batch_frames), seconds)
        for m in todo:
            dts[m] += [fmt.detections(f, p) for f, p in zip(batch_frames, preds[m])]
        batch_frames.clear()

    # the inner bar only on a terminal: nested bars write cursor-up escapes into redirected logs
    inner = progress and sys.stderr.isatty()
    for frame in tqdm(frames_of(cfg, corruption, severity), desc=label, leave=False, disable=not inner):
        gts.append(fmt.ground_truth(frame))
        ids.append(frame.frame_id)
        batch_frames.append(frame)
        if len(batch_frames) == cfg.batch_size:
            flush()
    if batch_frames:
        flush()
    folder.mkdir(parents=True, exist_ok=True)
    gt_text = json.dumps({"frame_ids": ids, "gt": [fmt.to_json(g) for g in gts]})
    if not (folder / f"{GT}.json").is_file() or (folder / f"{GT}.json").read_text() != gt_text:
        atomic_write_text(folder / f"{GT}.json", gt_text)
    scores = []
    specs = {s.name: s for s in cfg.models}
    for m in todo:
        metrics = fmt.evaluate(cfg, gts, dts[m], ids)
        record = {"model": m, "corruption": corruption, "severity": severity, "frame_ids": ids,
                  "metrics": metrics, "seconds": seconds[m], "parameters": parameter_counts(specs[m], models[m]),
                  "diagnostics": diags[m].result() if m in diags else {},
                  "inputs": inputs[m] if inputs is not None else None,
                  "detections": [fmt.to_json(d) for d in dts[m]]}
        atomic_write_text(folder / f"{m}.json", json.dumps(record))
        scores.append(f"{m} {metrics.get(fmt.primary_metric, float('nan')):.2f}")
    log.info("%s (%d frames), %s: %s", label, len(ids), fmt.primary_metric, ", ".join(scores))


def _grid_spec(cfg: GridConfig, fingerprints: Mapping[str, str]) -> dict[str, Any]:
    return {"config": cfg.to_dict(), "cells": [list(c) for c in cfg.cells()], "fingerprints": dict(fingerprints)}


def claim_run_folder(cfg: GridConfig, fingerprints: Mapping[str, str]) -> None:
    """Create ``RUN/grid.json``, or check the run folder's against ``cfg`` and the host and data
    ``fingerprints`` and extend it (:func:`merge_configs`). Every shard does this, so shards started
    with other settings are refused instead of mixing their cells into one run. The caller holds the
    ``grid.json`` part of the run folder's lock, so shards do this one at a time."""
    spec_path = Path(cfg.out) / "grid.json"
    if not spec_path.is_file():
        atomic_write_text(spec_path, json.dumps(_grid_spec(cfg, fingerprints), indent=2))
    old = read_json(spec_path, "grid run file")
    try:
        merged = merge_configs(GridConfig.from_dict(old["config"]), cfg, spec_path)
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{spec_path}: not a grid run file ({type(exc).__name__}: {exc})") from None
    recorded = old.get("fingerprints", {})
    changed = [f"{k} fingerprint {recorded[k][:12]} -> {v[:12]}" for k, v in fingerprints.items()
               if k in recorded and recorded[k] != v]
    if changed:
        raise ValueError(f"{spec_path}: this run folder holds a grid with another configuration ("
                         f"{'; '.join(changed)}: the {', '.join(c.split()[0] for c in changed)} changed since "
                         "its cells were computed); use a new --out")
    spec = _grid_spec(merged, {**recorded, **fingerprints})
    if spec != old:
        atomic_write_text(spec_path, json.dumps(spec, indent=2))


def run_grid(cfg: GridConfig, shard: tuple[int, int] = (0, 1), progress: bool = True,
             models: Mapping[str, Any] | None = None) -> Path:
    """Run (or resume, or extend) this shard's cells; returns the run folder. Ctrl-C ends it with a
    ``KeyboardInterrupt`` saying how many of its cells are done. ``models``: name -> model in the order
    of ``cfg.models``, the host first (default: :func:`load_models`), for hosts built in code. The
    shard holds its lock of the run folder throughout (the same shard twice at once is refused)."""
    from bfr.host.freeze import fingerprint

    cfg = resolve_format(cfg)
    cells = cfg.cells()
    models = load_models(cfg) if models is None else dict(models)
    if list(models) != [s.name for s in cfg.models]:
        raise ValueError(f"models {list(models)} do not match the grid's models {[s.name for s in cfg.models]}")
    host = next(iter(models.values()))
    host = host.host if isinstance(host, bfr.RepairedHost) else host
    check_classes(cfg, host)
    fingerprints = {"host": fingerprint(host), "data": data_fingerprint(dataset_of(cfg, CLEAN, 0))}
    i, n = shard
    out = check_output_folder(cfg.out, ["grid.json"], "bfr grid")
    with writer_lock(out, part=f"shard-{i}-of-{n}"):
        with writer_lock(out, part="grid.json", wait=True):  # shards extending it one at a time
            claim_run_folder(cfg, fingerprints)
        inputs = cell_inputs(cfg, models, fingerprints["host"], fingerprints["data"])
        mine = cells[i::n]
        log.info("grid %s: %d models (%s), %d of %d cells in shard %d/%d", cfg.out, len(models), ", ".join(models),
                 len(mine), len(cells), i, n)
        done = 0
        try:
            for corruption, severity in tqdm(mine, desc="cells", disable=not progress):
                run_cell(cfg, models, corruption, severity, progress, inputs=inputs)
                done += 1
        except KeyboardInterrupt:
            raise KeyboardInterrupt(f"{done}/{len(mine)} cells done in {cfg.out}; rerun to resume") from None
    return Path(cfg.out)


def check_classes(cfg: GridConfig, host: Any) -> None:
    """Refuse ``--classes`` the host does not detect (``host.config.classes``, where it has one) before
    any cell is scored."""
    detected = getattr(getattr(host, "config", None), "classes", None)
    if detected is not None and cfg.classes and not set(cfg.classes) <= set(detected):
        raise ValueError(f"--classes {','.join(cfg.classes)}: the host {cfg.host} detects "
                         f"{', '.join(detected)}; a grid scores only classes its host detects")


def _grid_shard(cfg: GridConfig, shard: tuple[int, int], threads: int) -> None:
    """One worker process: its shard of the grid's cells, ``threads`` torch threads, no progress bar."""
    torch.set_num_threads(threads)
    run_grid(cfg, shard, progress=False)


def run_grid_workers(cfg: GridConfig, workers: int, threads: int) -> None:
    """``run_grid`` over ``workers`` processes (shards i/n of the cells; spawned, so no worker inherits
    the parent's thread pools), with one progress bar over the finished cells."""
    if workers <= 1:
        run_grid(cfg)
        return
    cells = cfg.cells()
    models = [m.name for m in cfg.models]

    def finished() -> int:
        return sum(all((cell_dir(cfg.out, c, s) / f"{m}.json").is_file() for m in models) for c, s in cells)

    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool, \
            tqdm(total=len(cells), desc="cells") as bar:
        jobs = [pool.submit(_grid_shard, cfg, (i, workers), threads) for i in range(workers)]
        while not all(job.done() for job in jobs):
            time.sleep(1.0)
            if (n := finished()) != bar.n:  # redraw only on progress: a redirected log gets one line per cell
                bar.update(n - bar.n)
        for job in jobs:
            job.result()  # a worker's exception ends the run here
        bar.update(finished() - bar.n)


# --- CLI ------------------------------------------------------------------------------------------


def register(sub: Any) -> None:
    p = sub.add_parser(
        "grid", help="score a host and its repairs over a corruption grid",
        description="Score the frozen host and every repaired variant on identical corrupted inputs, one "
        "result file per (model, corruption, severity); a rerun resumes. Under torchrun each rank takes "
        "its share of the cells.")
    add_config_arguments(p, GridConfig, skip=("models",))
    p.add_argument("--repair", action="append", default=[], metavar="[NAME=]DIR",
                   help="a repair folder or training run, or a shipped repair's name (`bfr models`) (repeatable; "
                   "NAME defaults to BFR-<variant>; default: none)")
    p.add_argument("--baseline", action="append", default=[], metavar="NAME=HOST_DIR",
                   help="another host checkpoint folder or training run (or a shipped host's name, `bfr models`) "
                   "scored as model NAME, e.g. a `bfr finetune` run (repeatable); it must detect the host's classes "
                   "(default: none)")
    p.add_argument("--tent", action="store_true",
                   help=f"also score the host adapted by Tent (model {TENT!r}: one Adam step per batch on the "
                   "normalization layers' affine parameters against the heatmap entropy, reset in every cell; "
                   "default: off)")
    p.add_argument("--tent-lr", type=bounded(float, above=0), default=None, metavar="LR",
                   help="Tent's Adam learning rate (default: 1e-3, the Tent paper's CIFAR setting)")
    p.add_argument("--tent-with", type=parse_names, default=[], metavar="NAMES",
                   help="comma-separated names of --repair models to score adapted by Tent as well (model "
                   f"NAME+{TENT}: the repair as trained, Tent adapting its host's normalization layers at test "
                   "time, reset in every cell; needs --tent; default: none)")
    p.add_argument("--shard", default=None, metavar="i/n", help="run only cells i, i+n, ... (default: torchrun rank)")
    p.add_argument("--threads", type=bounded(int, min=1), default=2, help="torch CPU threads (default: 2)")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True,
                   help="show the progress bars (default: on)")
    p.set_defaults(func=run)


def run(args: Any) -> int:
    torch.set_num_threads(args.threads)
    from bfr.baselines.tent import TENT_LR

    if args.tent_lr is not None and not args.tent:
        raise ValueError("--tent-lr: give --tent as well")
    tent_lr = (TENT_LR if args.tent_lr is None else args.tent_lr) if args.tent else None
    cfg = config_from_args(GridConfig, args, models=model_specs(args.repair, args.baseline, tent_lr, args.tent_with))
    run_grid(cfg, parse_shard(args.shard), progress=args.progress)
    if cfg.suite == "kitti-c" and 2 in cfg.severities and "Car" in cfg.classes:  # the profile is in Car AP
        print_profile(cfg.out)
    return 0


def _host_cells_done(run: str | os.PathLike, severities: Sequence[int]) -> bool:
    """Whether every clean and ``severities`` cell the run's ``grid.json`` lists has the host's result (True
    for a folder without ``grid.json``: nothing says what it should hold)."""
    spec = Path(run) / GRID_FILE
    if not spec.is_file():
        return True
    cells = GridConfig.from_dict(read_json(spec, "grid run file")["config"]).cells()
    return all((cell_dir(run, c, s) / f"{HOST}.json").is_file() for c, s in cells if c == CLEAN or s in severities)


def print_profile(run: str | os.PathLike) -> None:
    """Print the host's drop per corruption beside the paper's hosts (``bench.paper``) at severity 2 and,
    once every severity 1-5 is there, as the mean over them with the targets a realistic host meets; write
    them to ``RUN/difficulty_profile.{md,json}`` (``_s1-5`` for the mean). Silent while a cell of the run's
    ``grid.json`` at those severities has no host result yet (other shards still at work)."""
    for severities, suffix in (((2,), ""), ((1, 2, 3, 4, 5), "_s1-5")):
        profile = profile_of_run(run, severities) if _host_cells_done(run, severities) else None
        if profile is None:
            continue
        targets = profile_targets(profile, profile["clean"])
        table = format_profile(profile) + "\n\n" + format_targets(targets)
        label = "at severity 2" if suffix == "" else "as the mean over severities 1-5"
        print(f"host drop per corruption {label} (Car 3D AP_R40 moderate), {len(profile['rows'])} rows:\n{table}")
        atomic_write_text(Path(run) / f"difficulty_profile{suffix}.md", table + "\n")
        atomic_write_text(Path(run) / f"difficulty_profile{suffix}.json",
                          json.dumps({**profile, "targets": targets}, indent=2) + "\n")
