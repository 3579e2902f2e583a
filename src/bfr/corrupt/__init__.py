"""Benchmark corruptions (KITTI-C, nuScenes-C, nuScenes-R, MultiCorrupt) as pure functions of frames.

Two layers, imported one way:

* primitives (``camera``, ``lidar``, ``weather``, ``objects``, ``geometric``, ``multicorrupt``, the physics
  of ``fog_model``, ``lisa``, ``mie``, and the frame helpers of ``frames``): pure functions of images,
  points and frames with explicit parameters; none of them registers anything or imports an entry;
* registered entries (``bfr.corrupt.entries``): ``fn(frame, severity, rng)`` with its severity table,
  suites and reference, one module per primitive module, registered when this package is imported.

``registry`` is a leaf: it holds the table and imports no corruption. The entries register in the order
of ``bfr.corrupt.entries`` (the order ``names()`` lists them).
"""
from bfr.corrupt.registry import CorruptionInfo, apply, info, names, parse_severities, register, rng_for
from bfr.corrupt import entries  # noqa: E402,F401  (registers every entry)

__all__ = ["CorruptionInfo", "apply", "info", "names", "parse_severities", "register", "rng_for"]
