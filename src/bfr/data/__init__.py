"""Data layer: frames, calibration, boxes, KITTI / KITTI-C / nuScenes readers and writers (the BEV grid and
range-image geometry are :mod:`bfr.geometry`'s).

The names below load their module on first use (PEP 562): the readers and the evaluators import
``bfr.data`` without importing torch, which only ``FrameDataset`` needs.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from bfr._lazy import lazy_exports

#: public name -> the module that defines it.
_EXPORTS = {
    "Boxes3D": "bfr.data.boxes",
    "points_in_boxes": "bfr.data.boxes",
    "KittiCalib": "bfr.data.calib",
    "NuScenesCalib": "bfr.data.calib",
    "NuScenesCameraCalib": "bfr.data.calib",
    "FrameDataset": "bfr.data.dataset",
    "DataFormatError": "bfr.data.errors",
    "Frame": "bfr.data.frame",
}

__all__ = sorted(_EXPORTS)

if TYPE_CHECKING:
    from bfr.data.boxes import Boxes3D, points_in_boxes
    from bfr.data.calib import KittiCalib, NuScenesCalib, NuScenesCameraCalib
    from bfr.data.dataset import FrameDataset
    from bfr.data.errors import DataFormatError
    from bfr.data.frame import Frame


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
