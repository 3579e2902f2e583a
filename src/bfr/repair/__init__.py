"""Repair modules: BFR-C (camera) and BFR-L (LiDAR), the only trainable parts of a repaired host."""
from bfr.repair.camera import CameraRepair, CameraResidual

__all__ = ["CameraRepair", "CameraResidual"]
