"""Mie efficiencies of homogeneous spheres, vectorized over particle sizes.

The series follows Bohren & Huffman, *Absorption and Scattering of Light by Small Particles*
(1983), Appendix A (``BHMIE``): the logarithmic derivative ``D_n(mx)`` by downward recurrence,
the Riccati-Bessel functions ``psi_n(x)``, ``chi_n(x)`` by upward recurrence, the coefficients
``a_n``, ``b_n`` (B&H eq. 4.88 in the ``D_n`` form), truncated after
``n_stop = x + 4 x^(1/3) + 2`` terms (Wiscombe, Appl. Opt. 19, 1980). Efficiencies:

    Q_ext  = 2/x^2 sum (2n+1) Re(a_n + b_n)
    Q_sca  = 2/x^2 sum (2n+1) (|a_n|^2 + |b_n|^2)
    Q_back = 1/x^2 |sum (2n+1) (-1)^n (a_n - b_n)|^2

Written here rather than taken from PyPI (``miepython`` 3 needs numba, ``PyMieScatt`` is
unmaintained since 2020 and evaluates one size at a time): the recurrences run once over ``n``
with every particle size of the grid processed as one numpy vector, so a 2,000-size table up to
``x = 35,000`` takes about two seconds and is cached per (refractive index, wavelength, grid).
"""
from __future__ import annotations

import functools
import logging

import numpy as np

log = logging.getLogger(__name__)


def mie_efficiencies(m: complex, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Extinction, scattering and backscattering efficiencies of spheres.

    Args:
        m: refractive index of the sphere relative to the medium (imaginary part >= 0 absorbs).
        x: (K,) size parameters ``pi * D / wavelength`` (> 0).

    Returns:
        ``(q_ext, q_sca, q_back)``, each (K,) float64.
    """
    x = np.asarray(x, dtype=np.float64)
    shape = x.shape
    x = x.ravel()
    if x.size == 0:
        empty = np.zeros(shape)
        return empty, empty.copy(), empty.copy()
    if not np.all(np.isfinite(x)) or np.any(x <= 0):
        raise ValueError("mie_efficiencies: size parameters must be finite and > 0")
    m = complex(m)
    order = np.argsort(x, kind="stable")
    xs = x[order]
    z = m * xs
    n_stop = np.floor(xs + 4.0 * np.cbrt(xs) + 2.0).astype(np.int64)
    # Downward start for D_n. Bohren & Huffman start 15 above max(n_stop, |mx|); for large real mx
    # that is far too close to the turning point n ~ |mx| (D_n off by 1e3 at x = 3e4, checked
    # against 40-digit recurrences), so the margin here grows with the turning-point width |mx|^(1/3).
    abs_z = np.abs(z)
    n_start = np.maximum(n_stop, np.ceil(abs_z).astype(np.int64)) + (8 * np.cbrt(abs_z)).astype(np.int64) + 16
    log_derivative = _log_derivative_down(z, n_start, n_stop)

    inv_x = 1.0 / xs
    psi_prev, psi = np.cos(xs), np.sin(xs)  # psi_{-1}, psi_0
    chi_prev, chi = -np.sin(xs), np.cos(xs)  # chi_{-1}, chi_0
    ext = np.zeros(xs.size)
    sca = np.zeros(xs.size)
    back = np.zeros(xs.size, dtype=np.complex128)
    starts = np.searchsorted(n_stop, np.arange(1, int(n_stop[-1]) + 1), side="left")
    for n, s in enumerate(starts.tolist(), start=1):  # particles [s:] still need term n
        p0, p1, c0, c1 = psi_prev[s:], psi[s:], chi_prev[s:], chi[s:]
        f = (2 * n - 1) * inv_x[s:]
        psi_n = f * p1 - p0
        chi_n = f * c1 - c0
        xi_n = psi_n - 1j * chi_n
        xi_1 = p1 - 1j * c1
        d_n = log_derivative[n]  # aligned with the suffix [s:]
        t = n * inv_x[s:]
        da = d_n / m + t
        db = d_n * m + t
        a = (da * psi_n - p1) / (da * xi_n - xi_1)
        b = (db * psi_n - p1) / (db * xi_n - xi_1)
        w = 2 * n + 1
        ext[s:] += w * (a.real + b.real)
        sca[s:] += w * (a.real**2 + a.imag**2 + b.real**2 + b.imag**2)
        back[s:] += (w if n % 2 == 0 else -w) * (a - b)
        p0[:] = p1  # views: psi_{n-1} <- psi_n-1's value before psi is overwritten
        p1[:] = psi_n
        c0[:] = c1
        c1[:] = chi_n
    x2 = xs * xs
    q_ext, q_sca, q_back = (np.empty(xs.size) for _ in range(3))
    q_ext[order] = 2.0 * ext / x2
    q_sca[order] = 2.0 * sca / x2
    q_back[order] = (back.real**2 + back.imag**2) / x2
    return q_ext.reshape(shape), q_sca.reshape(shape), q_back.reshape(shape)


def _log_derivative_down(
    z: np.ndarray, n_start: np.ndarray, n_stop: np.ndarray
) -> dict[int, np.ndarray]:
    """``D_n(z) = psi_n'(z) / psi_n(z)`` by downward recurrence (B&H eq. 4.89), stable for all ``z``.

    Starts each particle at ``D_{n_start} = 0`` and iterates
    ``D_{n-1} = n/z - 1/(D_n + n/z)``. Returns ``{n: D_n}`` for ``1 <= n <= max(n_stop)``, each the
    values for the particles with ``n_stop >= n`` (a suffix of the sorted particles).
    """
    inv_z = 1.0 / z
    current = np.zeros(z.size, dtype=np.complex128)
    out: dict[int, np.ndarray] = {}
    top = int(n_stop[-1])
    n_values = np.arange(int(n_start[-1]), 1, -1)
    active = np.searchsorted(n_start, n_values, side="left").tolist()
    kept = np.searchsorted(n_stop, n_values - 1, side="left").tolist()
    for n, t, k in zip(n_values.tolist(), active, kept):
        q = n * inv_z[t:]
        current[t:] = q - 1.0 / (current[t:] + q)
        if n - 1 <= top:
            out[n - 1] = current[k:].copy()
    return out


@functools.lru_cache(maxsize=8)
def mie_table(
    m: complex,
    wavelength_nm: float = 905.0,
    d_min_mm: float = 1e-6,
    d_max_mm: float = 10.0,
    n_sizes: int = 2000,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mie efficiencies on a log-spaced diameter grid (cached; arrays are read-only).

    The default grid (1 nm to 10 mm, 2,000 sizes, 905 nm) is LISA's (Kilic et al. 2021,
    ``PyMieScatt.MieQ_withDiameterRange(..., nd=2000, logD=True, diameterRange=(1, 1e7))``).

    Returns:
        ``(D, q_ext, q_back)``: (n_sizes,) diameters in mm and the two efficiencies.
    """
    diameters = np.logspace(np.log10(d_min_mm), np.log10(d_max_mm), n_sizes)
    x = np.pi * diameters * 1e6 / wavelength_nm  # D in mm, wavelength in nm
    log.info("computing Mie efficiencies: m=%s, %g nm, %d sizes", m, wavelength_nm, n_sizes)
    q_ext, _, q_back = mie_efficiencies(m, x)
    for a in (diameters, q_ext, q_back):
        a.setflags(write=False)
    return diameters, q_ext, q_back
