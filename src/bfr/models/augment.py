"""Augmentations for host training: global 3D ones (flip, rotation around z, scaling; SECOND, Yan et
al. 2018; PointPillars §3.3), applied consistently to points and boxes, and a photometric distortion
of the camera images (:class:`PhotometricDistortion`).

The global augmentations leave the camera image and calibration untouched: the applied 4x4 LiDAR-frame transform ``A``
is recorded (composed) in ``frame.meta["lidar_aug"]`` and the host projects an augmented point p
with ``lidar2img @ A^-1``, so every point still samples the image where it really was (mmdet3d's
``point_sample`` undoes flip / rotation / scale the same way). Flipping therefore needs no image
flip: it mirrors the LiDAR scene only.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from matplotlib.colors import hsv_to_rgb, rgb_to_hsv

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


@dataclasses.dataclass(frozen=True)
class PhotometricDistortion:
    """Random brightness, contrast, saturation and hue of every camera image, the photometric distortion camera
    detectors train with (mmdet's ``PhotoMetricDistortion``, ``mmdet/datasets/transforms/transforms.py``; the
    multi-view form in PETR and BEVFormer, ``PhotoMetricDistortionMultiViewImage``), with mmdet's default ranges.
    Each step happens with probability ``p``: add U(-brightness, brightness) to every value; multiply by
    U(contrast), either before or after the colour steps (a fair coin); multiply the HSV saturation by
    U(saturation) and shift the hue by U(-hue, hue) degrees. Values are clipped to [0, 255] before the colour steps
    and at the end; mmdet's last step, a random channel swap, is left out. Points and labels are untouched.
    Scaling the saturation by s at a fixed value V = max(r, g, b) moves each channel c to V - s (V - c), which is
    how it is computed (no HSV round trip; a channel pushed below 0 is clipped)."""

    brightness: float = 32.0
    contrast: tuple[float, float] = (0.5, 1.5)
    saturation: tuple[float, float] = (0.5, 1.5)
    hue: float = 18.0
    p: float = 0.5

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        images = {name: self.distort(image, rng) for name, image in frame.images.items()}
        return dataclasses.replace(frame, images=images)

    def distort(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(H, W, 3) uint8 RGB -> the distorted (H, W, 3) uint8; draws the same numbers whatever the flags."""
        flags = rng.random(4) < self.p  # brightness, contrast, saturation, hue
        contrast_first = rng.random() < 0.5
        delta = rng.uniform(-self.brightness, self.brightness)
        alpha, sat = rng.uniform(*self.contrast), rng.uniform(*self.saturation)
        hue = rng.uniform(-self.hue, self.hue)
        x = image.astype(np.float32)
        if flags[0]:
            x += np.float32(delta)
        if flags[1] and contrast_first:
            x *= np.float32(alpha)
        if flags[2] or flags[3]:
            np.clip(x, 0, 255, out=x)
        if flags[2]:
            value = x.max(axis=2, keepdims=True)
            x = np.maximum(value - np.float32(sat) * (value - x), 0)
        if flags[3]:
            hsv = rgb_to_hsv(x / 255)
            hsv[..., 0] = (hsv[..., 0] + hue / 360) % 1
            x = hsv_to_rgb(hsv).astype(np.float32) * 255
        if flags[1] and not contrast_first:
            x *= np.float32(alpha)
        return np.clip(np.rint(x), 0, 255).astype(np.uint8)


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
