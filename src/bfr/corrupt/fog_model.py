"""Physics-based LiDAR fog of Hahner et al., "Fog Simulation on Real LiDAR Point Clouds for 3D
Object Detection in Adverse Weather", ICCV 2021 (the model behind KITTI-C's ``fog_sim``).

The LiDAR pulse is ``P_T(t) = P_0 sin^2(pi t / (2 tau_H))`` for ``0 <= t <= 2 tau_H``. A hard
target at range ``R_0`` returns ``exp(-2 alpha R_0)`` of its clear-weather power; the fog (a soft
target with backscattering coefficient ``beta``) returns, at range ``R``,

    P_soft(R) = C_A P_0 beta * integral_0^{2 tau_H} sin^2(pi t / (2 tau_H))
                * exp(-2 alpha (R - ct/2)) * xi(R - ct/2) / (R - ct/2)^2 dt

with the linear crossover ``xi`` (0 below ``R_1 = 0.9 m``, 1 above ``R_2 = 1.0 m``). The integral
is maximised over ``R <= R_0`` (the strongest fog echo in front of the target); the lookup tables of
Hahner's repository (``integral_lookup_tables/original``) hold exactly that: for ``R_0`` from 0 to
200 m in 0.1 m steps, the range of the strongest fog echo and the integral value, with ``R`` on
``linspace(0, 200, 2000)`` and the integral by Simpson's rule over 2,000 time samples. This module
computes the same table itself (vectorized, cached per ``alpha``) instead of shipping the
CC BY-NC 4.0 tables; ``tests/test_corrupt_weather.py`` checks it against them.

Constants (Hahner's ``ParameterSet`` defaults, as used by KITTI-C): ``tau_H = 20 ns``,
``beta = 0.046 / MOR`` with ``MOR = ln(20) / alpha``, ``beta_0 = gamma / pi`` with
``gamma = 1e-6``. Note: Hahner's ``ParameterSet(alpha=a)`` computes MOR and beta from its default
``alpha = 0.06`` *before* applying the keyword, so the reference code's beta is
``0.046 * 0.06 / ln 20`` whatever ``alpha`` is; here beta follows ``alpha`` as Hahner et al.'s paper
defines it (pass ``beta`` to reproduce the reference's constant; docs/reference-implementations.md,
'Fog: backscattering follows alpha').
"""
from __future__ import annotations

import functools
import logging

import numpy as np
from scipy.constants import speed_of_light
from scipy.integrate import simpson

log = logging.getLogger(__name__)

TAU_H = 20e-9  # half-power pulse width (s)
R_1, R_2 = 0.9, 1.0  # crossover ranges of transmitter and receiver cones (m)
GAMMA = 1e-6  # hard-target reflectivity of Hahner's ParameterSet (KITTI-C passes gamma=1e-6)
R0_MAX, R0_STEP = 200.0, 0.1  # lookup table range and step (m)


def backscatter_ratio(alpha: float, gamma: float = GAMMA, beta: float | None = None) -> float:
    """``beta / beta_0``: fog backscattering over the hard target's differential reflectivity
    ``gamma / pi``; ``beta`` defaults to Hahner's ``0.046 / MOR`` with ``MOR = ln(20) / alpha``."""
    if beta is None:
        beta = 0.046 / (np.log(20.0) / alpha)
    return beta / (gamma / np.pi)


@functools.lru_cache(maxsize=16)
def soft_target_table(
    alpha: float, tau_h: float = TAU_H, n: int = 2000
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Strongest fog echo in front of a hard target, for every table range ``R_0``.

    Args:
        alpha: attenuation coefficient (1/m).
        tau_h: half-power pulse width (s).
        n: samples of the echo range ``R`` (over 0-200 m) and of the pulse time.

    Returns:
        ``(r0, fog_distance, fog_integral)``, each (2001,) for ``r0 = 0, 0.1, ..., 200`` m
        (read-only): range of the strongest fog echo (m) and the integral above (s / m^2).
    """
    ranges = np.linspace(0.0, R0_MAX, n)
    t = np.linspace(0.0, 2.0 * tau_h, n)
    pulse = np.sin(np.pi * t / (2.0 * tau_h)) ** 2
    power = np.zeros(n)
    for lo in range(0, n, 200):  # blocks of echo ranges keep the (R, t) grid small
        x = ranges[lo : lo + 200, None] - speed_of_light * t[None, :] / 2.0  # range of the fog slice
        xi = np.clip((x - R_1) / (R_2 - R_1), 0.0, 1.0)
        inv_sq = np.zeros_like(x)
        np.divide(1.0, x * x, out=inv_sq, where=x > R_1)  # xi = 0 there anyway; avoids 0 * inf
        power[lo : lo + 200] = _simpson_avg(pulse * np.exp(-2.0 * alpha * x) * xi * inv_sq, t)
    r0 = np.round(np.arange(int(round(R0_MAX / R0_STEP)) + 1) * R0_STEP, 2)
    # argmax over R <= R0 (first maximum, as np.argmax): prefix maximum of ``power``.
    previous_best = np.concatenate([[-np.inf], np.maximum.accumulate(power)[:-1]])
    best_index = np.maximum.accumulate(np.where(power > previous_best, np.arange(n), 0))
    last = np.searchsorted(ranges, r0, side="right") - 1
    idx = best_index[last]
    fog_distance, fog_integral = ranges[idx], power[idx]
    for a in (r0, fog_distance, fog_integral):
        a.setflags(write=False)
    log.debug("fog soft-target table for alpha=%g computed", alpha)
    return r0, fog_distance, fog_integral


def _simpson_avg(y: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Simpson's rule along the last axis of ``y`` (K, n) on the uniform grid ``t`` (n,).

    With an odd number of intervals this averages "Simpson on the first n-1 samples + trapezoid
    on the last interval" and "trapezoid on the first interval + Simpson on the rest": SciPy's
    former ``simps(..., even='avg')``, the rule Hahner's tables were integrated with (today's
    ``scipy.integrate.simpson`` corrects the end interval differently, 2e-4 apart here).
    """
    if y.shape[1] % 2 == 1:  # even number of intervals: plain composite Simpson
        return simpson(y, x=t, axis=1)
    dt = t[1] - t[0]
    head = simpson(y[:, :-1], x=t[:-1], axis=1) + 0.5 * dt * (y[:, -2] + y[:, -1])
    tail = simpson(y[:, 1:], x=t[1:], axis=1) + 0.5 * dt * (y[:, 0] + y[:, 1])
    return 0.5 * (head + tail)


def simulate_fog(
    points: np.ndarray,
    alpha: float,
    rng: np.random.Generator,
    *,
    noise: float = 1.0,
    intensity_scale: float = 255.0,
    gamma: float = GAMMA,
    beta: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Apply fog to a point cloud (hard-target attenuation and soft-target fog echoes).

    1. Hard target: ``i_hard = round(exp(-2 alpha r) i)`` (intensity on 0-255).
    2. Fog echo: ``i_fog = min(I(r) i r^2 beta/beta_0, 255)`` with ``I`` the soft-target integral
       of the nearest table range (``round(r, 1)``, capped at 200 m). Where ``i_fog > i_hard`` the
       point becomes a fog echo: moved along its ray to the fog range, intensity ``i_fog``,
       then range noise (Hahner's variant 'v1'): xyz scaled by ``r / d'``, ``d' ~ U(r - noise,
       r + noise)``. Other points keep their position with intensity ``i_hard``.
    Points are never removed and keep their order; channels after the fourth are kept.

    Args:
        points: (N, C>=4) x, y, z, intensity (in ``[0, 255 / intensity_scale]``), extras.
        alpha: attenuation coefficient (1/m).
        rng: random generator for the range noise.
        noise: half-width of the range noise (m); KITTI-C uses 1, MultiCorrupt 10. As in the
            reference, a fog echo of a target nearer than ``noise`` can get ``d' <= 0`` and is
            then scaled by a negative or very large factor.
        intensity_scale: multiplier that brings the intensity to the model's 0-255 scale
            (255 for KITTI's 0-1 reflectance, 1 for nuScenes); results are divided back.
        gamma: hard-target reflectivity.
        beta: fog backscattering coefficient (1/sr/m); default ``0.046 / MOR`` of ``alpha``
            (MultiCorrupt passes its own, e.g. 0.008 with alpha 0.02).

    Returns:
        ``(points_out, fog_mask)``: (N, C) float32 and (N,) bool (which points are fog echoes).
    """
    pts = np.asarray(points)
    out = pts.astype(np.float32, copy=True)
    if len(pts) == 0:
        return out, np.zeros(0, dtype=bool)
    xyz = pts[:, :3].astype(np.float64)
    intensity = pts[:, 3].astype(np.float64) * intensity_scale
    r = np.linalg.norm(xyz, axis=1)
    _, fog_distance, fog_integral = soft_target_table(float(alpha))
    key = np.minimum(np.rint(r / R0_STEP), len(fog_integral) - 1).astype(np.int64)
    hard = np.round(np.exp(-2.0 * alpha * r) * intensity)
    fog = np.minimum(fog_integral[key] * intensity * r * r * backscatter_ratio(alpha, gamma, beta), 255.0)
    fog_mask = fog > hard
    scale = np.ones_like(r)
    rf = r[fog_mask]
    scale[fog_mask] = fog_distance[key[fog_mask]] / rf
    if noise > 0 and rf.size:
        scale[fog_mask] *= rf / rng.uniform(rf - noise, rf + noise)
    out[:, :3] = (xyz * scale[:, None]).astype(np.float32)
    out[:, 3] = (np.where(fog_mask, fog, hard) / intensity_scale).astype(np.float32)
    return out, fog_mask
