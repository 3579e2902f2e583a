"""An HDL-64E-like spinning LiDAR, ray-cast through the scene with Embree.

Pattern (Velodyne HDL-64E S2 datasheet, as mounted on KITTI's car, Geiger et al. IJRR 2013):
64 lasers over a 26.8 deg vertical field of view, +2.0 to -24.8 deg, the upper block of 32 lasers
at about 1/3 deg spacing (+2 to -8.33 deg) and the lower block at about 1/2 deg spacing (-8.83 to
-24.8 deg); about 0.17 deg azimuth steps at 10 Hz; 120 m range; range accuracy < 2 cm (1 sigma).
The sensor is the origin of the Velodyne frame, 1.73 m above the ground (``scene.SENSOR_HEIGHT``).

Intensity follows a simple reflectance model: material reflectivity times a Lambertian-like
incidence factor, attenuated with range, times log-normal speckle plus noise, clipped to [0, 1] and quantized to 0.01 like
KITTI's reflectance channel. Returns are dropped at random (a base rate, most of the glass, some
foliage) and more often for weak returns far away.
"""
from __future__ import annotations

import functools

import numpy as np

from bfr.sim.materials import LIDAR_DROP, MATERIAL_ID, MATERIALS, RANGE_NOISE, REFLECTIVITY, lane_marking
from bfr.sim.scene import Scene

ELEVATIONS_DEG = np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.8, 32)])
AZIMUTH_STEPS = 2083  # firings per revolution: 0.1728 deg apart
MAX_RANGE = 120.0
RANGE_SIGMA = 0.02
BASE_DROPOUT = 0.03
#: Overall intensity scale, set so that the median reflectance of the points in the camera's field
#: of view is close to KITTI frame 000008's (0.29, ``shared/fixtures``).
INTENSITY_GAIN = 1.5
#: Log-normal intensity speckle per material: 0.3, leaves 0.5 (their returns scatter most).
SPECKLE_SIGMA = np.where(np.arange(len(MATERIALS)) == MATERIAL_ID["foliage"], 0.5, 0.3)
#: Fixed per-laser elevation offsets (deg), as a real unit's calibration table has; drawn once.
_LASER_OFFSETS = np.random.default_rng(64).normal(0.0, 0.05, 64)


@functools.lru_cache(maxsize=1)
def ray_directions() -> np.ndarray:
    """(64 * A, 3) unit directions of one revolution, laser-major (A = 2083 azimuths)."""
    el = np.radians(ELEVATIONS_DEG + _LASER_OFFSETS)[:, None]
    az = np.radians(np.arange(AZIMUTH_STEPS) * (360.0 / AZIMUTH_STEPS))[None, :]
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el) * np.ones_like(az)], axis=-1)
    return d.reshape(-1, 3)


def scan(scene: Scene, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One revolution -> (points (N, 4) float32 x, y, z, intensity; instance (N,) int32 per point,
    -1 for background)."""
    dirs = ray_directions()
    tri, dist = scene.cast(np.zeros(3), dirs)
    hit = (tri >= 0) & (dist < MAX_RANGE)
    tri, dist, dirs = tri[hit], dist[hit], dirs[hit]
    material = scene.face_material[tri]
    points = dirs * dist[:, None]

    cos_inc = np.abs(np.einsum("ij,ij->i", scene.face_normals[tri], dirs))
    refl = REFLECTIVITY[material].copy()
    road = material == MATERIAL_ID["road"]
    refl[road] = np.where(lane_marking(scene.to_road(points[road]), scene.markings), 0.75, refl[road])
    speckle = rng.lognormal(0.0, SPECKLE_SIGMA[material])  # return-to-return intensity scatter
    intensity = (INTENSITY_GAIN * refl * (0.6 + 0.4 * cos_inc) * np.exp(-dist / 200.0) * speckle
                 + rng.normal(0, 0.02, len(dist)))
    intensity = np.clip(np.round(intensity, 2), 0.0, 0.99)

    noisy = dist + rng.normal(0, 1, len(dist)) * (RANGE_SIGMA + RANGE_NOISE[material])
    drop_p = BASE_DROPOUT + LIDAR_DROP[material] + 0.25 * (intensity < 0.03) * (dist / MAX_RANGE)
    keep = rng.random(len(dist)) >= drop_p
    xyz = dirs[keep] * noisy[keep, None]
    points = np.column_stack([xyz, intensity[keep]]).astype(np.float32)
    return points, scene.face_instance[tri[keep]]
