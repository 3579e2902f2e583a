"""3D boxes in the LiDAR frame and their KITTI camera-frame / image conversions.

One box type for the whole project: ``Boxes3D`` holds (M, 7) float32 rows ``x, y, z, l, w, h, yaw``
in the LiDAR frame with z at the box's **geometric centre**, ``l`` along the heading, ``w`` across it,
``yaw`` the heading around +z from +x (OpenPCDet's ``gt_boxes_lidar`` convention).

KITTI labels store camera-frame boxes: bottom-centre location in rectified camera coordinates,
dimensions h, w, l and ``rotation_y`` around the camera's y axis. The conversions follow
``specs/corruptions.md`` §2.16 and ``specs/evaluation.md`` §1.2 (OpenPCDet
``box_utils.boxes3d_lidar_to_kitti_camera`` / ``boxes3d_kitti_camera_to_imageboxes``):
lidar z = camera-bottom z + h/2, ``yaw = -(pi/2 + rotation_y)`` and back ``rotation_y = -yaw - pi/2``.
"""
from __future__ import annotations

import sys
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from bfr.data.calib import KittiCalib

#: Unit-cube corner signs (x, y, z) times 1/2, OpenPCDet ``boxes_to_corners_3d`` order:
#: corners 0-3 are the bottom face (z = -h/2), 4-7 the top face, 0/4 at (+l/2, +w/2).
_CORNER_SIGNS = np.array(
    [[1, 1, -1], [1, -1, -1], [-1, -1, -1], [-1, 1, -1], [1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1]],
    dtype=np.float64,
) / 2.0


def _torch_of(value: Any):
    """The ``torch`` module when ``value`` is a torch tensor, else None. Never imports torch: a value
    can only be a tensor once torch is loaded, so reading and scoring labels stays torch-free."""
    torch = sys.modules.get("torch")
    return torch if torch is not None and isinstance(value, torch.Tensor) else None


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


class Boxes3D:
    """(M, 7) float32 LiDAR-frame boxes ``x, y, z, l, w, h, yaw`` (geometric-centre z).

    Supports ``len()``, indexing by int / slice / bool mask / index array (always returning a
    ``Boxes3D``), ``np.asarray(boxes)`` and equality via ``.tensor``.
    """

    __slots__ = ("tensor",)

    def __init__(self, tensor: Any):
        if _torch_of(tensor) is not None:
            tensor = tensor.detach().cpu().numpy()
        array = np.array(tensor, dtype=np.float32)
        if array.size == 0:
            array = array.reshape(0, 7)
        if array.ndim != 2 or array.shape[1] != 7:
            raise ValueError(f"Boxes3D expects (M, 7) x, y, z, l, w, h, yaw; got shape {array.shape}")
        self.tensor: np.ndarray = array

    def __len__(self) -> int:
        return self.tensor.shape[0]

    def __getitem__(self, index: Any) -> "Boxes3D":
        return Boxes3D(self.tensor[index].reshape(-1, 7))

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        return self.tensor if dtype is None else self.tensor.astype(dtype)

    def __repr__(self) -> str:
        return f"Boxes3D({len(self)} boxes)"

    @property
    def center(self) -> np.ndarray:
        """(M, 3) geometric centres."""
        return self.tensor[:, :3]

    @property
    def dims(self) -> np.ndarray:
        """(M, 3) ``l, w, h``."""
        return self.tensor[:, 3:6]

    @property
    def yaw(self) -> np.ndarray:
        """(M,) headings around +z."""
        return self.tensor[:, 6]

    def corners(self) -> np.ndarray:
        """(M, 8, 3) float32 corners in the LiDAR frame (order: see ``_CORNER_SIGNS``)."""
        return box_corners(self.tensor)

    # ----- KITTI camera-frame conversions -----------------------------------------------------
    @classmethod
    def from_kitti_camera(
        cls, dims_lhw: np.ndarray, loc: np.ndarray, rot_y: np.ndarray, calib: "KittiCalib"
    ) -> "Boxes3D":
        """From KITTI camera boxes: ``dims_lhw`` (M, 3) as in ``read_label`` annos (l, h, w),
        ``loc`` (M, 3) bottom centre in rect coordinates, ``rot_y`` (M,)."""
        dims = np.asarray(dims_lhw, dtype=np.float64).reshape(-1, 3)
        loc = np.asarray(loc, dtype=np.float64).reshape(-1, 3)
        rot_y = np.asarray(rot_y, dtype=np.float64).reshape(-1)
        length, height, width = dims[:, 0], dims[:, 1], dims[:, 2]
        xyz = calib.rect_to_lidar(loc)
        xyz[:, 2] += height / 2.0
        yaw = -(np.pi / 2.0 + rot_y)
        return cls(np.column_stack([xyz, length, width, height, yaw]))

    def to_kitti_camera(self, calib: "KittiCalib") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """-> ``(dims_lhw (M, 3), loc (M, 3) bottom centre in rect, rotation_y (M,) in [-pi, pi))``,
        float64, the inverse of ``from_kitti_camera``."""
        boxes = self.tensor.astype(np.float64)
        bottom = boxes[:, :3].copy()
        bottom[:, 2] -= boxes[:, 5] / 2.0
        loc = calib.lidar_to_rect(bottom)
        dims_lhw = boxes[:, [3, 5, 4]]
        rot_y = wrap_angle(-boxes[:, 6] - np.pi / 2.0)
        return dims_lhw, loc, rot_y

    def project_to_image(
        self, calib: "KittiCalib", image_shape: tuple[int, ...] | None = None
    ) -> np.ndarray:
        """(M, 4) float64 2D boxes ``x1, y1, x2, y2`` in ``image_2``: the min / max of the 8 projected
        corners (OpenPCDet ``boxes3d_kitti_camera_to_imageboxes``: ``rect_to_img`` divides by z_rect),
        clipped to ``[0, W-1] x [0, H-1]`` when ``image_shape`` (H, W[, 3]) is given. Boxes with
        corners behind the camera give meaningless values, as in the reference."""
        if len(self) == 0:
            return np.zeros((0, 4))
        corners = self.corners().reshape(-1, 3)
        uv, _ = calib.rect_to_img(calib.lidar_to_rect(corners))
        uv = uv.reshape(-1, 8, 2)
        boxes2d = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1)
        if image_shape is not None:
            boxes2d[:, [0, 2]] = np.clip(boxes2d[:, [0, 2]], 0, image_shape[1] - 1)
            boxes2d[:, [1, 3]] = np.clip(boxes2d[:, [1, 3]], 0, image_shape[0] - 1)
        return boxes2d

    def alpha(self, calib: "KittiCalib") -> np.ndarray:
        """(M,) KITTI observation angle, wrapped to [-pi, pi): OpenPCDet's
        ``-atan2(-y_lidar, x_lidar) + rotation_y`` (evaluation.md §2.7)."""
        _, _, rot_y = self.to_kitti_camera(calib)
        boxes = self.tensor.astype(np.float64)
        return wrap_angle(-np.arctan2(-boxes[:, 1], boxes[:, 0]) + rot_y)


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """(M, 7) boxes -> (M, 8, 3) float32 corners (see ``Boxes3D.corners``)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    local = _CORNER_SIGNS[None, :, :] * boxes[:, None, 3:6]  # (M, 8, 3)
    cos, sin = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    x = local[..., 0] * cos - local[..., 1] * sin
    y = local[..., 0] * sin + local[..., 1] * cos
    return (np.stack([x, y, local[..., 2]], axis=-1) + boxes[:, None, :3]).astype(np.float32)


#: Points x boxes handled per step of ``points_in_boxes``: keeps its (chunk, M) temporaries in cache.
_CHUNK_ELEMENTS = 1 << 16


def points_in_boxes(xyz: Any, boxes: Any) -> Any:
    """(N, M) bool: point n lies in box m (closed boundaries).

    ``xyz`` (N, >=3) points and ``boxes`` (M, 7) (or ``Boxes3D``), both numpy or both torch (the
    result follows; torch tensors may live on any device). A point is inside iff, with ``s = p - c``,
    ``|s_z| <= h/2``, ``|s_x cos(yaw) + s_y sin(yaw)| <= l/2`` and ``|-s_x sin(yaw) + s_y cos(yaw)| <= w/2``
    (specs/corruptions.md §2.16, geometric-centre z). Vectorized over all boxes and over blocks of
    points (blocks of ~65k point-box pairs on the CPU, so the temporaries stay in cache).
    """
    if isinstance(boxes, Boxes3D):
        boxes = boxes.tensor
    torch = _torch_of(xyz)
    if torch is not None:
        xp = torch
        boxes = torch.as_tensor(boxes, dtype=xyz.dtype, device=xyz.device).reshape(-1, 7)
        out = torch.zeros((xyz.shape[0], boxes.shape[0]), dtype=torch.bool, device=xyz.device)
    else:
        xp = np
        xyz = np.asarray(xyz)
        boxes = np.asarray(boxes, dtype=xyz.dtype if xyz.dtype.kind == "f" else np.float64).reshape(-1, 7)
        out = np.zeros((xyz.shape[0], boxes.shape[0]), dtype=bool)
    n, m = out.shape
    cos, sin = xp.cos(boxes[:, 6]), xp.sin(boxes[:, 6])
    half_l, half_w, half_h = boxes[:, 3] / 2, boxes[:, 4] / 2, boxes[:, 5] / 2
    on_cpu = xp is np or xyz.device.type == "cpu"
    step = max(1, _CHUNK_ELEMENTS // max(m, 1)) if on_cpu else max(n, 1)
    for start in range(0, n, step):
        p = xyz[start:start + step]
        inside = xp.abs(p[:, 2:3] - boxes[:, 2]) <= half_h
        sx, sy = p[:, 0:1] - boxes[:, 0], p[:, 1:2] - boxes[:, 1]  # (chunk, M)
        inside &= xp.abs(sx * cos + sy * sin) <= half_l
        inside &= xp.abs(sy * cos - sx * sin) <= half_w
        out[start:start + step] = inside
    return out
