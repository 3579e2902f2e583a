"""``Frame``: the one currency between loaders, corruptions, hosts and evaluators; ``FrameSource``:
the base of the dataset readers (frames addressed by position or by id).

A frame is immutable by convention: corruptions and transforms return a new frame built with
:meth:`Frame.replace` and never write into the arrays of their input.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Iterator, Sequence

import numpy as np

from bfr.data.errors import UnknownNameError


@dataclasses.dataclass(frozen=True)
class Frame:
    """One synchronized camera-LiDAR sample.

    Attributes:
        frame_id: the dataset's id (KITTI ``"000008"``, a nuScenes sample token).
        points: (N, C) float32. KITTI: C=4 (x, y, z, intensity in [0, 1]) in the Velodyne frame,
            x forward. nuScenes: C=5 (x, y, z, intensity 0-255, ring index), y forward.
        images: camera name -> (H, W, 3) uint8 RGB (KITTI: ``"image_2"``; nuScenes ``"CAM_FRONT"``...).
        calib: the calibration object of the dataset (``bfr.data.calib``), or None.
        boxes: ground-truth ``Boxes3D`` in the LiDAR frame (geometric-centre z), or None.
        labels: per-object annotation (class names, KITTI truncation / occlusion / 2D box ...)
            aligned with ``boxes``, or None.
        meta: anything else (dataset name, forward axis, timestamps, what corrupted it ...).
            The readers set ``dataset`` ("kitti" / "nuscenes"), ``forward_axis`` ("x" / "y") and
            ``image_shape`` ((H, W); nuScenes: camera -> (H, W)); KITTI adds ``split``,
            ``dontcare_bbox`` (K, 4), ``corruption``, ``severity``, ``paths``; nuScenes adds ``token``,
            ``timestamp``, ``cameras`` (per-camera path / timestamp / token) and ``cam_instances``.
    """

    frame_id: str
    points: np.ndarray
    images: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    calib: Any = None
    boxes: Any = None
    labels: Any = None
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)

    def replace(self, **changes: Any) -> "Frame":
        """A new frame with ``changes`` applied; unchanged fields are shared, not copied."""
        return dataclasses.replace(self, **changes)


class FrameSource:
    """Base of the dataset readers: frames addressed by position or by id.

    Subclasses call ``super().__init__(frame_ids, source_name)`` and implement ``load(frame_id)``;
    ``ds[i]`` (negative allowed) and ``ds["id"]`` both return ``load(id)``.
    """

    def __init__(self, frame_ids: Sequence[str], source_name: str):
        self.frame_ids = list(frame_ids)
        self.source_name = source_name
        self._positions = {fid: i for i, fid in enumerate(self.frame_ids)}

    def load(self, frame_id: str) -> Frame:
        raise NotImplementedError

    def __len__(self) -> int:
        return len(self.frame_ids)

    def resolve(self, key: int | str) -> str:
        """The frame id of ``key`` (a position or an id); KeyError for an unknown id."""
        if isinstance(key, str):
            if key not in self._positions:
                raise UnknownNameError(f"frame id {key!r} is not in {self.source_name}")
            return key
        return self.frame_ids[key]

    def __getitem__(self, key: int | str) -> Frame:
        return self.load(self.resolve(key))

    def __iter__(self) -> Iterator[Frame]:
        return (self.load(fid) for fid in self.frame_ids)
