"""Repair diagnostics (``bfr diagnose``): what a trained repair does to the host's boundary tensors.

Every repair and the bare host run the same frames clean and corrupted (read as ``bfr grid`` reads
them: from a KITTI-C root with ``--kittic``, else corrupted on the fly with ``--seed``; a KITTI-layout
root or a nuScenes release, whose ``nuscenes-c`` / ``nuscenes-r`` suites default to the paper's table
corruptions and ``nuscenes-r`` runs each failure at its table setting, as the grid does). Forward hooks
read, at every boundary (each camera level of BFR-C, each LiDAR boundary of BFR-L), the host's tensor
C and the repaired tensor C' that the host's suffix reads; delta = C' - C. Per frame:

* ``ratio_clean`` / ``ratio``: ||delta|| / ||C|| on the clean and on the corrupted frame;
* ``cos_offset``: cos(delta_clean, delta_corrupted); near 1 the residual does not depend on the
  input (an offset);
* ``cos_restore``: cos(delta_corrupted, C_clean - C_corrupted); above 0 the repair points back toward
  the clean features;
* ``mean_share_clean`` / ``mean_share``: the share of ||delta||^2 held by its per-channel mean over
  positions (each image's H x W of a dense map, the sites of a sparse boundary); 1 for a constant offset;
* ``shift``: ||C_clean - C_corrupted|| / ||C_clean||, how far the corruption moves the host's features.

Cosines and norms flatten a frame's whole tensor at the boundary (all camera views of a level). A sparse
boundary's sites (pillars) differ between the clean and the corrupted cloud: the paired quantities
(``cos_offset``, ``cos_restore``, ``shift``) use the sites present in both, matched by their index rows,
and ``shared`` is their share of the sites of either (intersection over union; 1 for a dense map). The frame
means leave out frames where a quantity is undefined (a cosine of a zero delta); with none left it is ``None``.

Per repair also: ``gamma`` (mean and max |gamma| per level / boundary, from the weights), and per BFR-L
boundary the routing (:class:`~bfr.repair.gates.Routing`, read by a hook on the router): the mean weight
of each source (anchor, then the candidates) and rho = [normalized entropy, w_0], each averaged over a
frame's sites, per corruption; rho's AUROC for corrupted against clean frames (the corrupted frames are
the positives, a higher rho scores "corrupted"; 0.5 is chance, below 0.5 the signal is inverted) per
corruption and per family (the suite's table groups, :func:`bfr.bench.paper.suite_groups`, over the
family's corruptions that change the LiDAR input).

Writes ``OUT/diagnose.json`` (every number, the command, host and repair paths, the frames) and
``OUT/diagnose.md`` (the tables :func:`render_markdown` makes); ``bfr report`` shows a run folder's.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import shlex
import sys
import time
from typing import Any, Iterator, Sequence

import numpy as np
import torch
from tqdm import tqdm

import bfr
from bfr.bench.grid import CLEAN, HOST, dataset_of, frame_range, frames_of, model_specs
from bfr.bench.paper import PAPER_SUITES, paper_cells, suite_groups
from bfr.cli_fields import add_config_arguments, check_fields, command_line, config_field, config_from_args, parse_names
from bfr.corrupt import info, names
from bfr.data._io import atomic_write_text, check_output_folder
from bfr.host.prefix import SharedPrefix
from bfr.host.selectors import Selector
from bfr.repair.gates import Routing
from bfr.sparse import is_sparse

log = logging.getLogger(__name__)

#: What ``bfr diagnose`` writes into ``--out`` (a grid run folder may hold them too).
RESULT_FILE, TABLE_FILE = "diagnose.json", "diagnose.md"
#: The rho components, in ``Routing.rho`` order.
RHO_COMPONENTS = ("entropy", "w0")
#: Per-frame statistics of a (boundary, corruption) pair, in table order.
PAIRED_STATS = ("ratio", "cos_offset", "cos_restore", "mean_share", "shift", "shared")
#: Per-frame statistics of a boundary on the clean frames.
CLEAN_STATS = ("ratio_clean", "mean_share_clean")


@dataclasses.dataclass
class DiagnoseConfig:
    """What ``bfr diagnose`` measures (saved in ``diagnose.json``); the frame fields are those of
    :class:`~bfr.bench.grid.GridConfig` and read frames the same way (:func:`bfr.bench.grid.frames_of`)."""

    host: str = config_field(help="host checkpoint folder, or a shipped host's name (`bfr models`)")
    repair: tuple[str, ...] = config_field(help="a repair folder or training run, or a shipped repair's name "
                                           "(`bfr models`), [NAME=]DIR (repeatable; NAME defaults to "
                                           "BFR-<variant>)", repeat=True)
    data: str = config_field(help="clean dataset root: KITTI layout or a nuScenes release (v1.0-*/)")
    out: str = config_field(help="output folder (diagnose.json, diagnose.md); may be a `bfr grid` run folder")
    split: str = config_field("dev", help="ImageSets split, or a split of a nuScenes root's splits.json "
                              "(diagnose on dev, never on val)")
    kittic: str | None = config_field(None, help="read corrupted frames from this KITTI-C root (none: corrupt on "
                                      "the fly with --seed)")
    suite: str = config_field("kitti-c", help="corruption suite (bfr.corrupt.names; nuscenes-c / nuscenes-r: "
                              "the paper's Table 2 / 3 corruptions)")
    names: tuple[str, ...] | None = config_field(None, help="only these corruptions of the suite, comma "
                                                 "separated (none: all, or the paper's table corruptions)",
                                                 parse=parse_names, format=lambda v: ",".join(v))
    severity: int = config_field(2, help="corruption severity (nuscenes-r: each failure at its table setting)", min=1)
    max_frames: int = config_field(0, help="first N frames only (0: all)", min=0)
    holdout: int = config_field(0, help="only the last N frames of --split (0: all)", min=0)
    seed: int = config_field(0, help="corruption seed (without --kittic)", min=0)
    threads: int = config_field(2, help="torch CPU threads", min=1)
    version: str | None = config_field(
        None, help="nuScenes table folder under --data (none: the one folder holding sample.json)")

    def __post_init__(self) -> None:
        check_fields(self)
        if not self.repair:
            raise ValueError("--repair: give at least one repair folder")
        suite = names(self.suite)
        unknown = [c for c in self.names or () if c not in suite]
        if unknown:
            raise ValueError(f"--names: {unknown} are not in suite {self.suite!r}: {', '.join(suite)}")

    def corruptions(self) -> list[str]:
        return list(self.names) if self.names is not None else list(PAPER_SUITES.get(self.suite, names(self.suite)))

    def cells(self) -> list[tuple[str, int]]:
        """(corruption, severity) of every diagnosed corruption (``paper_cells``)."""
        return paper_cells(self.suite, self.corruptions(), [self.severity])


# --- statistics ------------------------------------------------------------------------------------


@dataclasses.dataclass
class Sites:
    """One frame's tensor at a boundary as ``values`` (G, P, C) float64: G images (dense camera views)
    or one sample, P positions, C channels; ``index`` (P, 1 + D) the index rows of a sparse boundary's
    sites (None for a dense map, whose positions align by shape)."""

    values: torch.Tensor
    index: np.ndarray | None = None

    @classmethod
    def of(cls, leaf: Any) -> "Sites":
        """A dense (G, C, *S) tensor or a sparse container of one sample (``features`` (N, C))."""
        if is_sparse(leaf):
            return cls(leaf.features.detach().double().unsqueeze(0), leaf.indices.detach().cpu().numpy())
        x = leaf.detach().double()
        return cls(x.flatten(2).transpose(1, 2))


def cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    """cos of the angle between the flattened tensors; NaN when either is zero."""
    na, nb = float(a.norm()), float(b.norm())
    return float((a * b).sum()) / (na * nb) if na > 0 and nb > 0 else float("nan")


def norm_ratio(a: torch.Tensor, b: torch.Tensor) -> float:
    """||a|| / ||b||; NaN when b is zero."""
    nb = float(b.norm())
    return float(a.norm()) / nb if nb > 0 else float("nan")


def mean_share(delta: torch.Tensor) -> float:
    """Share of ||delta||^2 in its per-channel mean over positions: for (G, P, C),
    sum_g P ||mean_p delta_g||^2 / ||delta||^2, in [0, 1]; NaN for a zero delta."""
    energy = float(delta.square().sum())
    if energy == 0 or delta.shape[1] == 0:
        return float("nan")
    return float(delta.shape[1] * delta.mean(1).square().sum()) / energy


def shared_sites(a: Sites, b: Sites) -> tuple[Any, Any]:
    """Indexers (into dim 1) of the positions of ``a`` and ``b`` that are the same site, in one order."""
    if a.index is None or b.index is None:
        if a.values.shape != b.values.shape:
            raise ValueError(f"dense boundary tensors of other shapes: {tuple(a.values.shape)} vs "
                             f"{tuple(b.values.shape)}")
        return slice(None), slice(None)
    _, key = np.unique(np.concatenate([a.index, b.index]), axis=0, return_inverse=True)
    key = key.reshape(-1)
    _, ia, ib = np.intersect1d(key[:len(a.index)], key[len(a.index):], assume_unique=True, return_indices=True)
    return torch.from_numpy(ia), torch.from_numpy(ib)


def clean_stats(host: Sites, repaired: Sites) -> dict[str, float]:
    """:data:`CLEAN_STATS` of one clean frame."""
    delta = repaired.values - host.values
    return {"ratio_clean": norm_ratio(delta, host.values), "mean_share_clean": mean_share(delta)}


def paired_stats(host_clean: Sites, rep_clean: Sites, host_cor: Sites, rep_cor: Sites) -> dict[str, float]:
    """:data:`PAIRED_STATS` of one frame, clean and corrupted (module docstring)."""
    d_clean = rep_clean.values - host_clean.values
    d_cor = rep_cor.values - host_cor.values
    ia, ib = shared_sites(host_clean, host_cor)
    c_clean, c_cor = host_clean.values[:, ia], host_cor.values[:, ib]
    union = host_clean.values.shape[1] + host_cor.values.shape[1] - c_cor.shape[1]
    return {"ratio": norm_ratio(d_cor, host_cor.values),
            "cos_offset": cosine(d_clean[:, ia], d_cor[:, ib]),
            "cos_restore": cosine(d_cor[:, ib], c_clean - c_cor),
            "mean_share": mean_share(d_cor),
            "shift": norm_ratio(c_clean - c_cor, c_clean),
            "shared": c_cor.shape[1] / union if union else float("nan")}


def _mean(values: Sequence[float]) -> float | None:
    """Mean over the finite values; None when there is none."""
    finite = [v for v in values if np.isfinite(v)]
    return float(np.mean(finite)) if finite else None


# --- reading boundaries ----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Probe:
    """One diagnosed tensor of a repair: ``key`` (``"camera/L0"``, ``"lidar_0"``), the ``selector`` text
    of its boundary, which selected ``leaf`` it is, and the branch that repairs it."""

    key: str
    selector: str
    leaf: int
    branch: bfr.Branch


def probes(repaired: bfr.RepairedHost) -> list[Probe]:
    """The camera levels, then the LiDAR boundaries, of a repaired host."""
    out = []
    cam = repaired.camera_branch
    if cam is not None:
        out += [Probe(f"camera/L{l}", cam.config.boundary, l, cam) for l in range(len(cam.config.channels))]
    out += [Probe(b.name, b.config.boundary, 0, b) for b in repaired.lidar_branches]
    return out


class BoundaryReader:
    """Forward hooks that keep the tensors selected by ``selectors`` at the last forward of ``host``
    (registered after any repair hook of the same module, so on a repaired host they see the repaired
    value the host's suffix reads). ``leaves[selector]``: the selected leaves."""

    def __init__(self, host: torch.nn.Module, selectors: Sequence[str]) -> None:
        self.leaves: dict[str, list[Any]] = {}
        self.handles = []
        for text in dict.fromkeys(selectors):
            sel = Selector.parse(text)
            module = sel.module(host)
            if sel.on_input:
                self.handles.append(module.register_forward_pre_hook(self._keep(sel, True)))
            else:
                self.handles.append(module.register_forward_hook(self._keep(sel, False)))

    def _keep(self, sel: Selector, on_input: bool):
        def hook(_m: Any, args: tuple, *output: Any) -> None:
            self.leaves[sel.text] = sel.leaves(args if on_input else output[0])
        return hook

    def sites(self, probe: Probe) -> Sites:
        return Sites.of(self.leaves[probe.selector][probe.leaf])


class RoutingReader:
    """Per BFR-L branch, the mean routing weight of each source and the mean rho of the last forward
    (averaged over the sites), read from the :class:`~bfr.repair.gates.Routing` its router returns."""

    def __init__(self, repaired: bfr.RepairedHost) -> None:
        self.last: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.handles = [b.module.router.register_forward_hook(self._keep(b.name)) for b in repaired.lidar_branches]

    def _keep(self, name: str):
        def hook(_m: Any, _args: tuple, routing: Routing) -> None:
            weights = routing.weights.detach().flatten(1).double().mean(1).numpy()
            rho = routing.rho.detach().movedim(1, 0).flatten(1).double().mean(1).numpy()
            self.last[name] = (weights, rho)
        return hook


def gamma_stats(probe: Probe) -> dict[str, float]:
    """Mean and max |gamma| of a camera level's or a LiDAR boundary's write-back scale."""
    module = probe.branch.module
    gamma = module.gammas[probe.leaf] if probe.key.startswith("camera/") else module.gamma
    g = gamma.detach().abs().double()
    return {"mean_abs": float(g.mean()), "max_abs": float(g.max())}


def auroc(positive: Sequence[float], negative: Sequence[float]) -> float | None:
    """Area under the ROC curve of scores ``positive`` (class 1) against ``negative`` (class 0): the
    Mann-Whitney U statistic over n_pos * n_neg, P(s_pos > s_neg) + P(s_pos = s_neg) / 2 (Hanley and
    McNeil, Radiology 1982); None when a class is empty."""
    pos, neg = np.asarray(positive, dtype=np.float64), np.asarray(negative, dtype=np.float64)
    if not len(pos) or not len(neg):
        return None
    greater = (pos[:, None] > neg[None, :]).sum()
    ties = (pos[:, None] == neg[None, :]).sum()
    return float((greater + 0.5 * ties) / (len(pos) * len(neg)))


def lidar_families(corruptions: Sequence[str], suite: str = "kitti-c") -> dict[str, list[str]]:
    """Family (a row group of ``suite``'s table) -> the given corruptions of it that change the LiDAR
    input (modality lidar or both)."""
    out = {}
    for family, members in suite_groups(suite).items():
        chosen = [c for c in members if c in corruptions and info(c).modality in ("lidar", "both")]
        if chosen:
            out[family] = chosen
    return out


# --- the run ---------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Model:
    """A repaired host being diagnosed, with its hooks and the per-frame values collected so far."""

    name: str
    path: str
    repaired: bfr.RepairedHost
    probes: list[Probe]
    boundaries: BoundaryReader
    routing: RoutingReader
    clean: dict[str, dict[str, list[float]]] = dataclasses.field(default_factory=dict)
    paired: dict[tuple[str, str], dict[str, list[float]]] = dataclasses.field(default_factory=dict)
    weights: dict[tuple[str, str], list[np.ndarray]] = dataclasses.field(default_factory=dict)
    rho: dict[tuple[str, str], list[np.ndarray]] = dataclasses.field(default_factory=dict)


def _forward(models: SharedPrefix, frame: Any) -> None:
    """Every model on ``frame``, the host's prefix once (their readers then hold this frame's tensors)."""
    with torch.no_grad():
        models.call("predict", lambda model: model.preprocess([frame]))


def load_models(cfg: DiagnoseConfig) -> tuple[torch.nn.Module, BoundaryReader, list[_Model]]:
    """The bare host with a reader at every diagnosed boundary, and each repair on its own host copy;
    a repair of another host is refused by :func:`bfr.load_repair`."""
    from bfr.models.checkpoint import load_host
    from bfr.runs import resolve_repair_dir

    models = []
    for spec in model_specs(cfg.repair)[1:]:
        folder = resolve_repair_dir(spec.repair)
        repaired = bfr.load_repair(load_host(cfg.host), folder).eval()
        found = probes(repaired)
        models.append(_Model(spec.name, str(folder), repaired, found,
                             BoundaryReader(repaired.host, [p.selector for p in found]), RoutingReader(repaired)))
    host = load_host(cfg.host).eval()
    return host, BoundaryReader(host, [p.selector for m in models for p in m.probes]), models


def _frames(cfg: DiagnoseConfig, cells: Sequence[tuple[str, int]]
            ) -> tuple[list[str], Iterator[tuple[Any, dict[str, Any]]]]:
    """The frame ids and an iterator of (clean frame, corruption -> corrupted frame) over the
    (corruption, severity) ``cells``. Every corrupted copy is opened, and its files checked, before the
    first frame is read; a copy that lists other frames than the clean split is refused."""
    severity = {CLEAN: 0, **dict(cells)}
    datasets = {c: dataset_of(cfg, c, s) for c, s in severity.items()}
    ids = {c: [ds.frame_ids[i] for i in frame_range(cfg, len(ds))] for c, ds in datasets.items()}
    for c, listed in ids.items():
        if listed != ids[CLEAN]:
            raise ValueError(f"{datasets[c].imageset}: the {c} copy lists other frames of split {cfg.split!r} than "
                             f"{datasets[CLEAN].imageset} ({len(listed)} vs {len(ids[CLEAN])} selected, first "
                             f"{listed[:1]} vs {ids[CLEAN][:1]})")
    streams = {c: frames_of(cfg, c, severity[c], ds) for c, ds in datasets.items()}

    def pairs() -> Iterator[tuple[Any, dict[str, Any]]]:
        for frames in zip(*streams.values()):
            by_name = dict(zip(streams, frames))
            yield by_name.pop(CLEAN), by_name
    return ids[CLEAN], pairs()


def _collect(model: _Model, clean: dict[str, Sites], rep_clean: dict[str, Sites], corruption: str | None = None,
             corrupted: dict[str, Sites] | None = None) -> None:
    """Add the statistics of ``model``'s last forward to it: on a clean frame (``corruption`` None; ``clean``
    and ``rep_clean`` the bare host's and the model's boundary tensors on it), or on its ``corruption`` copy
    (``corrupted``: the bare host's boundary tensors on that copy; the model's are read now)."""
    key = CLEAN if corruption is None else corruption
    for name, (w, rho) in model.routing.last.items():
        model.weights.setdefault((name, key), []).append(w)
        model.rho.setdefault((name, key), []).append(rho)
    for p in model.probes:
        if corruption is None:
            stats = clean_stats(clean[p.key], rep_clean[p.key])
            target = model.clean.setdefault(p.key, {})
        else:
            stats = paired_stats(clean[p.key], rep_clean[p.key], corrupted[p.key], model.boundaries.sites(p))
            target = model.paired.setdefault((p.key, corruption), {})
        for k, v in stats.items():
            target.setdefault(k, []).append(v)


def _routing_result(model: _Model, corruptions: Sequence[str], suite: str) -> dict[str, Any]:
    """Per BFR-L branch: the sources, per cell the mean weights, mean rho and rho's AUROC against the clean
    frames, and per family the pooled AUROC."""
    out = {}
    families = lidar_families(corruptions, suite)
    for b in model.repaired.lidar_branches:
        rho_clean = np.stack(model.rho[(b.name, CLEAN)])
        cells = {}
        for c in [CLEAN, *corruptions]:
            rho = np.stack(model.rho[(b.name, c)])
            cells[c] = {"weights": np.mean(model.weights[(b.name, c)], 0).tolist(), "rho": rho.mean(0).tolist(),
                        "auroc": None if c == CLEAN else
                        [auroc(rho[:, k], rho_clean[:, k]) for k in range(len(RHO_COMPONENTS))]}
        pooled = {f: np.concatenate([np.stack(model.rho[(b.name, c)]) for c in members])
                  for f, members in families.items()}
        out[b.name] = {"boundary": b.config.boundary, "sources": ["anchor", *b.config.candidates],
                       "rho_components": list(RHO_COMPONENTS), "cells": cells,
                       "families": {f: {"corruptions": families[f],
                                        "auroc": [auroc(r[:, k], rho_clean[:, k]) for k in range(len(RHO_COMPONENTS))]}
                                    for f, r in pooled.items()}}
    return out


def _model_result(model: _Model, corruptions: Sequence[str], suite: str) -> dict[str, Any]:
    boundaries = {}
    for p in model.probes:
        boundaries[p.key] = {
            "selector": p.selector, "branch": p.branch.name, "gamma": gamma_stats(p),
            "clean": {k: _mean(v) for k, v in model.clean[p.key].items()},
            "corruptions": {c: {k: _mean(v) for k, v in model.paired[(p.key, c)].items()} for c in corruptions}}
    return {"path": model.path, "variant": model.repaired.config.variant,
            "boundaries": boundaries, "routing": _routing_result(model, corruptions, suite)}


def run_diagnose(cfg: DiagnoseConfig, command: str | None = None, progress: bool = True) -> dict[str, Any]:
    """Measure every repair of ``cfg`` (module docstring); writes ``OUT/diagnose.{json,md}`` atomically and
    returns the result."""
    torch.set_num_threads(cfg.threads)
    out = check_output_folder(cfg.out, [RESULT_FILE, "grid.json"], "bfr diagnose")
    cells = cfg.cells()
    corruptions = [c for c, _ in cells]
    host, reader, models = load_models(cfg)
    frame_ids, pairs = _frames(cfg, cells)
    if not frame_ids:
        raise ValueError(f"split {cfg.split!r} of {cfg.data} selects no frame (--max-frames / --holdout)")
    log.info("diagnose %d repair(s) (%s) on %d frames x (clean + %d corruptions of %s at severity %s)",
             len(models), ", ".join(m.name for m in models), len(frame_ids), len(corruptions), cfg.suite,
             severity_text(cells))
    t0 = time.perf_counter()
    selectors = {p.key: p for m in models for p in m.probes}
    shared = SharedPrefix({HOST: host, **{m.name: m.repaired for m in models}})
    for frame, frames in tqdm(pairs, total=len(frame_ids), desc="diagnose", unit="frame", disable=not progress):
        _forward(shared, frame)
        clean = {k: reader.sites(p) for k, p in selectors.items()}
        rep_clean = {m.name: {p.key: m.boundaries.sites(p) for p in m.probes} for m in models}
        for model in models:
            _collect(model, clean, rep_clean[model.name])
        for c, corrupted_frame in frames.items():
            _forward(shared, corrupted_frame)
            corrupted = {k: reader.sites(p) for k, p in selectors.items()}
            for model in models:
                _collect(model, clean, rep_clean[model.name], c, corrupted)
    seconds = time.perf_counter() - t0
    config = dataclasses.asdict(cfg)
    result = {"command": command or command_line("bfr diagnose", cfg, always=COMMAND_FIELDS),
              "config": {k: list(v) if isinstance(v, tuple) else v for k, v in config.items()},
              "host": cfg.host, "frames": len(frame_ids), "frame_ids": frame_ids, "corruptions": corruptions,
              "severity": cfg.severity, "severities": dict(cells), "seconds": seconds,
              "seconds_per_frame": seconds / len(frame_ids),
              "repairs": {m.name: _model_result(m, corruptions, cfg.suite) for m in models}}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / RESULT_FILE, json.dumps(result, indent=2) + "\n")
    atomic_write_text(out / TABLE_FILE, render_markdown(result) + "\n")
    log.info("diagnostics of %d frames in %.1f s (%.2f s per frame) written to %s", len(frame_ids), seconds,
             seconds / len(frame_ids), out / RESULT_FILE)
    return result


# --- tables ----------------------------------------------------------------------------------------


def severity_text(cells: Sequence[tuple[str, int]]) -> str:
    """"2" when every cell has severity 2, else "beam_reduction 1, ..." per corruption."""
    levels = {s for _, s in cells}
    return str(levels.pop()) if len(levels) == 1 else ", ".join(f"{c} {s}" for c, s in cells)


def _severities(result: dict[str, Any]) -> str:
    """The severity text of a result (one written before per-corruption severities: its ``severity``)."""
    return severity_text(list(result["severities"].items())) if "severities" in result else str(result["severity"])


def _f(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def markdown_tables(result: dict[str, Any]) -> list[tuple[str, str]]:
    """(caption, Markdown table) of a :func:`run_diagnose` result: one row per (repair, boundary,
    corruption); with BFR-L, the routing per cell and rho's AUROC per family."""
    rows = ["| repair | boundary | corruption | ‖δ‖/‖C‖ clean | ‖δ‖/‖C‖ cor | cos(δ_clean, δ_cor) | "
            "cos(δ_cor, C_clean − C_cor) | mean share clean | mean share cor | ‖ΔC‖/‖C‖ | shared sites | "
            "mean abs γ | max abs γ |",
            "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, rep in result["repairs"].items():
        for key, b in rep["boundaries"].items():
            for c, s in b["corruptions"].items():
                rows.append(f"| {name} | {key} | {c} | {_f(b['clean']['ratio_clean'])} | {_f(s['ratio'])} | "
                            f"{_f(s['cos_offset'])} | {_f(s['cos_restore'])} | {_f(b['clean']['mean_share_clean'])} | "
                            f"{_f(s['mean_share'])} | {_f(s['shift'])} | {_f(s['shared'], 2)} | "
                            f"{_f(b['gamma']['mean_abs'], 4)} | {_f(b['gamma']['max_abs'], 4)} |")
    tables = [(f"Residual delta = C' - C per boundary on {result['frames']} frames at severity "
               f"{_severities(result)}: size against the features, cosine between the clean and corrupted residual "
               "of a frame (1: an input-independent offset), cosine with the way back to the clean features, share "
               "of the per-channel mean, the corruption's feature shift, shared sparse sites, gamma.",
               "\n".join(rows))]
    routing = [(name, key, r) for name, rep in result["repairs"].items() for key, r in rep["routing"].items()]
    if routing:
        rows = ["| repair | boundary | corruption | mean weight per source | ρ entropy | ρ w0 | AUROC entropy | "
                "AUROC w0 |", "|---|---|---|---|---:|---:|---:|---:|"]
        for name, key, r in routing:
            for c, cell in r["cells"].items():
                au = cell["auroc"] or [None, None]
                weights = ", ".join(f"{s} {_f(w)}" for s, w in zip(r["sources"], cell["weights"]))
                rows.append(f"| {name} | {key} | {c} | {weights} | {_f(cell['rho'][0])} | {_f(cell['rho'][1])} | "
                            f"{_f(au[0])} | {_f(au[1])} |")
        tables.append(("BFR-L routing: mean weight of each source and rho (normalized entropy, anchor weight w0), "
                       "averaged over a frame's sites, and rho's AUROC for corrupted against clean frames (0.5: "
                       "chance; below 0.5: inverted).", "\n".join(rows)))
        rows = ["| repair | boundary | family | corruptions | AUROC entropy | AUROC w0 |",
                "|---|---|---|---|---:|---:|"]
        for name, key, r in routing:
            for f, fam in r["families"].items():
                rows.append(f"| {name} | {key} | {f} | {', '.join(fam['corruptions'])} | {_f(fam['auroc'][0])} | "
                            f"{_f(fam['auroc'][1])} |")
        tables.append(("rho as a sensor-health signal: AUROC per corruption family, the family's LiDAR "
                       "corruptions pooled against the clean frames.", "\n".join(rows)))
    return tables


def render_markdown(result: dict[str, Any]) -> str:
    """``diagnose.md``: a title line, then each of :func:`markdown_tables` under its caption."""
    parts = [f"Repair diagnostics on {result['frames']} frames of {result['config']['split']} at severity "
             f"{_severities(result)} (host {result['host']}; {result['seconds_per_frame']:.2f} s per frame)."]
    for caption, table in markdown_tables(result):
        parts += [caption, table]
    return "\n\n".join(parts)


# --- CLI -------------------------------------------------------------------------------------------

#: Flags written into the recorded command, changed from the default or not.
COMMAND_FIELDS = ("host", "repair", "data", "split", "severity", "max_frames", "out")


def register(sub: Any) -> None:
    p = sub.add_parser(
        "diagnose", help="measure what trained repairs do to the host's boundary tensors",
        description="Run the host and each repair on the same frames clean and corrupted and measure, per camera "
        "level and LiDAR boundary, the residual's size against the features, whether it depends on the input, "
        "whether it points back toward the clean features, its per-channel mean share, gamma, the BFR-L routing "
        "weights and rho with rho's AUROC as a corrupted-LiDAR detector. Writes OUT/diagnose.json and "
        "OUT/diagnose.md and prints the tables.")
    add_config_arguments(p, DiagnoseConfig)
    p.set_defaults(func=run)


def run(args: Any) -> int:
    cfg = config_from_args(DiagnoseConfig, args)
    command = shlex.join(["bfr"] + sys.argv[1:]) if sys.argv and sys.argv[0].endswith("bfr") else None
    print(render_markdown(run_diagnose(cfg, command)))
    return 0
