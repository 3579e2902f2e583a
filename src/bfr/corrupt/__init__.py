"""Benchmark corruptions (KITTI-C, nuScenes-C, nuScenes-R, MultiCorrupt) as pure functions of frames."""
from bfr.corrupt.registry import CorruptionInfo, apply, info, names, parse_severities, register, rng_for

__all__ = ["CorruptionInfo", "apply", "info", "names", "parse_severities", "register", "rng_for"]
