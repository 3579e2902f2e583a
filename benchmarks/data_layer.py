"""Data-layer speed: ``points_in_boxes`` and KITTI frame reading / writing.

    .venv/bin/python benchmarks/data_layer.py [--points 120000] [--repeats 5]

``points_in_boxes`` (all boxes at once) is compared in the same run with the reference's structure
(3D_Corruptions_AD ``bbox_util.py``: one in-box test per box over the cloud, a Python loop over boxes;
the reference loops over points too, timed here on a 2,000-point slice and scaled per point).
Frame reading (``KittiDataset[i]`` on the real frame 000008: points, calib, label, PNG decode,
box conversion) is compared with the bare cost of ``np.fromfile`` + Pillow decode of the same files.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bfr.data.boxes import points_in_boxes
from bfr.data.kitti import KittiDataset, write_frame

FIXTURES = Path(__file__).resolve().parents[1] / "tests" / "data" / "fixtures" / "kitti"


def best_of(fn, repeats: int) -> float:
    """Fastest of ``repeats`` timed calls, in seconds."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def per_box_loop(xyz: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """The reference's structure: one vectorized in-box test per box, Python loop over boxes."""
    out = np.zeros((len(xyz), len(boxes)), dtype=bool)
    for m, (cx, cy, cz, dx, dy, dz, yaw) in enumerate(boxes):
        sx, sy, sz = xyz[:, 0] - cx, xyz[:, 1] - cy, xyz[:, 2] - cz
        local_x = sx * np.cos(yaw) + sy * np.sin(yaw)
        local_y = sy * np.cos(yaw) - sx * np.sin(yaw)
        out[:, m] = (np.abs(sz) <= dz / 2) & (np.abs(local_x) <= dx / 2) & (np.abs(local_y) <= dy / 2)
    return out


def per_point_loop(xyz: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """The literal reference: a Python loop over boxes and points."""
    out = np.zeros((len(xyz), len(boxes)), dtype=bool)
    for m, (cx, cy, cz, dx, dy, dz, yaw) in enumerate(boxes):
        c, s = np.cos(yaw), np.sin(yaw)
        for n, (x, y, z) in enumerate(xyz):
            lx, ly = (x - cx) * c + (y - cy) * s, (y - cy) * c - (x - cx) * s
            out[n, m] = abs(z - cz) <= dz / 2 and abs(lx) <= dx / 2 and abs(ly) <= dy / 2
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=120_000, help="cloud size (KITTI full scan ~120k)")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats (best is reported)")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    xyz = rng.uniform([-70, -40, -3], [70, 40, 2], (args.points, 3)).astype(np.float32)
    print(f"points_in_boxes, {args.points} points (best of {args.repeats}, seconds)")
    print(f"{'boxes':>6} {'ours numpy':>11} {'ours torch':>11} {'per-box loop':>13} {'ratio':>7}"
          f" {'per-point loop (est.)':>22} {'ratio':>8}")
    for m in (10, 50):
        boxes = np.column_stack([rng.uniform(-40, 40, (m, 2)), rng.uniform(-1, 0, m),
                                 rng.uniform(1, 5, (m, 3)), rng.uniform(-np.pi, np.pi, m)]).astype(np.float32)
        assert np.array_equal(points_in_boxes(xyz, boxes), per_box_loop(xyz, boxes))
        ours = best_of(lambda: points_in_boxes(xyz, boxes), args.repeats)
        xyz_t, boxes_t = torch.from_numpy(xyz), torch.from_numpy(boxes)
        ours_torch = best_of(lambda: points_in_boxes(xyz_t, boxes_t), args.repeats)
        loop = best_of(lambda: per_box_loop(xyz, boxes), args.repeats)
        slice_ = xyz[:2000]
        assert np.array_equal(points_in_boxes(slice_, boxes), per_point_loop(slice_, boxes))
        literal = best_of(lambda: per_point_loop(slice_, boxes), 1) * len(xyz) / len(slice_)
        print(f"{m:>6} {ours:>11.4f} {ours_torch:>11.4f} {loop:>13.4f} {loop / ours:>6.1f}x"
              f" {literal:>22.1f} {literal / ours:>7.0f}x")

    ds = KittiDataset(FIXTURES, "val")
    paths = ds.paths("000008")

    def bare() -> None:
        np.fromfile(paths["velodyne"], np.float32)
        from PIL import Image
        with Image.open(paths["image_2"]) as im:
            np.asarray(im.convert("RGB"))

    read = best_of(lambda: ds["000008"], args.repeats)
    floor = best_of(bare, args.repeats)
    frame = ds["000008"]
    with tempfile.TemporaryDirectory() as tmp:
        write = best_of(lambda: write_frame(tmp, frame), args.repeats)
    print("\nKITTI frame 000008 (17,238 points, 1242x375 PNG), milliseconds")
    print(f"read KittiDataset[i] {1e3 * read:8.1f}   bare fromfile + PNG decode {1e3 * floor:8.1f}"
          f"   ratio {read / floor:.2f}x")
    print(f"write_frame (bin, PNG encode, calib, label; atomic) {1e3 * write:8.1f}")


if __name__ == "__main__":
    main()
