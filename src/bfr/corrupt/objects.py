"""Object-level corruptions (KITTI-C): moving object and the five local (in-box) LiDAR corruptions.

Re-implements ``specs/corruptions.md`` §2.14 and §2.16-2.21 (thu-ml/3D_Corruptions_AD
``LiDAR_corruptions.py`` + ``bbox_util.py``) with the **intended** behaviour: the reference's
dispatch called every local corruption with one argument too many and silently returned the clean
cloud (spec §2.16 [BUG] arity); here each really changes the in-box points. Deviations common to
all entries:

* Boxes are geometric-centre ``Boxes3D`` (the MMDet3D path used bottom-centre z as if it were the
  centre, [BUG] z-origin) and the in-box test is one vectorized ``points_in_boxes`` over all boxes.
* All boxes are corrupted at once, each point at most once (by the first box containing it); the
  reference went box by box and rebuilt the cloud as ``concat(inside', outside)``, which reordered
  the points. Here the point order is preserved.
* Noise touches x, y, z and intensity only (see ``bfr.corrupt.lidar``), and cluster distances use
  x, y, z only (the reference also mixed in the intensity).
* Boxes are not changed: these corruptions degrade an object's points, not where the object is.
"""
from __future__ import annotations

import numpy as np

from bfr.corrupt.camera import convex_hull_mask, horizontal_motion_blur, moving_object_image
from bfr.corrupt.frames import project
from bfr.corrupt.lidar import (
    IMPULSE_DIVISOR,
    NOISE_SCALE,
    add_noise,
    forward_axis,
    gaussian_offsets,
    impulse_offsets,
    in_box_index,
    jitter,
    noted,
    uniform_offsets,
    with_points,
)
from bfr.corrupt.registry import register
from bfr.data.calib import NuScenesCalib
from bfr.data.frame import Frame

_BBOX_UTIL = "thu-ml/3D_Corruptions_AD LiDAR_corruptions.py + bbox_util.py"

#: Deviations from the reference shared by the object-level entries (appended to their docstrings).
DEVIATIONS = (
    "**Deviations from the reference** (spec §2.16): implements the intended behaviour (the reference's "
    "dispatch passed one argument too many and silently returned the clean cloud, [BUG] arity); "
    "geometric-centre boxes ([BUG] z-origin of the MMDet3D path); all boxes in one vectorized pass, each "
    "point corrupted at most once (by its first box), point order preserved (the reference rebuilt the "
    "cloud as inside + outside per box); noise on x, y, z, intensity only and cluster distances on x, y, z "
    "only (the reference used every channel); the input is never modified."
)

_SUITES = ("kitti-c", "nuscenes-c")


def rank_in_group(group: np.ndarray, key: np.ndarray) -> np.ndarray:
    """(n,) rank of each element by ascending ``key`` among the elements of the same ``group``."""
    order = np.lexsort((key, group))
    sorted_group = group[order]
    rank = np.empty(len(group), dtype=np.int64)
    rank[order] = np.arange(len(group)) - np.searchsorted(sorted_group, sorted_group, side="left")
    return rank


def _in_box(frame: Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """-> (rows (n,) of in-box points, their box index (n,), per-box in-box counts (M,))."""
    box = in_box_index(frame.points, frame.boxes)
    rows = np.flatnonzero(box >= 0)
    n_boxes = 0 if frame.boxes is None else len(frame.boxes)
    return rows, box[rows], np.bincount(box[rows], minlength=n_boxes)


def _drop_rows(frame: Frame, rows: np.ndarray) -> Frame:
    keep = np.ones(len(frame.points), dtype=bool)
    keep[rows] = False
    return with_points(frame, frame.points[keep])


# ----- moving object (spec §2.14) -----------------------------------------------------------------

MOVING = {s: {"shift_m": c, "zoom_extent": z} for s, (c, z) in enumerate(
    [(0.2, 0.02), (0.4, 0.04), (0.6, 0.06), (0.8, 0.08), (1.0, 0.10)], start=1)}


def moving_object_points(frame: Frame, shift: float) -> Frame:
    """Smear each object's points along the forward axis: with f_min / f_max the in-box extent
    along that axis and third = (f_max - f_min) / 3, points with f_min < f <= f_min + third move by
    shift / 2, points beyond by ``shift``, the point(s) at f_min stay (``bbox_util.moving_object``)."""
    rows, box, _ = _in_box(frame)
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
    the mask (``ImageBBoxMotionBlurLeftRight``), spec §2.14.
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


@register(
    "moving_object",
    modality="both",
    suites=_SUITES,
    severities=MOVING,
    reference=f"{_BBOX_UTIL}::moving_noise_bbox + Camera_corruptions.py::ImageBBoxMotionBlurFrontBack (spec §2.14)",
)
@noted(DEVIATIONS)
def moving_object(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Moving object: LiDAR points of every GT box smeared forward by up to c = 0.2 ... 1.0 m
    (``moving_object_points``), and the image blurred inside the boxes' projections with zoom
    extent 0.02 ... 0.10 (``moving_object_images``). Deterministic (the generator is unused).

    **Deviations:** the smear is along ``meta["forward_axis"]`` (the reference always used LiDAR x,
    which is sideways on nuScenes); [BUG] ``astype(np.int)`` of the reference hull code is moot.
    """
    params = MOVING[severity]
    moved = moving_object_points(frame, params["shift_m"])
    return moved.replace(images=moving_object_images(frame, params["zoom_extent"]))


# ----- local corruptions (spec §2.17-2.21) --------------------------------------------------------

LOCAL_DENSITY = {s: f for s, f in enumerate([0.1, 0.2, 0.3, 0.4, 0.5], start=1)}
LOCAL_CUTOUT = {s: f for s, f in enumerate([0.3, 0.4, 0.5, 0.6, 0.7], start=1)}


@register(
    "local_density",
    modality="lidar",
    suites=_SUITES,
    severities={s: {"removed_fraction": f} for s, f in LOCAL_DENSITY.items()},
    reference=f"{_BBOX_UTIL}::density_dec_bbox (spec §2.17)",
)
@noted(DEVIATIONS)
def local_density(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Local density decrease: in each box with n points, delete ``int(n f)`` random ones (f = 10-50 %)."""
    rows, box, count = _in_box(frame)
    rank = rank_in_group(box, rng.random(len(rows)))
    return _drop_rows(frame, rows[rank < np.floor(count * LOCAL_DENSITY[severity])[box]])


@register(
    "local_cutout",
    modality="lidar",
    suites=_SUITES,
    severities={s: {"removed_fraction": f} for s, f in LOCAL_CUTOUT.items()},
    reference=f"{_BBOX_UTIL}::cutout_bbox (spec §2.18)",
)
@noted(DEVIATIONS)
def local_cutout(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Local cutout: in each box with n points, pick a random in-box point and delete its
    ``int(n f)`` nearest in-box points (itself included), f = 30-70 %: one hole per object."""
    rows, box, count = _in_box(frame)
    seed_of_box = np.zeros(len(count), dtype=np.int64)
    is_seed = rank_in_group(box, rng.random(len(rows))) == 0
    seed_of_box[box[is_seed]] = rows[is_seed]
    xyz = frame.points[:, :3].astype(np.float64)
    dist = np.sum((xyz[rows] - xyz[seed_of_box[box]]) ** 2, axis=1)
    rank = rank_in_group(box, dist)
    return _drop_rows(frame, rows[rank < np.floor(count * LOCAL_CUTOUT[severity])[box]])


@register(
    "local_gaussian",
    modality="lidar",
    suites=_SUITES,
    severities={s: {"sigma": v} for s, v in NOISE_SCALE.items()},
    reference=f"{_BBOX_UTIL}::gaussian_noise_bbox (spec §2.19)",
)
@noted(DEVIATIONS)
def local_gaussian(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Local Gaussian: N(0, sigma^2), sigma = 0.02 ... 0.10, on x, y, z, intensity of in-box points."""
    return jitter(frame, _in_box(frame)[0], gaussian_offsets, NOISE_SCALE[severity], rng)


@register(
    "local_uniform",
    modality="lidar",
    suites=_SUITES,
    severities={s: {"half_width": v} for s, v in NOISE_SCALE.items()},
    reference=f"{_BBOX_UTIL}::uniform_noise_bbox (spec §2.20)",
)
@noted(DEVIATIONS)
def local_uniform(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Local uniform: U(-c, c), c = 0.02 ... 0.10, on x, y, z, intensity of in-box points."""
    return jitter(frame, _in_box(frame)[0], uniform_offsets, NOISE_SCALE[severity], rng)


@register(
    "local_impulse",
    modality="lidar",
    suites=_SUITES,
    severities={s: {"count": f"n//{d}", "magnitude": 0.1} for s, d in IMPULSE_DIVISOR.items()},
    reference=f"{_BBOX_UTIL}::impulse_noise_bbox (spec §2.21)",
)
@noted(DEVIATIONS)
def local_impulse(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Local impulse: in each box with n points, ``n // d`` random ones (d = 30 ... 10) get +-0.1
    (independent sign per channel) on x, y, z and intensity."""
    rows, box, count = _in_box(frame)
    rank = rank_in_group(box, rng.random(len(rows)))
    return jitter(frame, rows[rank < (count // IMPULSE_DIVISOR[severity])[box]], impulse_offsets, 0.1, rng)
