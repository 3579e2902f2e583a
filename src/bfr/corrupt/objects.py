"""Object-level corruptions (KITTI-C): moving object and the five local (in-box) LiDAR corruptions.

Re-implements thu-ml/3D_Corruptions_AD ``LiDAR_corruptions.py`` + ``bbox_util.py``
(``moving_noise_bbox``, ``density_dec_bbox``, ``cutout_bbox``, ``gaussian_noise_bbox``,
``uniform_noise_bbox``, ``impulse_noise_bbox``) with the **intended** behaviour: the reference's
dispatch called every local corruption with one argument too many and silently returned the clean
cloud; here each really changes the in-box points (docs/reference-implementations.md,
'Object-level corruptions: the intended behaviour'). Deviations common to all entries:

* Boxes are geometric-centre ``Boxes3D`` (the MMDet3D path used bottom-centre z as if it were the
  centre; same page, 'Object-level corruptions: geometric-centre boxes') and the in-box test is one
  vectorized ``points_in_boxes`` over all boxes.
* All boxes are corrupted at once, each point at most once (by the first box containing it); the
  reference went box by box and rebuilt the cloud as ``concat(inside', outside)``, which reordered
  the points. Here the point order is preserved.
* Noise touches x, y, z and intensity only (see ``bfr.corrupt.lidar``), and cluster distances use
  x, y, z only (the reference also mixed in the intensity; same page, 'Cutout: cluster distances on
  x, y, z').
* Boxes are not changed: these corruptions degrade an object's points, not where the object is.

The registered entries built from these primitives are in :mod:`bfr.corrupt.entries.objects`.
"""
from __future__ import annotations

import numpy as np

from bfr.corrupt.camera import convex_hull_mask, horizontal_motion_blur, moving_object_image
from bfr.corrupt.frames import project
from bfr.corrupt.lidar import add_noise, forward_axis, in_box_index, with_points
from bfr.data.calib import NuScenesCalib
from bfr.data.frame import Frame


def rank_in_group(group: np.ndarray, key: np.ndarray) -> np.ndarray:
    """(n,) rank of each element by ascending ``key`` among the elements of the same ``group``."""
    order = np.lexsort((key, group))
    sorted_group = group[order]
    rank = np.empty(len(group), dtype=np.int64)
    rank[order] = np.arange(len(group)) - np.searchsorted(sorted_group, sorted_group, side="left")
    return rank


def in_box_rows(frame: Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """-> (rows (n,) of in-box points, their box index (n,), per-box in-box counts (M,))."""
    box = in_box_index(frame.points, frame.boxes)
    rows = np.flatnonzero(box >= 0)
    n_boxes = 0 if frame.boxes is None else len(frame.boxes)
    return rows, box[rows], np.bincount(box[rows], minlength=n_boxes)


def moving_object_points(frame: Frame, shift: float) -> Frame:
    """Smear each object's points along the forward axis: with f_min / f_max the in-box extent
    along that axis and third = (f_max - f_min) / 3, points with f_min < f <= f_min + third move by
    shift / 2, points beyond by ``shift``, the point(s) at f_min stay (``bbox_util.moving_object``)."""
    rows, box, _ = in_box_rows(frame)
    if len(rows) == 0:
        return with_points(frame, frame.points)
    axis = 0 if forward_axis(frame) == "x" else 1
    f = frame.points[rows, axis].astype(np.float64)
    f_min = np.full(len(frame.boxes), np.inf)
    f_max = np.full(len(frame.boxes), -np.inf)
    np.minimum.at(f_min, box, f)
    np.maximum.at(f_max, box, f)
    third = (f_max - f_min)[box] / 3.0
    start = f_min[box]
    step = np.where(f > start + third, shift, np.where(f > start, shift / 2.0, 0.0))
    noise = np.zeros((len(rows), axis + 1))
    noise[:, axis] = step
    return with_points(frame, add_noise(frame.points, rows, noise))


def has_objects_to_project(frame: Frame, name: str) -> bool:
    """True when ``frame`` has images and boxes; images and boxes without a calibration to project
    the boxes are an error (the camera half would otherwise silently do nothing)."""
    if frame.boxes is None or len(frame.boxes) == 0 or not frame.images:
        return False
    if frame.calib is None:
        raise ValueError(f"frame {frame.frame_id}: {name} needs frame.calib to project the boxes into the images")
    return True


def moving_object_images(frame: Frame, extent: float) -> dict[str, np.ndarray]:
    """Blur each camera inside the union of the boxes' projected convex hulls (corners with depth > 0).

    Front / back cameras: zoom blur about the image centre (``ImageBBoxMotionBlurFrontBack``); side
    cameras (names with LEFT / RIGHT, nuScenes): horizontal line blur of int(c * W / 2) px inside
    the mask (``ImageBBoxMotionBlurLeftRight``).
    """
    images = dict(frame.images)
    if not has_objects_to_project(frame, "moving_object"):
        return images
    corners = frame.boxes.corners().reshape(-1, 3)
    for cam, img in frame.images.items():
        if isinstance(frame.calib, NuScenesCalib) and cam not in frame.calib.cameras:
            continue
        uv, depth = project(frame, cam, corners)
        mask = convex_hull_mask(uv.reshape(-1, 8, 2), (depth > 0).reshape(-1, 8), img.shape[:2])
        if "LEFT" in cam.upper() or "RIGHT" in cam.upper():
            images[cam] = np.where(mask[:, :, None], horizontal_motion_blur(img, int(extent * img.shape[1] / 2)), img)
        else:
            images[cam] = moving_object_image(img, mask, extent)
    return images
