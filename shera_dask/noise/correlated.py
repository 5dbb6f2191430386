"""Correlated noise on the input (COSMOS) grid (paper section 6.4).

The bundled COSMOS F814W correlation function (:data:`COSMOS_CF_PATH`,
:func:`cosmos_correlation`), stationary Gaussian fields with a given correlation
function (:func:`correlated_noise`), an estimate of the correlation function from
a stamp's empty pixels (:func:`correlation_from_pixels`), noise padding of an input
stamp (:func:`pad_with_noise`) and the check every correlation function passes
(:func:`check_correlation`).

Correlation functions are 2-D arrays ``xi[dy + c, dx + c]`` (odd size, centre
``c = shape//2``) in counts^2, ``xi(0) =`` the pixel variance, on the grid of the
image they describe.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from astropy.io import fits
from scipy.fft import next_fast_len
from scipy.ndimage import binary_dilation

from ..errors import DataError, InputError

__all__ = [
    "COSMOS_CF_PATH",
    "check_correlation",
    "cosmos_correlation",
    "correlated_noise",
    "correlation_from_pixels",
    "pad_with_noise",
]

#: the measured COSMOS F814W noise correlation function (81 x 81, 0.03"/pixel,
#: relative units: scale it so that its centre is the galaxy's NOISE_VARIANCE)
COSMOS_CF_PATH = Path(__file__).parent.parent / "data" / "cosmos" / "acs_I_unrot_sci_20_cf.fits"


def check_correlation(correlation, name="correlation") -> np.ndarray:
    xi = np.asarray(correlation, dtype=np.float64)
    if xi.ndim != 2 or xi.shape[0] % 2 == 0 or xi.shape[1] % 2 == 0:
        raise InputError(f"{name} must be a 2-D array of odd sizes (centre = zero lag), got shape {xi.shape}")
    if not np.all(np.isfinite(xi)):
        raise InputError(f"{name} has non-finite values")
    c = (xi.shape[0] // 2, xi.shape[1] // 2)
    if xi[c] <= 0:
        raise InputError(f"{name}: zero-lag value (the variance) must be > 0, got {xi[c]!r}")
    return xi


def cosmos_correlation(variance: float | None = None) -> np.ndarray:
    """The COSMOS F814W noise correlation function, 81 x 81 on the 0.03" grid.

    Parameters
    ----------
    variance : float, optional
        Pixel variance (counts^2, e.g. the catalogue's NOISE_VARIANCE) to scale
        the function to; ``None`` returns it normalised to 1 at zero lag.

    Returns
    -------
    ndarray (81, 81)
        ``xi[dy + 40, dx + 40]``; point-symmetrised (the file is symmetric to
        rounding), its power spectrum is positive at all wavenumbers.
    """
    try:
        xi = np.asarray(fits.getdata(COSMOS_CF_PATH), dtype=np.float64)
    except OSError as exc:  # pragma: no cover - package data missing
        raise DataError(f"cannot read the COSMOS correlation function {COSMOS_CF_PATH}: {exc}") from exc
    xi = 0.5 * (xi + xi[::-1, ::-1])
    xi = xi / xi[xi.shape[0] // 2, xi.shape[1] // 2]
    if variance is not None:
        if not (math.isfinite(variance) and variance > 0):
            raise InputError(f"cosmos_correlation: variance must be finite and > 0, got {variance!r}")
        xi = xi * float(variance)
    return xi


def _fast_size(n: int) -> int:
    return int(next_fast_len(int(n), real=True))


def correlated_noise(shape, correlation, rng: np.random.Generator, variance: float | None = None) -> np.ndarray:
    """A stationary Gaussian field with the given correlation function.

    Circulant embedding: on a periodic ``L x L`` grid with ``L >= n + c`` (``c``
    the correlation's half-width) the wrapped correlation function is the exact
    covariance of ``ifft(sqrt(P) fft(white))``, ``P`` its (real, non-negative)
    DFT; the crop to ``shape`` then has covariance ``xi`` exactly at all lags.
    Negative ``P`` (a correlation function that is not positive definite) is
    clipped to 0, which changes the covariance slightly.

    Parameters
    ----------
    shape : (ny, nx)
    correlation : ndarray (odd, odd)
        ``xi[dy + cy, dx + cx]`` in counts^2, point-symmetric.
    rng : numpy.random.Generator
    variance : float, optional
        Rescale ``xi`` so that ``xi(0) = variance``.

    Returns
    -------
    ndarray shape, float64
    """
    xi = check_correlation(correlation)
    if variance is not None:
        xi = xi * (float(variance) / xi[xi.shape[0] // 2, xi.shape[1] // 2])
    ny, nx = (int(shape[0]), int(shape[1]))
    cy, cx = xi.shape[0] // 2, xi.shape[1] // 2
    Ly, Lx = _fast_size(max(ny + cy + 1, 2 * cy + 1)), _fast_size(max(nx + cx + 1, 2 * cx + 1))
    wrapped = np.zeros((Ly, Lx))
    wrapped[: xi.shape[0], : xi.shape[1]] = xi
    wrapped = np.roll(wrapped, (-cy, -cx), axis=(0, 1))
    P = np.clip(np.fft.rfft2(wrapped).real, 0.0, None)
    white = rng.standard_normal((Ly, Lx))
    field = np.fft.irfft2(np.sqrt(P) * np.fft.rfft2(white), s=(Ly, Lx))
    return field[:ny, :nx]


def correlation_from_pixels(image, mask=None, *, max_lag: int = 10, clip: float = 3.0,
                            grow: int = 3) -> np.ndarray:
    """Estimate a noise correlation function from a stamp's empty pixels.

    ``xi(d) = sum_x m(x) m(x+d) I(x) I(x+d) / sum_x m(x) m(x+d)`` (the mean is
    not subtracted: stamps are sky-subtracted), computed with FFTs, for
    ``|dx|, |dy| <= max_lag``; point-symmetrised.

    Parameters
    ----------
    image : ndarray (ny, nx)
        Counts; sky-subtracted.
    mask : bool ndarray (ny, nx), optional
        True for pixels that hold only noise.  Default: pixels not within
        ``grow`` pixels of any pixel above ``clip`` robust sigma (MAD) of the
        stamp.
    max_lag : int
        Half-width of the returned function.

    Returns
    -------
    ndarray (2 max_lag + 1, 2 max_lag + 1)
        counts^2; lags with no pixel pairs are 0.
    """
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2 or not np.all(np.isfinite(img)):
        raise InputError("correlation_from_pixels: image must be a finite 2-D array")
    if mask is None:
        sigma = 1.4826 * np.median(np.abs(img - np.median(img)))
        source = img > clip * sigma
        if grow > 0 and source.any():
            source = binary_dilation(source, iterations=int(grow))
        mask = ~source
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != img.shape:
        raise InputError(f"correlation_from_pixels: mask shape {mask.shape} != image shape {img.shape}")
    if mask.sum() < 100:
        raise InputError(f"correlation_from_pixels: only {int(mask.sum())} empty pixels, too few to estimate "
                         "a correlation function")
    ny, nx = img.shape
    Ly, Lx = _fast_size(ny + max_lag + 1), _fast_size(nx + max_lag + 1)
    m = np.zeros((Ly, Lx)); m[:ny, :nx] = mask
    v = np.zeros((Ly, Lx)); v[:ny, :nx] = img * mask
    Fm, Fv = np.fft.rfft2(m), np.fft.rfft2(v)
    num = np.fft.irfft2(np.abs(Fv) ** 2, s=(Ly, Lx))
    den = np.fft.irfft2(np.abs(Fm) ** 2, s=(Ly, Lx))
    lags = np.arange(-max_lag, max_lag + 1)
    num = num[np.ix_(lags % Ly, lags % Lx)]
    den = np.rint(den[np.ix_(lags % Ly, lags % Lx)])
    xi = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
    return 0.5 * (xi + xi[::-1, ::-1])


def pad_with_noise(image, size: int, correlation, variance: float | None, rng: np.random.Generator) -> np.ndarray:
    """Pad a stamp to ``size x size`` with a noise field of its own statistics.

    The stamp is placed with its centre pixel (index n//2) at ``size//2``; the
    pixels outside it are a stationary Gaussian field with the given
    correlation function (independent of the stamp's own noise, so there is
    no correlation across the stamp's border).

    Parameters
    ----------
    image : ndarray (ny, nx)
        The stamp (counts), ``ny, nx <= size``.
    size : int
        Output size (the kernel's input size N_C).
    correlation : ndarray (odd, odd) or None
        Correlation function on the stamp's grid (e.g.
        :func:`cosmos_correlation`); ``None`` estimates it from the stamp's
        empty pixels (:func:`correlation_from_pixels`).
    variance : float or None
        Rescale the correlation function so its zero lag is this variance (the
        galaxy's NOISE_VARIANCE); ``None`` uses it as given.
    rng : numpy.random.Generator

    Returns
    -------
    ndarray (size, size) float64
    """
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2:
        raise InputError(f"pad_with_noise: image must be 2-D, got shape {img.shape}")
    ny, nx = img.shape
    size = int(size)
    if ny > size or nx > size:
        raise InputError(f"pad_with_noise: stamp {ny}x{nx} is larger than the padded size {size}")
    if correlation is None:
        correlation = correlation_from_pixels(img)
    out = correlated_noise((size, size), correlation, rng, variance=variance)
    y0, x0 = size // 2 - ny // 2, size // 2 - nx // 2
    out[y0:y0 + ny, x0:x0 + nx] = img
    return out
