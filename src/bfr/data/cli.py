"""``bfr data``: inspect and validate datasets on disk.

``bfr data info ROOT`` reads every frame of a KITTI split (or a KITTI-C corruption / severity, or a
nuScenes info JSON) through the data layer, so any malformed file stops it with the error naming
the file and line, and prints a summary: frames, points, objects per class, image sizes and the
share of points inside the camera view, then every warning the data layer raised (unknown class
names, an image that does not fit its calibration, frames without points), each naming its file.
"""
from __future__ import annotations

import argparse
import collections
import logging
import warnings
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bfr.cli_fields import bounded
from bfr.data.errors import DataFormatError

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("data", help="inspect and validate KITTI / KITTI-C / nuScenes data",
                       description="Inspect and validate datasets through the bfr data layer.")
    actions = p.add_subparsers(dest="data_command", metavar="ACTION")
    info = actions.add_parser(
        "info", help="read every frame of a split and print a summary",
        description="Read every frame of a KITTI split (official or KITTI-C layout) or a nuScenes info "
        "JSON and print frames, points, objects per class, image sizes and the in-view point share. "
        "Exits 1 with the file and line of the first malformed file.")
    info.add_argument("root", type=Path, help="a KITTI root (with ImageSets/ and training/) or a nuScenes "
                      "sample_info.json file")
    info.add_argument("--split", default="val", help="ImageSets split to read (default: val)")
    info.add_argument("--corruption", default=None,
                      help="KITTI-C corruption name (with --severity; default: the clean frames)")
    info.add_argument("--severity", type=bounded(int, min=1), default=None,
                      help="KITTI-C severity 1-5 (with --corruption; default: none)")
    info.add_argument("--kittic-root", type=Path, default=None,
                      help="folder of a separately unpacked KITTI-C release (default: ROOT/KITTI-C)")
    info.add_argument("--drop-nonfinite", action="store_true",
                      help="drop NaN/inf points with a counted warning instead of failing")
    info.add_argument("--no-images", action="store_true", help="do not decode the images (faster)")
    p.set_defaults(func=run)


def _frames(args: argparse.Namespace):
    nonfinite = "drop" if args.drop_nonfinite else "raise"
    if args.root.suffix == ".json":
        from bfr.data.nuscenes import read_sample_info

        return [read_sample_info(args.root, load_images=not args.no_images, nonfinite=nonfinite)], 1
    from bfr.data.kitti import KittiDataset

    ds = KittiDataset(args.root, args.split, args.corruption, args.severity, kittic_root=args.kittic_root,
                      load_images=not args.no_images, nonfinite=nonfinite)
    return iter(ds), len(ds)


def run(args: argparse.Namespace) -> int:
    if getattr(args, "data_command", None) != "info":
        print("usage: bfr data info ROOT [--split SPLIT] ... (see bfr data info --help)")
        return 2
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            summary = _read_all(args)
    except (DataFormatError, FileNotFoundError, KeyError) as exc:
        log.error("%s", exc)
        print(f"error: {exc}")
        return 1
    points, in_view, shapes, classes, empty = summary
    counts = np.array(points)
    print(f"frames: {len(counts)}")
    if len(counts):
        print(f"points per frame: mean {counts.mean():.0f}, min {counts.min()}, max {counts.max()}")
    if in_view:
        print(f"points inside image_2: {100 * np.mean(in_view):.1f}% (mean over frames with points)")
    print("image sizes: " + (", ".join(f"{k} ({v})" for k, v in sorted(shapes.items())) or "none"))
    print("objects: " + (", ".join(f"{name} {n}" for name, n in sorted(classes.items())) or "none"))
    messages = [f"{len(empty)} frame(s) have no points, e.g. {empty[0]}"] if empty else []
    messages += list(dict.fromkeys(str(w.message) for w in caught))
    for message in messages[:MAX_WARNINGS]:
        print(f"warning: {message}")
    if len(messages) > MAX_WARNINGS:
        print(f"warning: ... and {len(messages) - MAX_WARNINGS} more")
    return 0


#: Warnings ``bfr data info`` prints (the rest are counted).
MAX_WARNINGS = 20


def _read_all(args: argparse.Namespace):
    """(points per frame, in-view share per frame with points, image sizes, class counts, point files
    of frames without points) over every frame."""
    frames, total = _frames(args)
    classes: collections.Counter = collections.Counter()
    points, in_view, shapes, empty = [], [], collections.Counter(), []
    for frame in tqdm(frames, total=total, desc="frames", unit="frame"):
        points.append(len(frame.points))
        if not len(frame.points):
            empty.append(str(frame.meta.get("paths", {}).get("velodyne", frame.frame_id)))
        if frame.labels is not None:
            classes.update(frame.labels["name"].tolist())
        shape = frame.meta.get("image_shape")
        if isinstance(shape, dict):  # nuScenes: one per camera
            shapes.update(f"{cam} {h}x{w}" for cam, (h, w) in shape.items())
        elif shape is not None:
            shapes[f"{shape[0]}x{shape[1]}"] += 1
            if len(frame.points):
                in_view.append(float(frame.calib.fov_mask(frame.points, shape).mean()))
    return points, in_view, shapes, classes, empty
