"""Imports every module that registers corruptions; add a line per new module."""
from bfr.corrupt import camera  # noqa: F401
from bfr.corrupt import weather  # noqa: F401
from bfr.corrupt import lidar, objects, geometric, multicorrupt  # noqa: F401
