"""SHERA's pseudo-deconvolution of the HST PSF (paper eq. E:f), as the kernel applies it.

:func:`deconvolution_factor` gives ``T / Y = 1 / G_C`` wherever the filter
``Y = 1 / (1 + |c / G_C|^n)`` is at least :data:`Y_FLOOR`, and keeps ``T``
below it (one compiled pass); :func:`pseudo_deconvolution_filter` is ``Y``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: SHERA's pseudo-deconvolution threshold c and exponent n of Y = 1 / (1 + |c/G_C|^n)
PD_THRESHOLD = 0.5
PD_EXPONENT = 20
#: where the filter Y is below this, the division by Y is not undone (see `reconvolve`): there the
#: output lacks the factor 1 - Y of the galaxy's true transform.  Y = 1e-8 is |G_C| = 0.5 * 10^(-8/20)
#: = 0.199 (SHERA's c = 0.5, n = 20); above it the kernel divides by G_C exactly.
Y_FLOOR = 1e-8


def pseudo_deconvolution_filter(psf_ft, threshold: float = PD_THRESHOLD, exponent: float = PD_EXPONENT):
    """The filter Y(k) = 1 / (1 + |threshold / G_C(k)|^exponent) (paper eq. E:f); 0 where G_C = 0."""
    return deconvolution_factor(psf_ft, threshold, exponent)[1]


def deconvolution_factor(gc, threshold: float, exponent: float):
    """T(q) / Y(q) = 1 / G_C(q) with T = Y / G_C, undoing Y only where it is not vanishingly small.

    Where Y < :data:`Y_FLOOR` the pseudo-deconvolution kernel T is kept as it
    is; there G_T must already be negligible, which the band-limit check verifies.

    Parameters
    ----------
    gc : array_like, complex
        The HST PSF's transform G_C at the frequencies of interest (any shape).

    Returns
    -------
    factor : ndarray, complex, shape of ``gc``
        1 / G_C (times Y where Y < :data:`Y_FLOOR`; 0 where G_C = 0).
    y : ndarray, shape of ``gc``
        The filter Y (0 where G_C = 0).
    """
    gc = np.asarray(gc, np.complex128)
    half = 0.5 * exponent
    even_power = int(half) if half == int(half) and half >= 1 else 0
    factor, y = _deconvolution_factor_flat(gc.ravel(), float(threshold) ** 2, even_power, float(half), Y_FLOOR)
    return factor.reshape(gc.shape), y.reshape(gc.shape)


@njit(cache=True, nogil=True)
def _deconvolution_factor_flat(gc, threshold2, even_power, half_exponent, y_floor):
    """:func:`deconvolution_factor` on a flat array (``threshold2`` = threshold^2; the power
    |threshold / G_C|^exponent as ``(threshold2 / |G_C|^2) ** even_power`` when exponent / 2 is an integer)."""
    factor = np.empty(gc.shape[0], np.complex128)
    filt = np.empty(gc.shape[0])
    for j in range(gc.shape[0]):
        power = gc[j].real * gc[j].real + gc[j].imag * gc[j].imag
        if power > 0.0:
            ratio = threshold2 / power
            y = 1.0 / (1.0 + (ratio ** even_power if even_power > 0 else ratio ** half_exponent))
            scale = (1.0 if y > y_floor else y) / power  # 1 / |G_C|^2 (times Y below the floor)
        else:
            y = 0.0
            scale = 0.0
        factor[j] = gc[j].conjugate() * scale
        filt[j] = y
    return factor, filt
