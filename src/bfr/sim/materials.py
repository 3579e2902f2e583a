"""Surface materials of the synthetic world, shared by the LiDAR and the camera.

A material says how a surface returns a laser pulse (``reflectivity``, the chance a return is lost,
extra range scatter for leafy surfaces) and how it looks (``specular`` strength and a procedural
texture evaluated at the hit point in road coordinates). Reflectivities are hand-set to mimic the
spread of KITTI's reflectance channel (asphalt dark, vegetation mid, plates and lane paint bright,
glass often lost); they are not measured values. Car paint and the car-sized clutter (foliage,
tarp, plastic, container steel, rock) get similar values on purpose, so that intensity alone does
not tell a Car from clutter.
"""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Material:
    name: str
    reflectivity: float   # LiDAR return strength at normal incidence, 0..1
    specular: float       # Blinn-Phong highlight weight in the camera
    lidar_drop: float     # probability that a return is lost (glass lets most pulses through)
    range_noise: float    # extra range scatter in metres (foliage)


MATERIALS = (
    Material("road", 0.28, 0.0, 0.0, 0.0),
    Material("sidewalk", 0.32, 0.0, 0.0, 0.0),
    Material("grass", 0.42, 0.0, 0.0, 0.01),
    Material("facade", 0.30, 0.0, 0.0, 0.0),
    Material("wall", 0.28, 0.0, 0.0, 0.0),
    Material("bark", 0.30, 0.0, 0.0, 0.0),
    Material("foliage", 0.28, 0.0, 0.06, 0.04),
    Material("metal", 0.45, 0.3, 0.0, 0.0),
    Material("paint", 0.30, 0.6, 0.0, 0.0),
    Material("glass", 0.15, 1.0, 0.45, 0.0),
    Material("tire", 0.10, 0.0, 0.05, 0.0),
    Material("light", 0.45, 0.8, 0.0, 0.0),
    Material("plate", 0.60, 0.2, 0.0, 0.0),
    Material("plastic", 0.28, 0.15, 0.0, 0.0),
    Material("cloth", 0.30, 0.0, 0.0, 0.0),
    Material("skin", 0.35, 0.05, 0.0, 0.0),
    Material("fabric", 0.30, 0.05, 0.0, 0.01),
    Material("ribbed", 0.32, 0.25, 0.0, 0.0),
    Material("rock", 0.27, 0.0, 0.0, 0.0),
)
MATERIAL_ID = {m.name: i for i, m in enumerate(MATERIALS)}
REFLECTIVITY = np.array([m.reflectivity for m in MATERIALS], dtype=np.float32)
SPECULAR = np.array([m.specular for m in MATERIALS], dtype=np.float32)
LIDAR_DROP = np.array([m.lidar_drop for m in MATERIALS], dtype=np.float32)
RANGE_NOISE = np.array([m.range_noise for m in MATERIALS], dtype=np.float32)


def hash_noise(cells: np.ndarray, salt: int = 0) -> np.ndarray:
    """Deterministic white noise in [0, 1) per integer lattice cell: (N, 3) ints -> (N,) float32.
    Spatial hashing with the large primes of Teschner et al. (2003) and a MurmurHash2-style
    final mix."""
    c = cells.astype(np.int64)
    h = (c[:, 0] * 73856093) ^ (c[:, 1] * 19349663) ^ (c[:, 2] * 83492791) ^ (salt * 2654435761)
    h = ((h ^ (h >> 13)) * 0x5BD1E995) & 0xFFFFFFFF
    h ^= h >> 15
    return (h & 0xFFFFFF).astype(np.float32) * np.float32(1.0 / 2**24)


def value_noise(p: np.ndarray, scale: float, salt: int = 0) -> np.ndarray:
    """Blocky value noise of cell size ``scale`` metres at points (N, 3) -> (N,) in [0, 1)."""
    return hash_noise(np.floor(p * np.float32(1.0 / scale)), salt)


def lane_marking(p_road: np.ndarray, markings: np.ndarray) -> np.ndarray:
    """(N,) bool: road points (road frame (N, 3)) on painted lines. ``markings`` (K, 3) rows
    ``y, half_width, dashed`` (German dashed lines: 3 m line, 6 m gap, RMS 2019)."""
    if len(markings) == 0:
        return np.zeros(len(p_road), dtype=bool)
    near = np.abs(p_road[:, 1:2] - markings[None, :, 0]) < markings[None, :, 1]
    dash_on = np.mod(p_road[:, 0:1], 9.0) < 3.0
    return np.any(near & ((markings[None, :, 2] == 0) | dash_on), axis=1)
