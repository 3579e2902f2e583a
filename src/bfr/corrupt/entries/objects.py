"""Registered KITTI-C object-level entries: moving object and the five local (in-box) LiDAR corruptions
(thu-ml/3D_Corruptions_AD ``LiDAR_corruptions.py`` + ``bbox_util.py``), built from the primitives of
:mod:`bfr.corrupt.objects` (whose deviations they share)."""
from __future__ import annotations

import numpy as np

from bfr.corrupt.entries.lidar import IMPULSE_DIVISOR, NOISE_SCALE, noted
from bfr.corrupt.lidar import gaussian_offsets, impulse_offsets, jitter, uniform_offsets, with_points
from bfr.corrupt.objects import in_box_rows, moving_object_images, moving_object_points, rank_in_group
from bfr.corrupt.registry import register
from bfr.data.frame import Frame


_BBOX_UTIL = "thu-ml/3D_Corruptions_AD LiDAR_corruptions.py + bbox_util.py"

#: Deviations from the reference shared by the object-level entries (appended to their docstrings).
DEVIATIONS = (
    "**Deviations from the reference** (docs/reference-implementations.md, 'Object-level corruptions: "
    "the intended behaviour', 'Object-level corruptions: geometric-centre boxes'): implements the intended "
    "behaviour (the reference's dispatch passed one argument too many and silently returned the clean "
    "cloud); geometric-centre boxes (the MMDet3D path took the bottom-centre z for the centre); all "
    "boxes in one vectorized pass, each point corrupted at most once (by its first box), point order "
    "preserved (the reference rebuilt the cloud as inside + outside per box); noise on x, y, z, intensity "
    "only and cluster distances on x, y, z only (the reference used every channel); the input is never "
    "modified."
)

_SUITES = ("kitti-c", "nuscenes-c")


def _drop_rows(frame: Frame, rows: np.ndarray) -> Frame:
    keep = np.ones(len(frame.points), dtype=bool)
    keep[rows] = False
    return with_points(frame, frame.points[keep])


# ----- moving object (moving_noise_bbox) ----------------------------------------------------------

MOVING = {s: {"shift_m": c, "zoom_extent": z} for s, (c, z) in enumerate(
    [(0.2, 0.02), (0.4, 0.04), (0.6, 0.06), (0.8, 0.08), (1.0, 0.10)], start=1)}


@register(
    "moving_object",
    modality="both",
    suites=_SUITES,
    severities=MOVING,
    reference=f"{_BBOX_UTIL}::moving_noise_bbox + Camera_corruptions.py::ImageBBoxMotionBlurFrontBack",
)
@noted(DEVIATIONS)
def moving_object(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Moving object: LiDAR points of every GT box smeared forward by up to c = 0.2 ... 1.0 m
    (``moving_object_points``), and the image blurred inside the boxes' projections with zoom
    extent 0.02 ... 0.10 (``moving_object_images``). Deterministic (the generator is unused).

    **Deviations:** the smear is along ``meta["forward_axis"]`` (the reference always used LiDAR x,
    which is sideways on nuScenes); the reference hull code's ``astype(np.int)``, which fails on
    numpy >= 1.24, has no counterpart here.
    """
    params = MOVING[severity]
    moved = moving_object_points(frame, params["shift_m"])
    return moved.replace(images=moving_object_images(frame, params["zoom_extent"]))


# ----- local corruptions (*_bbox) -----------------------------------------------------------------

LOCAL_DENSITY = {s: f for s, f in enumerate([0.1, 0.2, 0.3, 0.4, 0.5], start=1)}
LOCAL_CUTOUT = {s: f for s, f in enumerate([0.3, 0.4, 0.5, 0.6, 0.7], start=1)}


@register(
    "local_density",
    modality="lidar",
    suites=_SUITES,
    severities={s: {"removed_fraction": f} for s, f in LOCAL_DENSITY.items()},
    reference=f"{_BBOX_UTIL}::density_dec_bbox",
)
@noted(DEVIATIONS)
def local_density(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Local density decrease: in each box with n points, delete ``int(n f)`` random ones (f = 10-50 %)."""
    rows, box, count = in_box_rows(frame)
    rank = rank_in_group(box, rng.random(len(rows)))
    return _drop_rows(frame, rows[rank < np.floor(count * LOCAL_DENSITY[severity])[box]])


@register(
    "local_cutout",
    modality="lidar",
    suites=_SUITES,
    severities={s: {"removed_fraction": f} for s, f in LOCAL_CUTOUT.items()},
    reference=f"{_BBOX_UTIL}::cutout_bbox",
)
@noted(DEVIATIONS)
def local_cutout(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Local cutout: in each box with n points, pick a random in-box point and delete its
    ``int(n f)`` nearest in-box points (itself included), f = 30-70 %: one hole per object."""
    rows, box, count = in_box_rows(frame)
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
    reference=f"{_BBOX_UTIL}::gaussian_noise_bbox",
)
@noted(DEVIATIONS)
def local_gaussian(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Local Gaussian: N(0, sigma^2), sigma = 0.02 ... 0.10, on x, y, z, intensity of in-box points."""
    return jitter(frame, in_box_rows(frame)[0], gaussian_offsets, NOISE_SCALE[severity], rng)


@register(
    "local_uniform",
    modality="lidar",
    suites=_SUITES,
    severities={s: {"half_width": v} for s, v in NOISE_SCALE.items()},
    reference=f"{_BBOX_UTIL}::uniform_noise_bbox",
)
@noted(DEVIATIONS)
def local_uniform(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Local uniform: U(-c, c), c = 0.02 ... 0.10, on x, y, z, intensity of in-box points."""
    return jitter(frame, in_box_rows(frame)[0], uniform_offsets, NOISE_SCALE[severity], rng)


@register(
    "local_impulse",
    modality="lidar",
    suites=_SUITES,
    severities={s: {"count": f"n//{d}", "magnitude": 0.1} for s, d in IMPULSE_DIVISOR.items()},
    reference=f"{_BBOX_UTIL}::impulse_noise_bbox",
)
@noted(DEVIATIONS)
def local_impulse(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Local impulse: in each box with n points, ``n // d`` random ones (d = 30 ... 10) get +-0.1
    (independent sign per channel) on x, y, z and intensity."""
    rows, box, count = in_box_rows(frame)
    rank = rank_in_group(box, rng.random(len(rows)))
    return jitter(frame, rows[rank < (count // IMPULSE_DIVISOR[severity])[box]], impulse_offsets, 0.1, rng)
