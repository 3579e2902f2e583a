"""Repair modules: BFR-C (camera) and BFR-L (LiDAR), the only trainable parts of a repaired host."""
from bfr.repair.camera import CameraRepair, CameraResidual
from bfr.repair.gates import InnovationRouter
from bfr.repair.lidar import LidarRepair, build_lidar_repair

__all__ = ["CameraRepair", "CameraResidual", "InnovationRouter", "LidarRepair", "build_lidar_repair"]
