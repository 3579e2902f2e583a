"""LiDAR rain and snow after LISA (Kilic et al., "Lidar Light Scattering Augmentation (LISA):
Physics-based Simulation of Adverse Weather Conditions for 3D Object Detection", arXiv:2107.07004),
the engine of KITTI-C's ``rain_sim`` / ``snow_sim`` (thu-ml/3D_Corruptions_AD ``utils/lisa.py``).

Physics (all as in LISA): particle size distributions ``N(D) = N0 exp(-Lambda D)``
(D in mm, N in m^-3 mm^-1) after Marshall & Palmer (rain, J. Meteor. 5, 1948: ``N0 = 8000``,
``Lambda = 4.1 R^-0.21``) and Marshall & Gunn (snow, J. Meteor. 9, 1952:
``N0 = 7600 R^-0.87``, ``Lambda = 2.55 R^-0.48``, R the water-equivalent rate in mm/h);
extinction ``alpha = 1e-6 pi/4 int D^2 Q_ext(D) N(D) dD`` and backscattering
``beta = 1e-6 pi/4 int D^2 Q_back(D) N(D) dD`` (1/m) with the Mie efficiencies of
:mod:`bfr.corrupt.mie` (water 1.328, ice 1.3031, 905 nm), trapezoid rule on the Mie grid.

Per LiDAR return at range ``r`` with reflectance ``i`` in [0, 1] (LISA's hybrid Monte Carlo,
"strongest" return mode): ``Nt`` particles (the expected count ``rho V`` in the beam cone,
probabilistically rounded; ``rho = N0 exp(-Lambda d_min) / Lambda``) at ranges ``r U^(1/3)``
(those beyond ``r_min`` count) with diameters ``d_min + Exp(Lambda)``; particle power
``F exp(-2 alpha r_p) min((d / bd(r_p))^2, 1) / r_p^2`` (``F`` the Fresnel reflectance, ``bd`` the
beam diameter), hard-target power ``i exp(-2 alpha r) / r^2``, detection floor
``p_min = 0.9 / r_max^2``. The strongest echo wins: a particle (label 2, "scattered"), the object
(label 1, range noise ``N(0, (0.09 / sqrt(2 snr))^2)``, reflectance ``i exp(-2 alpha r)``) or
nothing above the floor (label 0, lost). As in LISA, ``beta`` is computed but the particle echo uses
the Fresnel reflectance of a facing particle; the extinction ``alpha`` attenuates every echo.

Vectorization (this module's own, not LISA's per-point loop): only particles brighter than the
point's threshold ``T = max(p_hard, p_min)`` can change the outcome. Their expected number in the
beam, ``Lambda_T(r) = rho pi tan(div)^2 / 4 int_{r_min}^r r_p^2 P(d > d_0(r_p, T)) dr_p``, is
tabulated once per (model, rate) on a grid of ``(log T, r)``. The count above ``T`` is then
drawn exactly as LISA's: ``Binomial(Nt, Lambda_T / (rho V))`` with ``Nt`` rounded like LISA's, and
only those few particles are sampled (range from the tabulated conditional CDF, diameter from
the exponential tail above ``d_0``, a rejection step against the exact threshold). The outcome
has LISA's distribution up to the table resolution (0.1 m in range, 1.6 % in threshold; a table
is 2.8 MB of float32 per (model, rate)).
"""
from __future__ import annotations

import dataclasses
import functools
import logging

import numpy as np

from bfr.corrupt.mie import mie_table

log = logging.getLogger(__name__)

LOST, OBJECT, SCATTERED = 0, 1, 2  # LISA's labels as implemented (its docstring swaps 1 and 2)


@dataclasses.dataclass(frozen=True)
class ParticleModel:
    """An exponential particle size distribution ``N0(R) exp(-Lambda(R) D)`` and its material."""

    name: str
    refractive_index: float
    n0_coef: float  # N0 = n0_coef * R ** n0_exp   (m^-3 mm^-1)
    n0_exp: float
    lam_coef: float  # Lambda = lam_coef * R ** lam_exp   (1/mm)
    lam_exp: float

    def n0(self, rate: float) -> float:
        return self.n0_coef * rate**self.n0_exp

    def lam(self, rate: float) -> float:
        return self.lam_coef * rate**self.lam_exp

    def size_distribution(self, diameters: np.ndarray, rate: float) -> np.ndarray:
        """``N(D)`` (m^-3 mm^-1) at diameters (mm)."""
        return self.n0(rate) * np.exp(-self.lam(rate) * np.asarray(diameters))

    def density(self, rate: float, d_min: float) -> float:
        """Particles per m^3 with diameter above ``d_min`` (mm): ``N0 exp(-Lambda d_min) / Lambda``."""
        lam = self.lam(rate)
        return self.n0(rate) * np.exp(-lam * d_min) / lam


#: Marshall-Palmer rain (water, n = 1.328 at 905 nm).
MARSHALL_PALMER = ParticleModel("rain", 1.328, 8000.0, 0.0, 4.1, -0.21)
#: Marshall-Gunn snow (ice, n = 1.3031 at 905 nm).
MARSHALL_GUNN = ParticleModel("snow", 1.3031, 7600.0, -0.87, 2.55, -0.48)
MODELS = {m.name: m for m in (MARSHALL_PALMER, MARSHALL_GUNN)}


@dataclasses.dataclass(frozen=True)
class LidarParams:
    """LISA's sensor defaults as KITTI-C's ``rain_sim`` / ``snow_sim`` use them."""

    wavelength_nm: float = 905.0
    r_min: float = 0.9  # m, bistatic blind range
    r_max: float = 120.0  # m, sets the detection floor p_min = 0.9 / r_max^2
    divergence: float = 3e-3  # rad
    d_min: float = 0.05  # mm, smallest particle sampled
    range_accuracy: float = 0.09  # m

    @property
    def p_min(self) -> float:
        return 0.9 / self.r_max**2

    @property
    def beam_slope(self) -> float:
        """Beam diameter per metre of range, in mm/m (LISA: ``1e3 tan(div) r``)."""
        return 1e3 * np.tan(self.divergence)


@functools.lru_cache(maxsize=32)
def extinction_backscatter(model: ParticleModel, rate: float, wavelength_nm: float = 905.0) -> tuple[float, float]:
    """``(alpha, beta)`` in 1/m: Mie extinction and backscattering coefficients of the particles."""
    diameters, q_ext, q_back = mie_table(model.refractive_index, wavelength_nm)
    n_d = model.size_distribution(diameters, rate)
    w = 1e-6 * np.pi / 4.0 * diameters**2 * n_d
    return float(np.trapezoid(w * q_ext, diameters)), float(np.trapezoid(w * q_back, diameters))


def fresnel(refractive_index: float) -> float:
    """Normal-incidence Fresnel reflectance ``|(m - 1) / (m + 1)|^2``."""
    return abs((refractive_index - 1.0) / (refractive_index + 1.0)) ** 2


@dataclasses.dataclass(frozen=True)
class _Table:
    """Expected particle counts above a power threshold, cumulative over particle range."""

    log_t: np.ndarray  # (nT,) log thresholds
    r: np.ndarray  # (nR,) particle ranges from r_min
    cum: np.ndarray  # (nT, nR) expected particles brighter than T within [r_min, r]


_N_T, _R_STEP = 384, 0.1


@functools.lru_cache(maxsize=32)
def _count_table(model: ParticleModel, rate: float, lidar: LidarParams) -> _Table:
    alpha, _ = extinction_backscatter(model, rate, lidar.wavelength_nm)
    lam = model.lam(rate)
    rho = model.density(rate, lidar.d_min)
    f = fresnel(model.refractive_index)
    t_max = f / lidar.r_min**2  # no particle is brighter than this
    log_t = np.linspace(np.log(lidar.p_min), np.log(t_max), _N_T)
    r = np.arange(lidar.r_min, lidar.r_max * 1.5 + _R_STEP, _R_STEP)
    power_cap = f * np.exp(-2.0 * alpha * r) / r**2  # A(r_p): a particle filling the beam
    ratio = np.exp(log_t)[:, None] / power_cap[None, :]  # T / A
    d0 = lidar.beam_slope * r[None, :] * np.sqrt(np.minimum(ratio, 1.0))  # mm
    tail = np.exp(-lam * np.maximum(d0 - lidar.d_min, 0.0)) * (ratio < 1.0)
    line_density = rho * np.pi * np.tan(lidar.divergence) ** 2 / 4.0 * r**2  # particles per m
    integrand = line_density[None, :] * tail
    cum = np.concatenate(
        [np.zeros((_N_T, 1)), np.cumsum(0.5 * (integrand[:, 1:] + integrand[:, :-1]) * _R_STEP, axis=1)], axis=1
    )
    log.debug("LISA %s count table at %g mm/h: alpha=%.3g/m", model.name, rate, alpha)
    return _Table(log_t, r, cum.astype(np.float32))


def _interp_rows(table: _Table, log_t: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Bilinear lookup of ``table.cum`` at (log T, r) per point."""
    ft = np.clip((log_t - table.log_t[0]) / (table.log_t[1] - table.log_t[0]), 0, len(table.log_t) - 1.000001)
    fr = np.clip((r - table.r[0]) / _R_STEP, 0, len(table.r) - 1.000001)
    it, ir = ft.astype(np.int64), fr.astype(np.int64)
    wt, wr = ft - it, fr - ir
    c = table.cum
    lo = c[it, ir] * (1 - wr) + c[it, ir + 1] * wr
    hi = c[it + 1, ir] * (1 - wr) + c[it + 1, ir + 1] * wr
    return lo * (1 - wt) + hi * wt


def lisa(
    points: np.ndarray,
    rate: float,
    model: ParticleModel,
    rng: np.random.Generator,
    lidar: LidarParams = LidarParams(),
    *,
    intensity_scale: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Rain or snow on a point cloud, LISA "strongest" mode.

    Args:
        points: (N, C>=4) x, y, z, intensity, extra channels (kept unchanged).
        rate: rain rate / water-equivalent snowfall rate (mm/h), > 0.
        model: :data:`MARSHALL_PALMER` or :data:`MARSHALL_GUNN`.
        rng: random generator.
        lidar: sensor parameters.
        intensity_scale: multiplier bringing the intensity to [0, 1] (1/255 for nuScenes).

    Returns:
        ``(points_out, labels)``: (N, C) float32 in input order and (N,) int8 labels
        (0 lost, 1 object return, 2 particle return). Lost rows are zeros; drop them with
        ``points_out[labels != 0]``.
    """
    if rate <= 0:
        raise ValueError(f"LISA rate must be > 0 mm/h, got {rate}")
    pts = np.asarray(points)
    n = len(pts)
    out = np.zeros(pts.shape, dtype=np.float32)
    labels = np.zeros(n, dtype=np.int8)
    if n == 0:
        return out, labels
    xyz = pts[:, :3].astype(np.float64)
    refl = pts[:, 3].astype(np.float64) * intensity_scale
    r = np.linalg.norm(xyz, axis=1)
    alpha, _ = extinction_backscatter(model, rate, lidar.wavelength_nm)
    f = fresnel(model.refractive_index)
    table = _count_table(model, rate, lidar)

    with np.errstate(divide="ignore", invalid="ignore"):
        p_hard = refl * np.exp(-2.0 * alpha * r) / r**2  # r = 0: inf (kept) or nan (0/0: lost)
    thresh = np.maximum(p_hard, lidar.p_min)
    # LISA's particle count: expected number in the cone, probabilistically rounded
    rho = model.density(rate, lidar.d_min)
    mu = np.where(r > lidar.r_min, rho * np.pi * np.tan(lidar.divergence) ** 2 * r**3 / 12.0, 0.0)
    n_total = np.floor(mu) + (rng.random(n) < mu - np.floor(mu))
    above = np.zeros(n)
    cand = (r > lidar.r_min) & (np.log(thresh) < table.log_t[-1])
    above[cand] = _interp_rows(table, np.log(thresh[cand]), r[cand])
    q = np.divide(above, mu, out=np.zeros(n), where=mu > 0)
    k = rng.binomial(n_total.astype(np.int64), np.clip(q, 0.0, 1.0))

    scattered = k > 0
    r_new = r.copy()
    refl_new = refl * np.exp(-2.0 * alpha * r)
    if scattered.any():
        rp, pp = _bright_particles(table, k[scattered], thresh[scattered], r[scattered],
                                   alpha, f, model.lam(rate), lidar, rng)
        r_new[scattered] = rp
        refl_new[scattered] = pp * rp**2  # reflectance: the particle power without 1/r^2
    objects = ~scattered & (p_hard >= lidar.p_min)
    snr = p_hard[objects] / lidar.p_min
    r_new[objects] = r[objects] + rng.normal(0.0, lidar.range_accuracy / np.sqrt(2.0 * snr))
    labels[objects] = OBJECT
    labels[scattered] = SCATTERED
    kept = labels != LOST
    scale = np.divide(r_new, r, out=np.ones(n), where=r > 0)
    out[kept, :3] = (xyz[kept] * scale[kept, None]).astype(np.float32)
    out[kept, 3] = (refl_new[kept] / intensity_scale).astype(np.float32)
    out[kept, 4:] = pts[kept, 4:]
    return out, labels


def _bright_particles(
    table: _Table,
    counts: np.ndarray,
    thresh: np.ndarray,
    r: np.ndarray,
    alpha: float,
    f: float,
    lam: float,
    lidar: LidarParams,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """The strongest of ``counts[j]`` particles brighter than ``thresh[j]`` in the beam of point j.

    Ranges come from the tabulated CDF of the threshold row just below ``thresh`` (a superset of
    the event), diameters from the exponential tail above that row's ``d_0``; draws whose exact
    power is not above ``thresh`` are redrawn (rejection), so accepted draws follow the exact
    conditional law up to the range binning.

    Returns:
        ``(range_m, power)`` of the strongest particle, each (len(counts),).
    """
    owner = np.repeat(np.arange(len(counts)), counts)
    step = table.log_t[1] - table.log_t[0]
    row = np.clip(np.floor((np.log(thresh) - table.log_t[0]) / step).astype(np.int64), 0, len(table.log_t) - 1)
    t_row = np.exp(table.log_t[row])
    rp = np.empty(len(owner))
    pp = np.empty(len(owner))
    todo = np.arange(len(owner))
    for _ in range(64):  # acceptance is high (rows are 1.6 % apart); bounded for safety
        o = owner[todo]
        rows, r_o = row[o], r[o]
        target = rng.random(todo.size) * _interp_r(table, rows, r_o)
        j = np.clip(_row_searchsorted(table.cum, rows, target), 1, len(table.r) - 1)
        c0, c1 = table.cum[rows, j - 1], table.cum[rows, j]
        frac = np.divide(target - c0, c1 - c0, out=np.full(todo.size, 0.5), where=c1 > c0)
        cand_r = np.minimum(table.r[j - 1] + frac * _R_STEP, r_o)
        cap = f * np.exp(-2.0 * alpha * cand_r) / cand_r**2
        bd = lidar.beam_slope * cand_r
        d0 = bd * np.sqrt(np.minimum(t_row[o] / cap, 1.0))
        cand_d = np.maximum(d0, lidar.d_min) + rng.exponential(1.0 / lam, todo.size)
        cand_p = cap * np.minimum((cand_d / bd) ** 2, 1.0)
        ok = cand_p > thresh[o]
        if _ == 63:  # practically unreachable: keep the last draws rather than loop on
            ok[:] = True
        rp[todo[ok]], pp[todo[ok]] = cand_r[ok], cand_p[ok]
        todo = todo[~ok]
        if todo.size == 0:
            break
    # strongest particle per point: sort by (owner, -power), take each owner's first
    order = np.lexsort((-pp, owner))
    first = order[np.r_[0, np.flatnonzero(np.diff(owner[order])) + 1]]
    return rp[first], pp[first]


def _interp_r(table: _Table, rows: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Linear lookup of ``table.cum[rows]`` at range ``r`` per entry."""
    fr = np.clip((r - table.r[0]) / _R_STEP, 0, len(table.r) - 1.000001)
    ir = fr.astype(np.int64)
    w = fr - ir
    return table.cum[rows, ir] * (1 - w) + table.cum[rows, ir + 1] * w


def _row_searchsorted(cum: np.ndarray, rows: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Per entry, ``searchsorted(cum[rows[i]], target[i])`` (left) on non-decreasing rows, by
    a vectorized bisection (no (M, nR) temporary)."""
    lo = np.zeros(len(rows), dtype=np.int64)
    hi = np.full(len(rows), cum.shape[1], dtype=np.int64)
    while np.any(lo < hi):
        mid = (lo + hi) // 2
        go_right = cum[rows, np.minimum(mid, cum.shape[1] - 1)] < target
        active = lo < hi
        lo = np.where(active & go_right, mid + 1, lo)
        hi = np.where(active & ~go_right, mid, hi)
    return lo
