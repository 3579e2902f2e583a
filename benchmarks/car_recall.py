"""Which Cars a host still finds when the returns it reads change: recall per ground-truth Car, binned by the share
of the Car's returns that read exactly 0.

    .venv/bin/python benchmarks/car_recall.py --host pointfusion --data data/v4 [--frames 60] [--severity 2]

LISA snow and rain lose every exact-zero return (its reflectance is below their detection floor at any rate), so a
host that reads "has zero-intensity returns" as "is a Car" loses the Cars with many of them. This scores the host
on the first ``--frames`` val frames, LiDAR edited only (the camera untouched): clean; every exact-zero return
reading 0.3 instead (every return kept, at the level of bright rough surfaces); every intensity 0; LISA snow's lost
returns removed (one draw per frame, the rest as they were); every exact-zero return removed. A Car (a labelled
box with >= ``--min-points`` returns) counts as found when a detection with score > ``--score`` lies within
``--radius`` m of its centre in the bird's-eye view. Prints recall per variant and per zero-share bin.
"""
from __future__ import annotations

import argparse
from typing import Any

import numpy as np
import torch

from bfr.corrupt.registry import info
from bfr.data.boxes import points_in_boxes
from bfr.eval.hosts import predict_frames
from bfr.models.checkpoint import load_host

from _input_parts import INTENSITY_PROBES, val_frames, with_intensity, with_points
from lisa_parts import lisa_part

#: Upper edges of the zero-share bins (the last holds 1.0).
BINS = (0.2, 0.4, 0.6, 0.8, 0.9, 1.01)


def car_zero_shares(frames: list[Any], min_points: int) -> list[tuple[int, np.ndarray, float]]:
    """(frame index, LiDAR box (7,), exact-zero share of its returns) of every labelled Car with >= ``min_points``
    returns."""
    cars = []
    for i, f in enumerate(frames):
        boxes = np.asarray(f.boxes)[np.asarray(f.labels["name"]) == "Car"]
        if not len(boxes):
            continue
        inside = np.asarray(points_in_boxes(f.points[:, :3], boxes)).reshape(len(f.points), -1)
        for j, box in enumerate(boxes):
            mask = inside[:, j].astype(bool)
            if mask.sum() >= min_points:
                cars.append((i, box, float((f.points[mask, 3] == 0).mean())))
    return cars


def found(detections: list[dict[str, Any]], cars: list[tuple[int, np.ndarray, float]], score: float,
          radius: float) -> np.ndarray:
    """(len(cars),) bool: a detection scoring above ``score`` within ``radius`` m (BEV) of each Car's centre."""
    out = []
    for i, box, _ in cars:
        d = detections[i]
        centres, scores = np.asarray(d["boxes_lidar"]).reshape(-1, 7)[:, :2], np.asarray(d["score"])
        near = np.hypot(*(centres - box[:2]).T) < radius if len(centres) else np.zeros(0, bool)
        out.append(bool((near & (scores > score)).any()))
    return np.array(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--host", required=True, help="host checkpoint folder or shipped host name")
    ap.add_argument("--data", required=True, help="KITTI-layout root with a val split")
    ap.add_argument("--frames", type=int, default=60, help="first N val frames (default 60)")
    ap.add_argument("--severity", type=int, default=2, help="KITTI-C severity of the snow rate (default 2)")
    ap.add_argument("--min-points", type=int, default=10, help="returns a Car needs to count (default 10)")
    ap.add_argument("--score", type=float, default=0.3, help="detection score threshold (default 0.3)")
    ap.add_argument("--radius", type=float, default=1.0, help="centre distance in m (default 1.0)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    host = load_host(args.host)
    frames = val_frames(args.data, args.frames)
    rate = info("snow").severities[args.severity]["rate_mm_h"]

    variants = {
        "clean": frames,
        **{name: with_intensity(frames, edit, 7) for name, edit in INTENSITY_PROBES.items()},
        f"snow {rate} mm/h: lost returns removed": with_points(
            frames, lambda f, g: lisa_part(f, "lost only", "snow", rate, g), 7),
        "exact-zero returns removed": with_points(frames, lambda f, g: f.points[f.points[:, 3] > 0], 7),
    }
    cars = car_zero_shares(frames, args.min_points)
    zero = np.array([c[2] for c in cars])
    recall = {name: found(predict_frames(host, edited, progress=False), cars, args.score, args.radius)
              for name, edited in variants.items()}
    print(f"{len(cars)} Cars with >= {args.min_points} returns in {len(frames)} val frames; found = score > "
          f"{args.score} within {args.radius} m\n")
    print("| Cars' exact-zero share | Cars | " + " | ".join(recall) + " |\n|" + "---|" * (len(recall) + 2))
    print(f"| all | {len(cars)} | " + " | ".join(f"{v.mean():.2f}" for v in recall.values()) + " |")
    for lo, hi in zip((0.0,) + BINS[:-1], BINS):
        m = (zero >= lo) & (zero < hi)
        if m.any():
            print(f"| {lo:.1f}-{min(hi, 1.0):.1f} | {m.sum()} | " + " | ".join(f"{v[m].mean():.2f}"
                                                                              for v in recall.values()) + " |")


if __name__ == "__main__":
    main()
