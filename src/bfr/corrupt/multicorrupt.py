"""MultiCorrupt (Beemelmanns et al., IV 2024): the ten corruptions at three levels, suite ``multicorrupt``.

Re-implements ika-rwth-aachen/MultiCorrupt ``converter/lidar.py`` and ``converter/img.py``, reusing
this project's building blocks: beam selection and point dropping from :mod:`bfr.corrupt.lidar`,
image operations from :mod:`bfr.corrupt.camera`, LISA snow, Hahner fog and the plasma fractal from
:mod:`bfr.corrupt.weather` / :mod:`bfr.corrupt.fog_model`. Entry names carry an ``mc_`` prefix.
Deviations common to all entries: randomness comes from the frame's generator (the reference seeded
global numpy / torch with 1000 once per process), point order is preserved, and a LiDAR step applies
to the frame's cloud (the reference also corrupted each sweep independently; multi-sweep frames here
are one cloud). Where an entry corrupts both modalities, the generator is split into independent
LiDAR and camera streams.

The registered entries built from these primitives are in :mod:`bfr.corrupt.entries.multicorrupt`.
"""
from __future__ import annotations

import numpy as np

from bfr.corrupt.camera import gaussian_noise, shot_noise, to_uint8, to_unit
from bfr.corrupt.weather import plasma_fractal


def low_light(image: np.ndarray, params: tuple[float, float, float], rng: np.random.Generator) -> np.ndarray:
    """MultiCorrupt ``low_light``: ``x <- ((x - min) / (max - min))^2 * s`` (imadjust, gamma 2), then
    Poisson noise of peak ``P`` (``shot_noise``) and Gaussian noise of ``sigma`` (``gaussian_noise``).

    Deviation: the intermediate images are 8-bit (the reference kept floats), an error of at
    most 1/255 per step.
    """
    top, peak, sigma = params
    x = to_unit(image)
    lo, hi = float(x.min()), float(x.max())
    x = ((x - lo) / (hi - lo)) ** 2 * np.float32(top) if hi > lo else np.zeros_like(x)
    return gaussian_noise(shot_noise(to_uint8(x), peak, rng), sigma, rng)


#: Per-point jitter of ``pts_motion`` as fractions of s on x, y, z (the reference's 0.15, 0.2, 0.12).
MOTION_JITTER = np.array([0.15, 0.20, 0.12])


def motion_points(points: np.ndarray, s: float, rng: np.random.Generator) -> np.ndarray:
    """MultiCorrupt ``pts_motion``: one offset N(0, s^2) per axis for the whole cloud plus a per-point
    jitter N(0, (f s)^2), f = (0.15, 0.2, 0.12) on (x, y, z), clipped to +-3 s."""
    out = points.copy()
    offset = rng.normal(0.0, s, size=3)
    jitter = np.clip(rng.normal(0.0, 1.0, size=(len(points), 3)) * (MOTION_JITTER * s), -3 * s, 3 * s)
    out[:, :3] = points[:, :3].astype(np.float64) + offset + jitter
    return out


def lisa_snow_rate(snowfall_mm_h: float, terminal_velocity_m_s: float) -> float:
    """LISA Marshall-Gunn rate with the same flake number density as (snowfall, terminal velocity):
    density = flux / fall speed, and Marshall-Gunn's law assumes a fall speed of about 1 m/s, so
    ``R = snowfall / v`` (v in m/s)."""
    return snowfall_mm_h / terminal_velocity_m_s


#: MultiCorrupt camera fog constants: fractal decay, attenuation / backscatter map strengths, airlight.
FOG_DECAY, FOG_ATTENUATION, FOG_BACKSCATTER, FOG_AIRLIGHT = 1.7, 0.8, 0.5, 0.5


def fog_image(image: np.ndarray, strength: float, haze_beta: float, rng: np.random.Generator) -> np.ndarray:
    """MultiCorrupt camera fog: a plasma fractal modulated by ``(1 - 0.8 A)(1 + 0.5 B)`` (A, B two more
    fractals) added with ``strength`` and renormalised as imagecorruptions fog, then a haze
    ``x t + 0.5 (1 - t)``, ``t = exp(-beta d)``, ``d = 2 d_rect (1 + U(0, 1) / 4) + sqrt(max(H, W))``
    with d_rect each pixel's distance to the rectangle rows [0.65 H, 0.99 H], columns [0.1 W, 0.85 W]
    (the reference's per-pixel Python loop, vectorized)."""
    x = to_unit(image)
    h, w = x.shape[:2]
    peak = float(x.max())
    layer = plasma_fractal((h, w), FOG_DECAY, rng)
    layer = layer * (1 - FOG_ATTENUATION * plasma_fractal((h, w), FOG_DECAY, rng))
    layer = layer * (1 + FOG_BACKSCATTER * plasma_fractal((h, w), FOG_DECAY, rng))
    x = np.clip((x + np.float32(strength) * layer[..., None]) * np.float32(peak / (peak + strength)), 0, 1)
    rows, cols = np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64)
    y1, y2, x1, x2 = int(h * 0.65), int(h * 0.99), int(w * 0.1), int(w * 0.85)
    dy = np.maximum(0, np.maximum(rows - y2, y1 - rows))[:, None]
    dx = np.maximum(0, np.maximum(cols - x2, x1 - cols))[None, :]
    d = 2.0 * np.sqrt(dy**2 + dx**2) * (1 + rng.random((h, w)) / 4) + np.sqrt(max(h, w))
    t = np.exp(-haze_beta * d).astype(np.float32)[..., None]
    return to_uint8(x * t + np.float32(FOG_AIRLIGHT) * (1 - t))
