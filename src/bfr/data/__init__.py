"""Data layer: frames, calibration, boxes, the BEV grid, KITTI / KITTI-C / nuScenes readers and writers."""
from bfr.data.bev import BevGrid
from bfr.data.boxes import Boxes3D, points_in_boxes
from bfr.data.calib import KittiCalib, NuScenesCalib, NuScenesCameraCalib
from bfr.data.dataset import FrameDataset, collate_frames
from bfr.data.errors import DataFormatError
from bfr.data.frame import Frame
from bfr.data.range_image import RangeImageSpec

__all__ = [
    "BevGrid",
    "Boxes3D",
    "DataFormatError",
    "Frame",
    "FrameDataset",
    "KittiCalib",
    "NuScenesCalib",
    "NuScenesCameraCalib",
    "RangeImageSpec",
    "collate_frames",
    "points_in_boxes",
]
