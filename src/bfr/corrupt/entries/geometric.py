"""Registered ``kitti-c-extra`` entries: object shear, scale, rotation and spatial misalignment
(thu-ml/3D_Corruptions_AD), built from the primitives of :mod:`bfr.corrupt.geometric`."""
from __future__ import annotations

import numpy as np

from bfr.corrupt.frames import split_rng
from bfr.corrupt.geometric import (
    _random_sign,
    object_transform,
    perturb_pose,
    rotation_maps,
    scale_maps,
    shear_maps,
    shear_matrices,
    warp_objects,
    yaw_matrices,
)
from bfr.corrupt.registry import register
from bfr.data.calib import KittiCalib, NuScenesCalib
from bfr.data.frame import Frame


_BBOX_UTIL = "thu-ml/3D_Corruptions_AD bbox_util.py"
_SUITE = ("kitti-c-extra",)


SHEAR = {s: c for s, c in enumerate([0.05, 0.10, 0.15, 0.20, 0.25], start=1)}
SCALE = {s: c for s, c in enumerate([0.04, 0.08, 0.12, 0.16, 0.20], start=1)}
ROTATION_DEG = {s: c for s, c in enumerate([1, 3, 5, 7, 9], start=1)}
#: Camera-side magnitudes (3D_Corruptions_AD MMDet3D ``test_time_aug.py``, ``CorruptionMethods``).
CAMERA_SCALE = {s: c for s, c in enumerate([0.1, 0.2, 0.3, 0.4, 0.5], start=1)}
CAMERA_ROTATION_DEG = {s: c for s, c in enumerate([4, 8, 12, 16, 20], start=1)}


def _both(frame: Frame, draw, c: float, camera_transforms, rng: np.random.Generator) -> Frame:
    """LiDAR half (``object_transform`` with ``draw``) and camera half (``warp_objects`` with
    ``camera_transforms(camera_rng, m) -> (m, 3, 3)``), on independent streams of ``rng``."""
    lidar_rng, camera_rng = split_rng(rng)
    out = object_transform(frame, draw, c, lidar_rng)
    if frame.boxes is None or len(frame.boxes) == 0:
        return out
    return out.replace(images=warp_objects(frame, camera_transforms(camera_rng, len(frame.boxes))))


@register(
    "shear",
    modality="both",
    suites=_SUITE,
    severities={s: {"c": c, "coefficients": f"+-U({c - 0.05:.2f}, {c + 0.05:.2f})"} for s, c in SHEAR.items()},
    reference=f"{_BBOX_UTIL}::shear via LiDAR_corruptions.py::shear_bbox"
    " + Camera_corruptions.py::ImageBBoxOperation",
)
def shear(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Shear each object: ``q = p M``, M = [[1, 0, b], [d, 1, e], [f, 0, 1]], b, d, e, f each
    ``U(c - 0.05, c + 0.05)`` with a random sign; LiDAR: then clamped back into the box (the box is
    unchanged); camera: the same law, drawn separately, applied to the box corners (TPS warp)."""
    c = SHEAR[severity]
    return _both(frame, shear_maps, c, lambda g, m: shear_matrices(g, c, m), rng)


@register(
    "scale",
    modality="both",
    suites=_SUITE,
    severities={s: {"c": c, "factor": f"1 +- {c}", "axes": "one random axis",
                    "camera_c": CAMERA_SCALE[s], "camera_axes": "all three"} for s, c in SCALE.items()},
    reference=f"{_BBOX_UTIL}::scale via LiDAR_corruptions.py::scale_bbox"
    " + Camera_corruptions.py::ImageBBoxOperation",
)
def scale(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """LiDAR: scale each object along one random box axis by ``1 +- c`` (c = 0.04 ... 0.20); scaling the
    height keeps the bottom fixed; the box dimension (and, for height, its centre z) follows.
    Camera: isotropic ``1 +- c'`` (c' = 0.1 ... 0.5) about the box centre (TPS warp)."""
    c_cam = CAMERA_SCALE[severity]

    def camera(g: np.random.Generator, m: int) -> np.ndarray:
        return (1.0 + c_cam * _random_sign(g, m))[:, None, None] * np.eye(3)

    return _both(frame, scale_maps, SCALE[severity], camera, rng)


@register(
    "rotation",
    modality="both",
    suites=_SUITE,
    severities={s: {"c_deg": c, "angle_deg": f"+-U({c - 1}, {c + 1})", "camera_c_deg": CAMERA_ROTATION_DEG[s],
                    "camera_angle_deg": f"+-U({CAMERA_ROTATION_DEG[s] - 2}, {CAMERA_ROTATION_DEG[s] + 2})"}
                for s, c in ROTATION_DEG.items()},
    reference=f"{_BBOX_UTIL}::rotation via LiDAR_corruptions.py::rotation_bbox"
    " + Camera_corruptions.py::ImageBBoxOperation",
)
def rotation(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """LiDAR: rotate each object about its vertical axis by ``+-U(c - 1, c + 1)`` degrees (c = 1 ... 9);
    the box yaw turns by the same angle. Camera: ``+-U(c' - 2, c' + 2)`` degrees, c' = 4 ... 20 (TPS warp)."""
    c_cam = CAMERA_ROTATION_DEG[severity]
    return _both(frame, rotation_maps, ROTATION_DEG[severity], lambda g, m: yaw_matrices(g, c_cam, 2.0, m)[1], rng)


# ----- spatial misalignment (LiDAR_corruptions.py::spatial_alignment_noise) ---------------------

MISALIGNMENT = {s: {"sigma_t": 2 * t, "sigma_r": 2 * r} for s, (t, r) in enumerate(
    [(0.02, 0.002), (0.04, 0.004), (0.06, 0.006), (0.08, 0.008), (0.10, 0.010)], start=1)}


@register(
    "spatial_misalignment",
    modality="calibration",
    suites=_SUITE,
    severities=MISALIGNMENT,
    reference="thu-ml/3D_Corruptions_AD LiDAR_corruptions.py::spatial_alignment_noise",
)
def spatial_misalignment(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Spatial misalignment: Gaussian noise on the LiDAR -> camera extrinsic, sigma_t = 0.04 ... 0.20 m
    on the translation, sigma_R = 0.004 ... 0.020 on each rotation-matrix entry.

    **Deviation** (docs/reference-implementations.md, 'Spatial misalignment: noise on the
    extrinsic'): the noise goes on the extrinsic (KITTI ``Tr_velo_to_cam``; nuScenes each camera's
    ``lidar2cam``, cameras in sorted order, independent draws), not on the pixel-unit ``lidar2img``
    the MMDet3D reference perturbed. Points and images are untouched; only ``frame.calib`` changes.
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
        return frame.replace(calib=NuScenesCalib(lidar2ego=calib.lidar2ego, ego2global=calib.ego2global,
                                                 cameras=cameras))
    raise ValueError(
        f"frame {frame.frame_id}: spatial_misalignment needs a KittiCalib or NuScenesCalib in frame.calib, "
        f"got {type(calib).__name__}"
    )
