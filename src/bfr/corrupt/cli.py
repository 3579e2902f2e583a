"""``bfr corrupt``: write a KITTI-C-layout corrupted copy of a KITTI split; ``bfr corrupt show``
renders one corruption (image and bird's-eye view, clean beside corrupted).

Output layout (``bfr.data.kitti``): ``OUT/kitti_c/<corruption>/<severity>/<part>/<id>.*`` holds the
parts a corruption changes (``velodyne`` for LiDAR, ``image_2`` for camera, both for both,
``calib`` for calibration; ``label_2`` for every non-camera corruption, regenerated from the boxes
when a corruption moved them). When ``OUT`` is not the source root, ``OUT`` also gets the clean
``training/`` files (hard links where possible, copies otherwise) and ``ImageSets/<split>.txt``, so
``KittiDataset(OUT, split, corruption=name, severity=s)`` reads it directly.

Every file is written atomically; a (frame, corruption, severity) whose files all exist is
skipped, so an interrupted run resumes where it stopped. ``OUT/kitti_c/manifest.json`` records the
seed, what the runs were asked to write and what the copy was made from: the source root and a
fingerprint of each frame's source files (size and modification time). It is written before any
frame, so an interrupted run can only be resumed with the same seed and source root
(``--overwrite`` rewrites); a frame whose source files changed since has every output of the copy
rewritten. One ``bfr corrupt`` at a time writes into a copy (a writer lock).
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import logging
import multiprocessing as mp
import os
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from bfr.cli_fields import add_config_arguments, check_fields, config_field, config_from_args, parse_names
from bfr.corrupt.registry import apply, info, names, parse_severities
from bfr.data import Frame
from bfr.data._io import (
    atomic_savefig, atomic_write_bytes, atomic_write_text, check_output_folder, files_fingerprint, read_json,
    refuse_symlink, temporary_path, writer_lock,
)
from bfr.data.errors import UnknownNameError
from bfr.data.kitti import (
    KITTIC_DIRNAME, PARTS, KittiDataset, boxes_to_annos, kittic_frame_dir, write_imagesets, write_kittic_frame,
)

log = logging.getLogger(__name__)

#: Frame parts each modality's corruptions write into their KITTI-C folder.
MODALITY_PARTS = {
    "camera": ("image_2",),
    "lidar": ("velodyne", "label_2"),
    "both": ("velodyne", "image_2", "label_2"),
    "calibration": ("calib", "label_2"),
}


DATA_HELP = ("KITTI root holding ImageSets/ and training/ (the clean frames); for 'show' also a nuScenes "
             "sample info JSON or its folder")


@dataclasses.dataclass(kw_only=True)
class CorruptSource:
    """The clean frames a ``bfr corrupt`` command reads and the corruption seed (each field's ``help``
    is its flag's help)."""

    data: str | None = config_field(None, help=DATA_HELP + "; needed unless 'show' or 'list'")
    split: str = config_field("val", help="ImageSets split to read")
    seed: int = config_field(0, help="corruption seed; same seed, same bytes, in any process and frame order", min=0)

    def __post_init__(self) -> None:
        check_fields(self)


@dataclasses.dataclass(kw_only=True)
class CorruptConfig(CorruptSource):
    """What ``bfr corrupt`` writes (``data`` and ``out`` are required; they are optional flags only so
    that ``bfr corrupt show`` / ``list`` parse without them)."""

    out: str | None = config_field(None, help="output root (may be the --data root itself)")
    suite: str = config_field("kitti-c", help="registry suite to write (`bfr corrupt list` shows the suites); "
                              "ignored when --names is given")
    names: tuple[str, ...] | None = config_field(
        None, help="comma-separated corruption names instead of a whole suite, as in 'bfr grid --names' "
        "(none: the whole --suite)", parse=parse_names)
    severities: tuple[int, ...] = config_field(
        (1, 2, 3, 4, 5), help="severities, e.g. 1-5, 1,3,5 or 2; a corruption is written at those of them it has",
        parse=parse_severities, min=1)
    frame_ids: tuple[str, ...] | None = config_field(
        None, help="only these frame ids, comma separated (none: the whole split)", parse=parse_names)
    workers: int = config_field(help="worker processes; 1 runs in this process",
                                default_factory=lambda: max(1, os.cpu_count() or 1), min=1)
    overwrite: bool = config_field(False, help="rewrite outputs that exist, and accept a different seed than "
                                   "the manifest's")


@dataclasses.dataclass(kw_only=True)
class ShowConfig(CorruptSource):
    """What ``bfr corrupt show`` renders."""

    data: str = config_field(help=DATA_HELP)
    frame: str | None = config_field(None, help="KITTI frame id, e.g. 000008 (required for a KITTI root; for a "
                                     "nuScenes info JSON, or a folder holding sample_info.json, the sample it holds)")
    name: str = config_field(help="corruption name (see 'bfr corrupt list')")
    severity: int = config_field(3, help="severity", min=1)
    out: str = config_field(help="output image file, e.g. fog.png")
    camera: str | None = config_field(None, help="camera to show (none: CAM_FRONT on nuScenes, image_2 on KITTI)")
    range: float = config_field(40.0, help="bird's-eye half-width in metres", above=0)
    dpi: int = config_field(110, help="output resolution", min=10, max=1200)

    def __post_init__(self) -> None:
        super().__post_init__()
        info(self.name)  # an unknown name fails here, with the closest known ones, before any frame is read


def plan_jobs(corruptions: Iterable[str], severities: Iterable[int], named: bool = False) -> list[tuple[str, int]]:
    """(name, severity) pairs to write: each name at the requested severities it has.

    KITTI object frames are no sequence, so a corruption that needs the previous sample
    (``NEEDS_PREVIOUS_FRAME``) is left out of a suite with a warning; asked for by name (``named``),
    it is kept and fails on the first frame, naming what it needs."""
    from bfr.corrupt.entries.multicorrupt import NEEDS_PREVIOUS_FRAME

    jobs = []
    for name in corruptions:
        if name in NEEDS_PREVIOUS_FRAME and not named:
            log.warning("%s needs the previous sample of a sequence, which KITTI object frames do not have; "
                        "skipping it", name)
            continue
        have = [s for s in severities if s in info(name).severities]
        skipped = sorted(set(severities) - set(have))
        if skipped:
            log.warning("%s has no severity %s (it has %s); skipping those", name, skipped,
                        sorted(info(name).severities))
        jobs.extend((name, s) for s in have)
    if not jobs:
        raise ValueError("no (corruption, severity) pair to write")
    return jobs


def _frame_files(out: Path, name: str, severity: int, fid: str) -> list[Path]:
    base = kittic_frame_dir(out, name, severity)
    return [base / part / PARTS[part].format(fid) for part in MODALITY_PARTS[info(name).modality]]


def _labels_for(clean: Frame, corrupted: Frame):
    """The annos to write: regenerated from the boxes when the corruption moved them but left
    ``labels`` alone (geometric ops); class, truncation, occlusion and 2D box are kept."""
    if corrupted.labels is not clean.labels or corrupted.boxes is clean.boxes or clean.labels is None:
        return corrupted.labels
    lab = clean.labels
    return boxes_to_annos(corrupted.boxes, lab["name"], corrupted.calib, truncated=lab["truncated"],
                          occluded=lab["occluded"], bbox=lab["bbox"])


def _mirror(src: Path, dst: Path) -> None:
    """Hard-link ``src`` to ``dst`` (atomically, via a temporary name); copy when links fail."""
    if dst.exists():
        return
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(dst)
    try:
        os.link(src, tmp)
        os.replace(tmp, dst)
    except OSError:
        tmp.unlink(missing_ok=True)
        atomic_write_bytes(dst, src.read_bytes())


# ----- worker -----------------------------------------------------------------------------------

_WORKER: dict = {}


def _init_worker(data: str, split: str, out: str, jobs: list[tuple[str, int]], redo: list[str],
                 every: list[tuple[str, int]], seed: int, overwrite: bool) -> None:
    try:
        import torch

        torch.set_num_threads(1)  # one process per core; no intra-op threads on top
    except ImportError:  # pragma: no cover - torch is a core dependency
        pass
    _WORKER.update(ds=KittiDataset(data, split=split), out=Path(out), jobs=jobs, redo=set(redo), every=every,
                   seed=seed, overwrite=overwrite, mirror=Path(out).resolve() != Path(data).resolve())


def _corrupt_frame(fid: str) -> tuple[str, int, int]:
    """Write every pending (corruption, severity) of frame ``fid`` (all of the copy's for a frame whose
    source changed); returns (fid, written, skipped)."""
    w = _WORKER
    out: Path = w["out"]
    ds: KittiDataset = w["ds"]
    jobs = w["every"] if fid in w["redo"] else w["jobs"]
    if w["mirror"]:
        for part, src in ds.paths(fid).items():
            _mirror(src, out / "training" / part / src.name)
    pending = [(n, s) for n, s in jobs if w["overwrite"] or not all(p.is_file() for p in _frame_files(out, n, s, fid))]
    if not pending:
        return fid, 0, len(jobs)
    frame = ds[fid]
    for name, severity in pending:
        try:
            corrupted = apply(frame, name, severity, seed=w["seed"])
            parts = MODALITY_PARTS[info(name).modality]
            if "label_2" in parts:
                corrupted = corrupted.replace(labels=_labels_for(frame, corrupted))
            write_kittic_frame(out, name, severity, corrupted, parts=parts)
        except Exception as err:
            raise RuntimeError(f"frame {fid}, {name} severity {severity}: {type(err).__name__}: {err}") from err
    return fid, len(pending), len(jobs) - len(pending)


# ----- manifest -----------------------------------------------------------------------------------

#: The manifest of a copy, in ``OUT/kitti_c/``.
MANIFEST = "manifest.json"


def copy_root(out: Path, data: Path) -> Path:
    """The folder a copy's writer owns (its writer lock, and the check that it is this tool's):
    ``OUT/kitti_c`` when ``OUT`` is the source root, else ``OUT``."""
    return out / KITTIC_DIRNAME if out.resolve() == data.resolve() else out


def source_fingerprints(ds: KittiDataset, fids: Iterable[str]) -> dict[str, str]:
    """Frame id -> fingerprint of its source files (``files_fingerprint`` of ``ds.paths``)."""
    return {fid: files_fingerprint(ds.paths(fid)) for fid in fids}


def _check_manifest(out: Path, ds: KittiDataset, seed: int, split: str, jobs: list[tuple[str, int]],
                    fids: list[str], overwrite: bool) -> tuple[Path, dict, list[str]]:
    """The manifest path, its updated content and the frames whose source files changed since the copy
    was written (those of ``fids`` and of the frames it records). Refuses to mix seeds, splits or
    source roots in one copy."""
    path = out / KITTIC_DIRNAME / MANIFEST
    data = str(ds.root.resolve())
    entries: dict[str, list[int]] = {}
    recorded: dict[str, str] = {}
    if path.is_file():
        old = read_json(path, "bfr corrupt manifest")
        if not isinstance(old, dict):
            raise ValueError(f"{path}: not a bfr corrupt manifest (a JSON object); remove it or pass --overwrite")
        source = old.get("source")
        if not overwrite and (old.get("seed") != seed or old.get("split") != split):
            raise ValueError(f"{path}: this copy was written with seed {old.get('seed')} split "
                             f"{old.get('split')!r}, not seed {seed} split {split!r}; "
                             "pass --overwrite to rewrite it")
        if not overwrite and source is not None and source.get("data") != data:
            raise ValueError(f"{path}: this copy was made from {source.get('data')}, not {data}; use another "
                             "--out, or pass --overwrite to rewrite it from this root")
        if source is None:
            log.warning("%s: no fingerprints of the source frames (an older bfr wrote it); recording the "
                        "current ones", path)
        recorded = dict((source or {}).get("frames", {}))
        entries = {k: list(v) for k, v in old.get("corruptions", {}).items()}
    for name, s in jobs:
        entries[name] = sorted(set(entries.get(name, [])) | {s})
    known = set(ds.frame_ids)
    now = source_fingerprints(ds, dict.fromkeys([*fids, *(f for f in recorded if f in known)]))
    changed = sorted(f for f, fp in now.items() if f in recorded and recorded[f] != fp)
    manifest = {"seed": seed, "split": split, "corruptions": entries,
                "source": {"data": data, "frames": {**recorded, **now}}}
    return path, manifest, changed


def _remove_outputs(out: Path, entries: dict[str, list[int]], fids: Iterable[str], mirror: bool) -> None:
    """Delete every output of the copy for ``fids`` (their corrupted parts, and their mirrored
    ``training/`` files), so that no stale file outlives an interrupted rewrite."""
    for fid in fids:
        for name, severities in entries.items():
            for severity in severities:
                for p in _frame_files(out, name, severity, fid):
                    p.unlink(missing_ok=True)
        if mirror:
            for part, pattern in PARTS.items():
                (out / "training" / part / pattern.format(fid)).unlink(missing_ok=True)


def _refuse_links(out: Path, jobs: Iterable[tuple[str, int]], mirror: bool) -> None:
    """No folder the copy writes into (``kitti_c/``, and ``training/`` when it mirrors the source) is a
    symbolic link: its files would land outside ``OUT``."""
    for name, severity in jobs:
        base = kittic_frame_dir(out, name, severity)
        for part in MODALITY_PARTS[info(name).modality]:
            refuse_symlink(base / part, out)
    for part in PARTS if mirror else ():
        refuse_symlink(out / "training" / part, out)


def check_copy(copy: str | os.PathLike, data: str | os.PathLike, split: str) -> None:
    """Refuse a KITTI-C copy written by ``bfr corrupt`` whose manifest records other source files for
    the frames of ``split`` than ``data`` holds now (a label edited since: its clean and corrupted cells
    would be scored against different ground truth). A copy without a manifest (an unpacked release) is
    taken as it is."""
    path = Path(copy) / KITTIC_DIRNAME / MANIFEST
    if not path.is_file():
        return
    changed = _changed_sources(str(path), str(data), split, path.stat().st_mtime_ns)
    if changed:
        raise ValueError(f"{copy}: this KITTI-C copy was made from other source files than {data} holds now "
                         f"({len(changed)} frame(s), e.g. {changed[0]}); update it with `bfr corrupt --data {data} "
                         f"--out {copy} ...` (the same names and severities)")


@functools.lru_cache(maxsize=8)
def _changed_sources(manifest: str, data: str, split: str, stamp: int) -> list[str]:
    """The frames of ``split`` whose source files differ from those ``manifest`` recorded (``stamp``: its
    modification time, so that a rewritten manifest is read again)."""
    content = read_json(manifest, "bfr corrupt manifest")
    recorded = (content.get("source") or {}).get("frames") if isinstance(content, dict) else None
    if recorded is None:
        log.warning("%s: no fingerprints of the source frames (an older bfr wrote it); not checked", manifest)
        return []
    ds = KittiDataset(data, split=split, load_images=False)
    now = source_fingerprints(ds, [f for f in ds.frame_ids if f in recorded])
    return sorted(f for f, fp in now.items() if recorded[f] != fp)


def run_corrupt(args: CorruptConfig) -> int:
    from tqdm import tqdm

    data, out = Path(args.data), Path(args.out)
    named = list(args.names or ())
    corruptions = named or names(args.suite)
    jobs = plan_jobs(corruptions, args.severities, named=bool(named))
    ds = KittiDataset(data, split=args.split)
    fids = list(args.frame_ids) if args.frame_ids else list(ds.frame_ids)
    for fid in fids:
        ds.paths(fid)  # unknown ids fail here, naming the ImageSets file
    root = copy_root(out, data)
    mirror = root == out
    check_output_folder(root, [f"{KITTIC_DIRNAME}/{MANIFEST}" if mirror else MANIFEST], "bfr corrupt")
    with writer_lock(root):
        _refuse_links(out, jobs, mirror)
        manifest_path, manifest, changed = _check_manifest(out, ds, args.seed, args.split, jobs, fids, args.overwrite)
        if changed:
            log.warning("%d frame(s) changed since this copy was written (e.g. %s): rewriting all their outputs",
                        len(changed), changed[0])
            _remove_outputs(out, manifest["corruptions"], changed, mirror)
        # written first, so that an interrupted run is resumed only with the same seed and source
        atomic_write_text(manifest_path, json.dumps(manifest, indent=2, sort_keys=True) + "\n")
        if mirror:
            write_imagesets(out, {args.split: ds.frame_ids})
        fids += [f for f in changed if f not in fids]
        every = [(n, s) for n, severities in manifest["corruptions"].items() for s in severities]
        log.info("corrupting %d frames of %s split %r: %d corruptions x severities -> %d jobs per frame, "
                 "seed %d, %d workers, into %s", len(fids), data, args.split, len(set(n for n, _ in jobs)),
                 len(jobs), args.seed, args.workers, out)
        init = (str(data), args.split, str(out), jobs, changed, every, args.seed, args.overwrite)
        written = skipped = 0
        bar = tqdm(total=len(fids), unit="frame", desc="bfr corrupt")
        if args.workers <= 1:
            _init_worker(*init)
            results = map(_corrupt_frame, fids)
            pool = None
        else:
            pool = mp.get_context("spawn").Pool(args.workers, initializer=_init_worker, initargs=init)
            results = pool.imap_unordered(_corrupt_frame, fids)
        try:
            for _, n_written, n_skipped in results:
                written, skipped = written + n_written, skipped + n_skipped
                bar.update(1)
        finally:
            bar.close()
            if pool is not None:
                pool.close()
                pool.join()
    log.info("wrote %d (frame, corruption, severity) outputs, skipped %d already present", written, skipped)
    return 0


# ----- show -----------------------------------------------------------------------------------------


def _bev(ax, frame: Frame, title: str, extent: float) -> Any:
    """Bird's-eye view in the orientation of every bfr figure (``bfr.data.plot.bev_coords``: forward up,
    right to the right); points coloured by intensity, ground-truth box outlines. Returns the scatter."""
    from bfr.data.plot import bev_coords, label_bev_axes

    forward = frame.meta.get("forward_axis", "x")
    pts = frame.points
    fwd, left = (pts[:, 0], pts[:, 1]) if forward == "x" else (pts[:, 1], -pts[:, 0])
    intensity = pts[:, 3] if pts.shape[1] > 3 else np.zeros(len(pts))
    if len(pts) and intensity.max() > 1.0:  # nuScenes 0-255
        intensity = intensity / 255.0
    points = ax.scatter(*bev_coords(fwd, left), c=np.clip(intensity, 0, 1), s=0.3, cmap="viridis", vmin=0, vmax=1,
                        linewidths=0, rasterized=True)
    if frame.boxes is not None and len(frame.boxes):
        corners = frame.boxes.corners()[:, :4, :2]  # (M, 4, 2) bottom face x, y
        for c in corners:
            f, l = (c[:, 0], c[:, 1]) if forward == "x" else (c[:, 1], -c[:, 0])
            ax.plot(*bev_coords(np.append(f, f[0]), np.append(l, l[0])), color="red", linewidth=0.8)
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent / 4 if forward == "x" else -extent, extent)
    label_bev_axes(ax)
    ax.set_title(f"{title}: {len(pts)} points")
    return points


def _load_frame(data: Path, split: str, frame_id: str | None) -> Frame:
    """A KITTI frame (``data`` = KITTI root, ``frame_id`` required) or the nuScenes sample of an
    mmdet3d-style info JSON (``data`` = the JSON or a folder holding ``sample_info.json``)."""
    from bfr.data.nuscenes import read_sample_info

    info_json = data if data.suffix == ".json" else data / "sample_info.json"
    if info_json.is_file():
        frame = read_sample_info(info_json)
        if frame_id is not None and frame_id != frame.frame_id:
            raise UnknownNameError(f"{info_json} holds sample {frame.frame_id!r}, not {frame_id!r}")
        return frame
    if frame_id is None:
        raise SystemExit("error: bfr corrupt show: --frame is required for a KITTI root")
    return KittiDataset(data, split=split)[frame_id]


def run_show(args: argparse.Namespace) -> int:
    args = config_from_args(ShowConfig, args)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from tqdm import tqdm

    steps = tqdm(total=3, desc="corrupt show", unit="step", leave=False)
    clean = _load_frame(Path(args.data), args.split, args.frame)
    steps.update()
    corrupted = apply(clean, args.name, args.severity, seed=args.seed)
    steps.update()
    default_cam = "CAM_FRONT" if "CAM_FRONT" in clean.images else (sorted(clean.images) or [None])[0]
    cam = args.camera or default_cam
    if cam is not None and cam not in clean.images:
        raise ValueError(f"--camera {cam!r}: frame {args.frame} has cameras {sorted(clean.images)}")
    rows = 2 if cam is not None else 1
    fig, axes = plt.subplots(rows, 2, figsize=(14, 8.0 if rows == 2 else 5.5), squeeze=False, layout="constrained",
                             gridspec_kw={"height_ratios": [1, 1.7] if rows == 2 else [1]})
    label = f"{args.name} s{args.severity}"
    if cam is not None:
        for ax, frame, title in ((axes[0, 0], clean, "clean"), (axes[0, 1], corrupted, label)):
            ax.imshow(frame.images[cam])
            ax.set_title(f"{title}: {cam}")
            ax.axis("off")
    for ax, frame, title in ((axes[-1, 0], clean, "clean"), (axes[-1, 1], corrupted, label)):
        points = _bev(ax, frame, title, args.range)
    fig.colorbar(points, ax=list(axes[-1]), shrink=0.8, label="intensity (reflectance, 0-1)")
    axes[-1, 1].legend(handles=[Line2D([], [], color="red", lw=0.8, label="ground-truth box")], loc="upper right")
    fig.suptitle(f"frame {clean.frame_id}: {args.name} ({info(args.name).modality}) severity {args.severity}, "
                 f"seed {args.seed}")
    out = Path(args.out)
    atomic_savefig(fig, out, dpi=args.dpi)
    plt.close(fig)
    steps.update()
    steps.close()
    log.info("rendered %s severity %d of frame %s to %s", args.name, args.severity, clean.frame_id, out)
    return 0


# ----- parser ---------------------------------------------------------------------------------------


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "corrupt", help="write a KITTI-C-layout corrupted copy of a KITTI split",
        description="Corrupt every frame of a KITTI split with each corruption of a suite at each "
        "severity and write the result in the KITTI-C layout (OUT/kitti_c/<name>/<severity>/...). "
        "Parallel over frames, resumable (finished frames are skipped), atomic writes. "
        "'bfr corrupt show ...' renders one corruption instead; 'bfr corrupt list' lists the names.")
    add_config_arguments(p, CorruptConfig, defaults={"workers": "one per CPU core"})
    p.set_defaults(func=run)
    actions = p.add_subparsers(dest="corrupt_action", metavar="ACTION")
    s = actions.add_parser("show", help="render one corruption of one frame to an image",
                           description="Render the camera image and a bird's-eye view of the points, "
                           "clean beside corrupted, for one corruption at one severity.")
    add_config_arguments(s, ShowConfig)
    s.set_defaults(func=run_show)
    ls = actions.add_parser("list", help="list the corruption names with modality, severities and suites",
                            description="List every registered corruption (or those of --suite): name, "
                            "modality, severities and the suites it belongs to.")
    ls.add_argument("--suite", default=None, help="only this suite's corruptions (default: all)")
    ls.set_defaults(func=run_list)


def run_list(args: argparse.Namespace) -> int:
    """``bfr corrupt list``: one line per corruption."""
    for name in names(args.suite):
        entry = info(name)
        severities = ",".join(str(s) for s in sorted(entry.severities))
        print(f"{name:28s} {entry.modality:12s} severities {severities:10s} {', '.join(entry.suites)}")
    return 0


def run(args: argparse.Namespace) -> int:
    """``bfr corrupt`` (the writer); ``bfr corrupt show`` dispatches to :func:`run_show`."""
    cfg = config_from_args(CorruptConfig, args)
    if cfg.data is None or cfg.out is None:
        raise SystemExit("error: bfr corrupt: --data and --out are required (or use 'bfr corrupt show ...')")
    return run_corrupt(cfg)

