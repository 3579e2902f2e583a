"""Data layer: frames, calibration, boxes, KITTI / KITTI-C / nuScenes readers and writers."""
from bfr.data.frame import Frame

__all__ = ["Frame"]
