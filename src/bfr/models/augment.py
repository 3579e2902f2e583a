"""Global 3D augmentations for host training (flip, rotation around z, scaling; SECOND, Yan et
al. 2018; PointPillars §3.3), applied consistently to points and boxes.

The camera image and calibration are left untouched: the applied 4x4 LiDAR-frame transform ``A``
is recorded (composed) in ``frame.meta["lidar_aug"]`` and the host projects an augmented point p
with ``lidar2img @ A^-1``, so every point still samples the image where it really was (mmdet3d's
``point_sample`` undoes flip / rotation / scale the same way). Flipping therefore needs no image
flip: it mirrors the LiDAR scene only.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from bfr.data.boxes import Boxes3D, wrap_angle
from bfr.data.frame import Frame


@dataclasses.dataclass(frozen=True)
class GlobalAugment:
    """Random flip across the x axis (y -> -y), rotation by U(-rot, rot) around z and scaling by
    U(scale) (defaults: OpenPCDet's KITTI ``random_world_*`` ranges narrowed to ±pi/8 so that
    rotated scenes stay mostly inside the camera's view)."""

    flip: bool = True
    rotation: float = np.pi / 8
    scale: tuple[float, float] = (0.95, 1.05)

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        flip = self.flip and rng.random() < 0.5
        angle = rng.uniform(-self.rotation, self.rotation)
        s = rng.uniform(*self.scale)
        return transform_frame(frame, flip, angle, s)


def transform_matrix(flip: bool, angle: float, scale: float) -> np.ndarray:
    """(4, 4) LiDAR-frame transform: flip y, then rotate by ``angle`` around z, then scale."""
    f = np.diag([1.0, -1.0 if flip else 1.0, 1.0, 1.0])
    c, s = np.cos(angle), np.sin(angle)
    r = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    return np.diag([scale, scale, scale, 1.0]) @ r @ f


def transform_frame(frame: Frame, flip: bool, angle: float, scale: float) -> Frame:
    """The frame with points, boxes and box velocities (``labels["velocity"]`` (M, 2), nuScenes) transformed
    and ``meta["lidar_aug"]`` updated."""
    mat = transform_matrix(flip, angle, scale)
    points = frame.points.copy()
    points[:, :3] = (points[:, :3].astype(np.float64) @ mat[:3, :3].T).astype(np.float32)
    boxes = frame.boxes
    if boxes is not None:
        b = np.asarray(boxes, dtype=np.float64).copy()
        b[:, :3] = b[:, :3] @ mat[:3, :3].T
        b[:, 3:6] *= scale
        yaw = -b[:, 6] if flip else b[:, 6]
        b[:, 6] = wrap_angle(yaw + angle)
        boxes = Boxes3D(b)
    labels = frame.labels
    if isinstance(labels, dict) and "velocity" in labels:
        labels = {**labels, "velocity": np.asarray(labels["velocity"], dtype=np.float64) @ mat[:2, :2].T}
    meta = dict(frame.meta)
    meta["lidar_aug"] = mat @ np.asarray(frame.meta.get("lidar_aug", np.eye(4)))
    return frame.replace(points=points, boxes=boxes, labels=labels, meta=meta)
