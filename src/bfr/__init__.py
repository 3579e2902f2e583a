"""bfr: Boundary Feature Repair for frozen camera-LiDAR 3D detectors."""
__version__ = "0.1.0"
