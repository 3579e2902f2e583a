"""Frame-level helpers the corruption entries share: the intensity full scale, independent LiDAR
and camera streams of one entry's generator, the camera that faces forward, and LiDAR-to-image
projection with the frame's calibration."""
from __future__ import annotations

import numpy as np

from bfr.data.frame import Frame


def intensity_max(frame: Frame) -> float:
    """Full scale of the intensity channel: 255 for nuScenes, 1 for KITTI (and KITTI-format data)."""
    return 255.0 if frame.meta.get("dataset") == "nuscenes" else 1.0


def split_rng(rng: np.random.Generator) -> tuple[np.random.Generator, np.random.Generator]:
    """(lidar_rng, camera_rng): independent child streams of the entry's generator."""
    lidar_rng, camera_rng = rng.spawn(2)
    return lidar_rng, camera_rng


def front_camera(frame: Frame) -> str | None:
    """The forward camera (the one that gets the sun): ``CAM_FRONT`` (nuScenes), ``image_2`` (KITTI), else the first."""
    for name in ("CAM_FRONT", "image_2"):
        if name in frame.images:
            return name
    return min(frame.images) if frame.images else None


def project(frame: Frame, camera: str, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(uv (N, 2), depth (N,)) of LiDAR ``points`` in ``camera`` with the frame's calibration."""
    calib = frame.calib
    if hasattr(calib, "cameras"):  # nuScenes: one calibration per camera
        return calib.lidar_to_img(points, camera)
    return calib.lidar_to_img(points)
