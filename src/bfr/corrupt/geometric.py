"""Geometric object corruptions (shear, scale, rotation) and spatial misalignment: the ``kitti-c-extra`` suite.

Re-implements ``specs/corruptions.md`` §2.22 (thu-ml/3D_Corruptions_AD ``bbox_util.py``
``shear`` / ``scale`` / ``rotation``) and §2.23 (``spatial_alignment_noise``).

Object transforms work in each box's "max-2" frame: subtract the centre, divide by max(l, w, h) / 2,
rotate by -yaw; apply a per-box 3x3 map (row vectors, ``q = p A``) plus offset; map back. All boxes
at once (vectorized), each point by the first box containing it, point order preserved, any number
of channels (the reference's ``reshape(-1, 1)`` only worked for C = 4). The GT boxes follow the
objects: rotation adds its angle to the yaw, scale scales the chosen box dimension (and moves the
centre so the bottom stays put when z is scaled), shear leaves the box as is (its final clamp puts
the points back inside the box). Boxes are transformed whether or not they contain points.

**Not implemented:** the camera half of shear / scale / rotation (``ImageBBoxOperation``, a
thin-plate-spline warp of each object's image patch, spec §2.22), so these entries are LiDAR-only;
the reference drew independent parameters for the two modalities anyway.
"""
from __future__ import annotations

import numpy as np

from bfr.corrupt.lidar import in_box_index, with_points
from bfr.corrupt.registry import register
from bfr.data.boxes import Boxes3D, wrap_angle
from bfr.data.calib import KittiCalib, NuScenesCalib
from bfr.data.frame import Frame

_BBOX_UTIL = "thu-ml/3D_Corruptions_AD bbox_util.py"
_SUITE = ("kitti-c-extra",)


def _random_sign(rng: np.random.Generator, shape) -> np.ndarray:
    return rng.choice(np.array([-1.0, 1.0]), size=shape)


def transform_objects(
    frame: Frame, maps: np.ndarray, offsets: np.ndarray, clamp: bool, boxes: np.ndarray
) -> Frame:
    """Apply per-box maps in the max-2 frame to the in-box points and set the boxes to ``boxes``.

    ``maps`` (M, 3, 3) row-vector maps, ``offsets`` (M, 3) added after the map (normalised units),
    ``clamp``: divide each axis whose max |coordinate| exceeds the normalised half extent
    (dim / max dim) by the excess ratio (the shear clamp), ``boxes`` (M, 7) the new GT boxes.
    """
    gt = frame.boxes.tensor.astype(np.float64)
    box = in_box_index(frame.points, frame.boxes)
    rows = np.flatnonzero(box >= 0)
    out = frame.points.copy()
    if len(rows):
        b = box[rows]
        half = gt[:, 3:6].max(axis=1) / 2.0  # (M,)
        cos, sin = np.cos(gt[:, 6])[b], np.sin(gt[:, 6])[b]
        s = (frame.points[rows, :3].astype(np.float64) - gt[b, :3]) / half[b, None]
        local = np.stack([s[:, 0] * cos + s[:, 1] * sin, s[:, 1] * cos - s[:, 0] * sin, s[:, 2]], axis=1)
        q = np.einsum("ni,nij->nj", local, maps[b]) + offsets[b]
        if clamp:
            limit = gt[:, 3:6] / (2.0 * half[:, None])  # (M, 3) normalised half extents
            reach = np.zeros_like(limit)
            np.maximum.at(reach, b, np.abs(q))
            q /= np.where(reach > limit, reach / limit, 1.0)[b]
        world = np.stack([q[:, 0] * cos - q[:, 1] * sin, q[:, 0] * sin + q[:, 1] * cos, q[:, 2]], axis=1)
        out[rows, :3] = world * half[b, None] + gt[b, :3]
    return with_points(frame, out).replace(boxes=Boxes3D(boxes))


def object_transform(frame: Frame, draw, c: float, rng: np.random.Generator) -> Frame:
    """Run ``draw(rng, c, boxes (M, 7) float64) -> (maps, offsets, clamp, new boxes)`` and apply it
    with ``transform_objects``; a frame without boxes comes back unchanged."""
    if frame.boxes is None or len(frame.boxes) == 0:
        return with_points(frame, frame.points)
    return transform_objects(frame, *draw(rng, c, frame.boxes.tensor.astype(np.float64)))


def shear_maps(rng: np.random.Generator, c: float, gt: np.ndarray):
    """M = [[1, 0, b], [d, 1, e], [f, 0, 1]] per box, b, d, e, f ~ +-U(c - 0.05, c + 0.05); clamp; same boxes."""
    m = len(gt)
    coef = rng.uniform(c - 0.05, c + 0.05, size=(m, 4)) * _random_sign(rng, (m, 4))
    maps = np.tile(np.eye(3), (m, 1, 1))
    maps[:, 0, 2], maps[:, 1, 0], maps[:, 1, 2], maps[:, 2, 0] = coef.T
    return maps, np.zeros((m, 3)), True, gt


def scale_maps(rng: np.random.Generator, c: float, gt: np.ndarray):
    """One random axis per box scaled by 1 +- c; a z scaling keeps the bottom fixed (offset
    (zs - 1) h / max dim); the boxes' dims (and centre z) follow."""
    m = len(gt)
    axis = rng.integers(0, 3, size=m)
    factors = np.ones((m, 3))
    factors[np.arange(m), axis] = 1.0 + c * _random_sign(rng, m)
    zs = factors[:, 2]
    offsets = np.zeros((m, 3))
    offsets[:, 2] = (zs - 1.0) * gt[:, 5] / gt[:, 3:6].max(axis=1)
    boxes = gt.copy()
    boxes[:, 3:6] *= factors
    boxes[:, 2] += (zs - 1.0) * gt[:, 5] / 2.0
    return np.einsum("mi,ij->mij", factors, np.eye(3)), offsets, False, boxes


def rotation_maps(rng: np.random.Generator, c: float, gt: np.ndarray):
    """A yaw rotation per box by +-U(c - 1, c + 1) degrees; the box yaw turns with it."""
    m = len(gt)
    beta = np.radians(rng.uniform(c - 1, c + 1, size=m) * _random_sign(rng, m))
    maps = np.tile(np.eye(3), (m, 1, 1))
    maps[:, 0, 0], maps[:, 0, 1], maps[:, 1, 0], maps[:, 1, 1] = np.cos(beta), np.sin(beta), -np.sin(beta), np.cos(beta)
    boxes = gt.copy()
    boxes[:, 6] = wrap_angle(boxes[:, 6] + beta)
    return maps, np.zeros((m, 3)), False, boxes  # maps = R^T: q = p R^T


SHEAR = {s: c for s, c in enumerate([0.05, 0.10, 0.15, 0.20, 0.25], start=1)}
SCALE = {s: c for s, c in enumerate([0.04, 0.08, 0.12, 0.16, 0.20], start=1)}
ROTATION_DEG = {s: c for s, c in enumerate([1, 3, 5, 7, 9], start=1)}


@register(
    "shear",
    modality="lidar",
    suites=_SUITE,
    severities={s: {"c": c, "coefficients": f"+-U({c - 0.05:.2f}, {c + 0.05:.2f})"} for s, c in SHEAR.items()},
    reference=f"{_BBOX_UTIL}::shear via LiDAR_corruptions.py::shear_bbox (spec §2.22)",
)
def shear(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Shear each object: ``q = p M``, M = [[1, 0, b], [d, 1, e], [f, 0, 1]], b, d, e, f each
    ``U(c - 0.05, c + 0.05)`` with a random sign, then clamp back into the box; the box is unchanged."""
    return object_transform(frame, shear_maps, SHEAR[severity], rng)


@register(
    "scale",
    modality="lidar",
    suites=_SUITE,
    severities={s: {"c": c, "factor": f"1 +- {c}", "axes": "one random axis"} for s, c in SCALE.items()},
    reference=f"{_BBOX_UTIL}::scale via LiDAR_corruptions.py::scale_bbox (spec §2.22)",
)
def scale(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Scale each object along one random box axis by ``1 +- c`` (c = 0.04 ... 0.20); scaling the
    height keeps the bottom fixed. The box dimension (and, for height, its centre z) follows."""
    return object_transform(frame, scale_maps, SCALE[severity], rng)


@register(
    "rotation",
    modality="lidar",
    suites=_SUITE,
    severities={s: {"c_deg": c, "angle_deg": f"+-U({c - 1}, {c + 1})"} for s, c in ROTATION_DEG.items()},
    reference=f"{_BBOX_UTIL}::rotation via LiDAR_corruptions.py::rotation_bbox (spec §2.22)",
)
def rotation(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Rotate each object about its vertical axis by ``+-U(c - 1, c + 1)`` degrees (c = 1 ... 9);
    the box yaw turns by the same angle."""
    return object_transform(frame, rotation_maps, ROTATION_DEG[severity], rng)


# ----- spatial misalignment (spec §2.23) ----------------------------------------------------------

MISALIGNMENT = {s: {"sigma_t": 2 * t, "sigma_r": 2 * r} for s, (t, r) in enumerate(
    [(0.02, 0.002), (0.04, 0.004), (0.06, 0.006), (0.08, 0.008), (0.10, 0.010)], start=1)}


def perturb_pose(pose: np.ndarray, sigma_t: float, sigma_r: float, rng: np.random.Generator) -> np.ndarray:
    """A copy of a (3, 4) or (4, 4) rigid pose with N(0, sigma_r^2) added to each of the 9 rotation
    entries (not re-orthonormalised, as the reference) and N(0, sigma_t^2) to the 3 translations."""
    out = np.array(pose, dtype=np.float64, copy=True)
    out[:3, :3] += rng.normal(0.0, sigma_r, size=(3, 3))
    out[:3, 3] += rng.normal(0.0, sigma_t, size=3)
    return out


@register(
    "spatial_misalignment",
    modality="calibration",
    suites=_SUITE,
    severities=MISALIGNMENT,
    reference="thu-ml/3D_Corruptions_AD LiDAR_corruptions.py::spatial_alignment_noise (spec §2.23)",
)
def spatial_misalignment(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Spatial misalignment: Gaussian noise on the LiDAR -> camera extrinsic, sigma_t = 0.04 ... 0.20 m
    on the translation, sigma_R = 0.004 ... 0.020 on each rotation-matrix entry.

    **[AMBIG] resolved as the spec recommends:** the noise goes on the extrinsic (KITTI
    ``Tr_velo_to_cam``; nuScenes each camera's ``lidar2cam``, cameras in sorted order, independent
    draws), not on the pixel-unit ``lidar2img`` the MMDet3D reference perturbed. Points and images
    are untouched; only ``frame.calib`` changes.
    """
    params = MISALIGNMENT[severity]
    calib = frame.calib
    if isinstance(calib, KittiCalib):
        noisy = perturb_pose(calib.Tr_velo_to_cam, params["sigma_t"], params["sigma_r"], rng)
        return frame.replace(calib=calib.replace(Tr_velo_to_cam=noisy))
    if isinstance(calib, NuScenesCalib):
        cameras = {
            name: type(cam)(cam2img=cam.cam2img, cam2ego=cam.cam2ego,
                            lidar2cam=perturb_pose(cam.lidar2cam, params["sigma_t"], params["sigma_r"], rng))
            for name, cam in sorted(calib.cameras.items())
        }
        return frame.replace(calib=NuScenesCalib(lidar2ego=calib.lidar2ego, ego2global=calib.ego2global, cameras=cameras))
    raise ValueError(
        f"frame {frame.frame_id}: spatial_misalignment needs a KittiCalib or NuScenesCalib in frame.calib, "
        f"got {type(calib).__name__}"
    )
