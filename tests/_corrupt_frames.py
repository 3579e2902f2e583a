"""Frames shared by the LiDAR / object / geometric corruption tests: the real KITTI and nuScenes
fixtures (``tests/data/fixtures``) and small synthetic frames with objects of known content."""
from __future__ import annotations

import functools

import numpy as np

from bfr.corrupt import apply
from bfr.data import Boxes3D, Frame, points_in_boxes
from bfr.data.kitti import KittiDataset, read_calib
from bfr.data.nuscenes import read_sample_info

from _world import DATA_DIR

FIXTURES = DATA_DIR / "fixtures"

#: Synthetic boxes x, y, z, l, w, h, yaw (LiDAR frame, geometric centre), all in front of the
#: KITTI camera of fixture 000008's calibration except the last one (behind the car).
SYNTHETIC_BOXES = np.array(
    [
        [12.0, 2.0, -0.9, 4.0, 1.8, 1.5, 0.3],
        [20.0, -4.0, -0.8, 4.5, 2.0, 1.6, 2.0],
        [9.0, -2.5, -0.7, 0.8, 0.8, 1.8, -1.0],
        [-15.0, 8.0, -0.8, 4.0, 1.8, 1.5, 0.5],
    ]
)


@functools.lru_cache(maxsize=None)
def kitti_frame(frame_id: str) -> Frame:
    """A real KITTI fixture frame (000000: one pedestrian, 800 points; 000008: six cars)."""
    return KittiDataset(FIXTURES / "kitti", "val")[frame_id]


@functools.lru_cache(maxsize=None)
def nuscenes_frame() -> Frame:
    """The real nuScenes keyframe: (34688, 5) points with ring ids, 69 boxes, CAM_FRONT only."""
    frame = read_sample_info(FIXTURES / "nuscenes" / "sample_info.json")
    return frame.replace(images={"CAM_FRONT": frame.images["CAM_FRONT"]})


def synthetic_frame(n_background: int = 4000, per_box: int = 300, seed: int = 0, channels: int = 4,
                    with_boxes: bool = True) -> Frame:
    """Background points all around (ranges 3-60 m) plus ``per_box`` points strictly inside each
    of ``SYNTHETIC_BOXES`` (uniform in the inner 90 % of the box), intensity U(0, 1), a random
    64 x 96 image and fixture 000008's KITTI calibration."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(3.0, 60.0, n_background)
    phi = rng.uniform(-np.pi, np.pi, n_background)
    background = np.stack([r * np.cos(phi), r * np.sin(phi), rng.uniform(-1.8, 1.0, n_background)], axis=1)
    parts = [background]
    for x, y, z, length, width, height, yaw in SYNTHETIC_BOXES:
        local = rng.uniform(-0.45, 0.45, (per_box, 3)) * [length, width, height]
        c, s = np.cos(yaw), np.sin(yaw)
        parts.append(np.stack([x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1],
                               z + local[:, 2]], axis=1))
    xyz = np.concatenate(parts)
    extra = [rng.uniform(0, 1, (len(xyz), 1))] + [rng.integers(0, 32, (len(xyz), 1))] * (channels - 4)
    points = np.concatenate([xyz] + extra, axis=1).astype(np.float32)
    calib = read_calib(FIXTURES / "kitti" / "training" / "calib" / "000008.txt")
    image = rng.integers(0, 256, (64, 96, 3), dtype=np.uint8)
    return Frame(frame_id=f"synthetic-{seed}", points=points, images={"image_2": image}, calib=calib,
                 boxes=Boxes3D(SYNTHETIC_BOXES) if with_boxes else None, meta={"forward_axis": "x"})


def same_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(b),) bool: row i of ``b`` equals some row of ``a`` byte for byte."""
    view = lambda x: np.ascontiguousarray(x).view(np.dtype((np.void, x.dtype.itemsize * x.shape[1]))).ravel()  # noqa: E731
    return np.isin(view(b), view(a))


def first_box(points: np.ndarray, boxes) -> np.ndarray:
    """(N,) index of the first box containing each point, -1 outside all (for checking the corruptions)."""
    mask = points_in_boxes(points[:, :3], boxes)
    return np.where(mask.any(1), mask.argmax(1), -1)


def apply_pure(frame: Frame, name: str, severity: int, seed: int) -> Frame:
    """``apply(frame, name, severity, seed)``, checking the contract every corruption keeps: the input
    frame is not modified and a second call gives the same points and images, byte for byte."""
    points, images = frame.points.copy(), {k: v.copy() for k, v in frame.images.items()}
    out = apply(frame, name, severity, seed=seed)
    assert np.array_equal(frame.points, points), f"{name}: input points were modified"
    assert all(np.array_equal(frame.images[k], v) for k, v in images.items()), f"{name}: input images were modified"
    again = apply(frame, name, severity, seed=seed)
    assert again.points.tobytes() == out.points.tobytes()
    assert all(again.images[k].tobytes() == out.images[k].tobytes() for k in out.images)
    return out
