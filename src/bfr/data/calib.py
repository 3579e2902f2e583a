"""Camera-LiDAR calibration: KITTI (``KittiCalib``) and nuScenes (``NuScenesCalib``).

KITTI conventions follow ``specs/evaluation.md`` §1.2 (KITTI object devkit; OpenPCDet
``pcdet/utils/calibration_kitti.py`` for the projection details):

* lidar -> rect:  ``x_rect = R0_rect · (Tr_velo_to_cam · [x; 1])``
* rect -> image:  ``[u', v', w'] = P2 · [x_rect; 1]``, ``u = u' / z_rect``, ``v = v' / z_rect``. Dividing by
  the rectified z (not by w') is OpenPCDet's ``rect_to_img``, used for predicted 2D boxes; w' and z_rect
  differ by ``P2[2, 3]`` (about 3 mm for KITTI), so this reproduces OpenPCDet's numbers exactly.
* image -> rect:  the exact inverse of the above for a given rectified depth.

Matrices are kept in float64 as read from the file (the files hold 12 significant digits, which
float64 keeps exactly through a read / write round trip). Transforms accept (N, 3) or (N, >=3)
arrays (extra columns are ignored) and return float64.
"""
from __future__ import annotations

import dataclasses

import numpy as np

#: KITTI calib file keys, in the order of the official files, with their matrix shapes.
KITTI_CALIB_KEYS: dict[str, tuple[int, int]] = {
    "P0": (3, 4),
    "P1": (3, 4),
    "P2": (3, 4),
    "P3": (3, 4),
    "R0_rect": (3, 3),
    "Tr_velo_to_cam": (3, 4),
    "Tr_imu_to_velo": (3, 4),
}


def _xyz(points: np.ndarray) -> np.ndarray:
    """(N, >=3) -> (N, 3) float64 view of the first three columns."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"expected points of shape (N, >=3), got {points.shape}")
    return points[:, :3].astype(np.float64, copy=False)


def _hom(xyz: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 4) homogeneous coordinates."""
    return np.concatenate([xyz, np.ones((xyz.shape[0], 1), dtype=xyz.dtype)], axis=1)


def in_image(uv: np.ndarray, depth: np.ndarray, image_shape: tuple[int, ...]) -> np.ndarray:
    """(N,) bool: pixel ``uv`` (N, 2) lies in an image of ``image_shape`` (H, W[, 3]) and ``depth >= 0``.

    Same test as OpenPCDet's ``get_fov_flag``: ``0 <= u < W``, ``0 <= v < H``, depth >= 0.
    """
    height, width = int(image_shape[0]), int(image_shape[1])
    return (
        (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height) & (depth >= 0)
    )


@dataclasses.dataclass(frozen=True)
class KittiCalib:
    """One KITTI calib file: projections P0-P3 (3, 4), R0_rect (3, 3), Tr_velo_to_cam (3, 4),
    Tr_imu_to_velo (3, 4), all float64. The projection methods use P2 (the ``image_2`` camera)."""

    P0: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    P3: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray
    Tr_imu_to_velo: np.ndarray

    def __post_init__(self) -> None:
        for key, shape in KITTI_CALIB_KEYS.items():
            value = np.asarray(getattr(self, key), dtype=np.float64)
            if value.shape != shape:
                raise ValueError(f"KittiCalib.{key}: expected shape {shape}, got {value.shape}")
            object.__setattr__(self, key, value)

    def replace(self, **changes: np.ndarray) -> "KittiCalib":
        """A new calibration with some matrices replaced (e.g. a perturbed ``Tr_velo_to_cam``)."""
        return dataclasses.replace(self, **changes)

    @property
    def lidar_to_rect_matrix(self) -> np.ndarray:
        """(4, 4) ``R0_rect · Tr_velo_to_cam`` in homogeneous form."""
        r0 = np.eye(4)
        r0[:3, :3] = self.R0_rect
        tr = np.eye(4)
        tr[:3, :] = self.Tr_velo_to_cam
        return r0 @ tr

    def lidar_to_rect(self, points: np.ndarray) -> np.ndarray:
        """(N, >=3) LiDAR points -> (N, 3) rectified camera coordinates."""
        return _hom(_xyz(points)) @ self.lidar_to_rect_matrix[:3].T

    def rect_to_lidar(self, points_rect: np.ndarray) -> np.ndarray:
        """(N, 3) rectified camera coordinates -> (N, 3) LiDAR points (exact inverse)."""
        return _hom(_xyz(points_rect)) @ np.linalg.inv(self.lidar_to_rect_matrix)[:3].T

    def rect_to_img(self, points_rect: np.ndarray, divide_by: str = "rect_z") -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) rect -> (uv (N, 2) pixels, depth (N,) = z_rect).

        ``divide_by="rect_z"`` (default) divides by the rectified z as OpenPCDet's ``rect_to_img``
        (predicted 2D boxes, FOV flags); ``"w"`` divides by the homogeneous w' = z_rect + P2[2, 3] (the
        devkit's projection, OpenPCDet ``corners3d_to_img_boxes``).
        """
        if divide_by not in ("rect_z", "w"):
            raise ValueError(f"divide_by must be 'rect_z' or 'w', got {divide_by!r}")
        xyz = _xyz(points_rect)
        proj = _hom(xyz) @ self.P2.T
        denominator = xyz[:, 2:3] if divide_by == "rect_z" else proj[:, 2:3]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = proj[:, :2] / denominator
        return uv, proj[:, 2] - self.P2[2, 3]

    def lidar_to_img(self, points: np.ndarray, divide_by: str = "rect_z") -> tuple[np.ndarray, np.ndarray]:
        """(N, >=3) LiDAR points -> (uv (N, 2), depth (N,)) in ``image_2`` (see ``rect_to_img``)."""
        return self.rect_to_img(self.lidar_to_rect(points), divide_by)

    def img_to_rect(self, u: np.ndarray, v: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Pixels (u, v) (N,) at rectified depth (N,) -> (N, 3) rect; inverse of ``rect_to_img``."""
        u, v, depth = (np.asarray(a, dtype=np.float64).reshape(-1) for a in (u, v, depth))
        fu, fv = self.P2[0, 0], self.P2[1, 1]
        cu, cv = self.P2[0, 2], self.P2[1, 2]
        x = (u - cu) * depth / fu - self.P2[0, 3] / fu
        y = (v - cv) * depth / fv - self.P2[1, 3] / fv
        return np.stack([x, y, depth], axis=1)

    def fov_mask(self, points: np.ndarray, image_shape: tuple[int, ...], divide_by: str = "rect_z") -> np.ndarray:
        """(N,) bool: LiDAR points that project inside ``image_2`` of shape (H, W[, 3]) in front
        of the camera (OpenPCDet ``get_fov_flag`` with the default ``divide_by``)."""
        uv, depth = self.lidar_to_img(points, divide_by)
        return in_image(uv, depth, image_shape)


@dataclasses.dataclass(frozen=True)
class NuScenesCameraCalib:
    """One nuScenes camera: ``cam2img`` (3, 3) intrinsics, ``lidar2cam`` (4, 4), ``cam2ego`` (4, 4)."""

    cam2img: np.ndarray
    lidar2cam: np.ndarray
    cam2ego: np.ndarray

    def __post_init__(self) -> None:
        for key, shape in (("cam2img", (3, 3)), ("lidar2cam", (4, 4)), ("cam2ego", (4, 4))):
            value = np.asarray(getattr(self, key), dtype=np.float64)
            if value.shape != shape:
                raise ValueError(f"NuScenesCameraCalib.{key}: expected shape {shape}, got {value.shape}")
            object.__setattr__(self, key, value)

    @property
    def lidar2img(self) -> np.ndarray:
        """(4, 4) ``[cam2img 0; 0 1] · lidar2cam`` (the mmdet3d ``lidar2img``)."""
        k = np.eye(4)
        k[:3, :3] = self.cam2img
        return k @ self.lidar2cam

    def lidar_to_img(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, >=3) LiDAR points -> (uv (N, 2), depth (N,) camera z); u, v divide by the camera z."""
        cam = _hom(_xyz(points)) @ self.lidar2img[:3].T
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = cam[:, :2] / cam[:, 2:3]
        return uv, cam[:, 2]

    def fov_mask(self, points: np.ndarray, image_shape: tuple[int, ...]) -> np.ndarray:
        """(N,) bool: points that project inside this camera's image and in front of it."""
        uv, depth = self.lidar_to_img(points)
        return in_image(uv, depth, image_shape)


@dataclasses.dataclass(frozen=True)
class NuScenesCalib:
    """A nuScenes sample's calibration: ``lidar2ego`` (4, 4), ``ego2global`` (4, 4) at the LiDAR
    timestamp, and ``cameras``: camera name -> ``NuScenesCameraCalib``."""

    lidar2ego: np.ndarray
    ego2global: np.ndarray
    cameras: dict[str, NuScenesCameraCalib]

    def __post_init__(self) -> None:
        for key in ("lidar2ego", "ego2global"):
            value = np.asarray(getattr(self, key), dtype=np.float64)
            if value.shape != (4, 4):
                raise ValueError(f"NuScenesCalib.{key}: expected shape (4, 4), got {value.shape}")
            object.__setattr__(self, key, value)

    @property
    def lidar2global(self) -> np.ndarray:
        """(4, 4) ``ego2global · lidar2ego``."""
        return self.ego2global @ self.lidar2ego

    def lidar_to_img(self, points: np.ndarray, camera: str) -> tuple[np.ndarray, np.ndarray]:
        """(N, >=3) LiDAR points -> (uv, depth) in ``camera`` (see ``NuScenesCameraCalib``)."""
        return self.cameras[camera].lidar_to_img(points)

    def fov_mask(self, points: np.ndarray, camera: str, image_shape: tuple[int, ...]) -> np.ndarray:
        """(N,) bool: points inside ``camera``'s image of ``image_shape``."""
        return self.cameras[camera].fov_mask(points, image_shape)
