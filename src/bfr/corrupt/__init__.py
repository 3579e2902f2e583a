"""Benchmark corruptions (KITTI-C, nuScenes-C, nuScenes-R, MultiCorrupt) as pure functions of frames.

``registry`` is a leaf: it holds the table and imports no corruption. The modules below register
their entries when this package is imported, in this order (the order ``names()`` lists them):
``camera`` (image primitives and the camera entries), ``weather``, ``lidar`` (point primitives and
the LiDAR entries), ``objects``, ``geometric``, ``multicorrupt``; ``frames`` holds the frame-level
helpers they share (front camera, projection, intensity scale, per-modality streams).
"""
from bfr.corrupt.registry import CorruptionInfo, apply, info, names, parse_severities, register, rng_for
from bfr.corrupt import camera, weather  # noqa: E402,F401  (registration order: camera first)
from bfr.corrupt import lidar, objects, geometric, multicorrupt  # noqa: E402,F401

__all__ = ["CorruptionInfo", "apply", "info", "names", "parse_severities", "register", "rng_for"]
