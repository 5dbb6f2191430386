"""Shaping the propagated input noise: whitening and N-fold symmetrization (paper section 8.5).

Whitening (:func:`whitening_shortfall`, :func:`whitening_noise`) tops the propagated
noise power up to white noise of a requested variance; N-fold symmetrization, the
cheaper alternative (:func:`symmetrized_power`, :func:`symmetrization_shortfall`,
:func:`symmetrizing_noise`), adds only what makes it N-fold symmetric plus white noise
up to the requested variance.  Powers follow the normalisation of
:mod:`shera_dask.noise.propagation` (``E|rfft2|^2``, not divided by ``M^2``).
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from .kinds import SHORTFALL_ACTIONS
from .propagation import noise_summary

__all__ = [
    "whitening_shortfall",
    "whitening_noise",
    "symmetrized_power",
    "symmetrization_shortfall",
    "symmetrizing_noise",
]


# --------------------------------------------------------------------------- whitening


def whitening_shortfall(propagated_power, target_variance, *, check: bool = False) -> np.ndarray:
    """How far the propagated noise exceeds white noise of ``target_variance``.

    Returns
    -------
    ndarray (...)
        ``max_k power/M^2 - target_variance`` per variant (counts^2); > 0 means
        whitening to ``target_variance`` is impossible.

    Raises
    ------
    InputError
        With ``check=True``, if any variant has a positive shortfall; the
        message gives the largest one, the variant and the wavenumber.
    """
    power = np.asarray(propagated_power, dtype=np.float64)
    M = power.shape[-2]
    density = power / M ** 2
    short = density.max(axis=(-2, -1)) - float(target_variance)
    if check and np.any(short > 0):
        worst = np.unravel_index(np.argmax(density - float(target_variance)), density.shape)
        ky, kx = worst[-2], worst[-1]
        ky_signed = ky if ky <= M // 2 else ky - M
        raise InputError(
            f"cannot whiten to variance {float(target_variance):.6g}: the propagated input noise exceeds it by "
            f"up to {float(short.max()):.6g} counts^2 (spectral density {float(density[worst]):.6g}) at output "
            f"wavenumber (kx, ky) = ({kx}, {ky_signed}) x 2pi/{M} rad/pixel"
            + (f", variant {tuple(int(i) for i in worst[:-2])}" if len(worst) > 2 else "")
            + "; request a variance of at least "
            f"{float(density.max()):.6g} or flag the galaxy (noise.on_shortfall: flag)")
    return short


def whitening_noise(propagated_power, target_variance: float, rng: np.random.Generator, *,
                    on_shortfall: str = "raise") -> np.ndarray:
    """The noise field that tops propagated noise up to white noise.

    A stationary Gaussian field whose power is ``M^2 target_variance -
    propagated_power``: added to an image holding the propagated noise, the
    total noise has the flat power ``M^2 target_variance`` of white noise of
    that variance (per-pixel variance ``target_variance`` on average).

    Whitening acts on the power spectrum only.  It makes stationary noise
    white; noise that fills only part of the output stamp (an input stamp
    zero padded to less than the output footprint) stays non-stationary and
    keeps a coherent part in its k-k covariance: pad with noise
    (``noise.padding: noise``) when whitening.

    Parameters
    ----------
    propagated_power : ndarray (..., M, M//2+1)
        Expected output power (:func:`propagated_noise_power`), counts^2.
    target_variance : float
        Requested white-noise variance per output pixel, counts^2.
    rng : numpy.random.Generator
    on_shortfall : {"raise", "flag"}
        Where the requested level is below the propagated power: raise
        :class:`InputError` with the largest shortfall, or add nothing at
        those wavenumbers (the caller flags the galaxy with
        :func:`whitening_shortfall`).

    Returns
    -------
    ndarray (..., M, M) float64
        Real-space field, counts (square output grids only).
    """
    power = _checked_power(propagated_power, on_shortfall, "whitening_noise")
    M = power.shape[-2]
    if on_shortfall == "raise":
        whitening_shortfall(power, target_variance, check=True)
    topup = np.clip(float(target_variance) - power / M ** 2, 0.0, None)  # spectral density, counts^2
    return _gaussian_field(topup, rng)


def _checked_power(propagated_power, on_shortfall: str, caller: str) -> np.ndarray:
    """The propagated power as float64 (..., M, M//2+1) of a square grid; checks ``on_shortfall``."""
    power = np.asarray(propagated_power, dtype=np.float64)
    M = power.shape[-2]
    if power.shape[-1] != M // 2 + 1:
        raise InputError(f"{caller}: power shape {power.shape} is not an rfft2 of a square grid")
    if on_shortfall not in SHORTFALL_ACTIONS:
        raise InputError(f"{caller}: on_shortfall must be one of {SHORTFALL_ACTIONS}, got {on_shortfall!r}")
    return power


def _gaussian_field(density, rng: np.random.Generator) -> np.ndarray:
    """Stationary periodic Gaussian field (..., M, M) of spectral density ``density`` (..., M, M//2+1), counts^2."""
    M = density.shape[-2]
    white = rng.standard_normal(density.shape[:-1] + (M,))
    return np.fft.irfft2(np.sqrt(density) * np.fft.rfft2(white, axes=(-2, -1)), s=(M, M), axes=(-2, -1))


# --------------------------------------------------------------------------- symmetrization


def _check_order(order) -> int:
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 4 or order % 2:
        raise InputError(f"symmetrization order must be an even integer >= 4, got {order!r}")
    return int(order)


def _full_plane(power, M: int) -> np.ndarray:
    """The full (..., M, M) spectrum of an rfft2 half-plane (..., M, M//2+1) of a real field: P(-k) = P(k)."""
    full = np.empty(power.shape[:-1] + (M,))
    h = M // 2 + 1
    full[..., :h] = power
    kx = np.arange(h, M)
    full[..., kx] = power[..., (-np.arange(M) % M)[:, None], (M - kx)[None, :]]
    return full


def _periodic_bilinear(full, fy, fx) -> np.ndarray:
    """Bilinear interpolation of a periodic (..., M, M) grid at fractional indices (fy, fx) (any shape)."""
    M = full.shape[-1]
    y0, x0 = np.floor(fy), np.floor(fx)
    ty, tx = fy - y0, fx - x0
    y0, x0 = y0.astype(int) % M, x0.astype(int) % M
    y1, x1 = (y0 + 1) % M, (x0 + 1) % M
    return ((1 - ty) * (1 - tx) * full[..., y0, x0] + (1 - ty) * tx * full[..., y0, x1]
            + ty * (1 - tx) * full[..., y1, x0] + ty * tx * full[..., y1, x1])


def symmetrized_power(propagated_power, order: int) -> np.ndarray:
    """The smallest N-fold symmetric power at or above the propagated noise power.

    At every output frequency ``k`` the result is the largest propagated power
    over the members of ``k``'s orbit under the rotations by ``2 pi j / N``
    (j = 0..N-1) that lie in the band of the grid (``|kx|, |ky| <= pi``).
    The orbit's in-band members share one value, so the power is unchanged by
    every rotation of the group that keeps a frequency in the band.  The
    correlation function of real noise is always symmetric under 180 degrees
    (``P(-k) = P(k)``), hence N even: rotations by ``pi + theta`` add nothing to
    rotations by ``theta``.

    What is exact: the rotations by multiples of 90 degrees map the DFT grid
    onto itself (and the band, the square, onto itself; for even M the Nyquist
    row and column onto each other, as the periodic grid identifies +pi with
    -pi), so for ``N = 4`` the result is exactly 4-fold symmetric on the grid,
    and for N divisible by 4 the 90-degree part of the group is exact.  No other
    rotation maps grid frequencies onto grid frequencies: the propagated power
    at those rotated frequencies is interpolated bilinearly from the grid
    (accurate where the power varies slowly over a grid spacing 2 pi / M), and
    in the corners of the band (``|k| > pi``) some rotated copies leave the band
    and are not part of the orbit there.

    Parameters
    ----------
    propagated_power : ndarray (..., M, M//2+1)
        Expected output power (:func:`propagated_noise_power`), counts^2.
    order : int
        N, even, >= 4.

    Returns
    -------
    ndarray (..., M, M//2+1), >= ``propagated_power`` everywhere.
    """
    order = _check_order(order)
    power = np.asarray(propagated_power, dtype=np.float64)
    M = power.shape[-2]
    if power.ndim < 2 or power.shape[-1] != M // 2 + 1:
        raise InputError(f"symmetrized_power: power shape {power.shape} is not an rfft2 of a square grid")
    full = _full_plane(power, M)
    fy = np.fft.fftfreq(M, 1.0 / M)[:, None] * np.ones((1, M // 2 + 1))    # signed, grid units
    fx = np.arange(M // 2 + 1, dtype=float)[None, :] * np.ones((M, 1))
    out = power.copy()
    for j in range(1, order // 2):
        if (4 * j) % order == 0:   # a multiple of 90 degrees: an exact grid permutation
            quarter = (4 * j) // order
            ry, rx = fy, fx
            for _ in range(quarter):
                ry, rx = rx, -ry
            val = full[..., np.rint(ry).astype(int) % M, np.rint(rx).astype(int) % M]
            out = np.maximum(out, val)
            continue
        th = 2.0 * np.pi * j / order
        rx = fx * np.cos(th) - fy * np.sin(th)
        ry = fx * np.sin(th) + fy * np.cos(th)
        inband = (np.abs(rx) <= M / 2 + 1e-9) & (np.abs(ry) <= M / 2 + 1e-9)
        out = np.where(inband, np.maximum(out, _periodic_bilinear(full, ry, rx)), out)
    return out


def symmetrization_shortfall(propagated_power, order: int, target_variance, *, check: bool = False) -> np.ndarray:
    """How far N-fold symmetrized propagated noise exceeds the requested variance.

    Returns
    -------
    ndarray (...)
        Per-pixel variance of the symmetrized noise (:func:`symmetrized_power`,
        mean over k of ``power / M^2``) minus ``target_variance`` (counts^2); > 0
        means the symmetrized noise alone is noisier than requested.

    Raises
    ------
    InputError
        With ``check=True``, if any variant has a positive shortfall.
    """
    sym = symmetrized_power(propagated_power, order)
    var = noise_summary(sym)["noise_variance"]
    short = var - float(target_variance)
    if check and np.any(short > 0):
        worst = np.unravel_index(np.argmax(short), short.shape) if short.ndim else ()
        raise InputError(
            f"cannot symmetrize ({order}-fold) at variance {float(target_variance):.6g}: the symmetrized "
            f"propagated input noise has variance {float(np.max(var)):.6g} counts^2"
            + (f" (variant {tuple(int(i) for i in worst)})" if worst else "")
            + f"; request a variance of at least {float(np.max(var)):.6g} or flag the galaxy "
            "(noise.on_shortfall: flag)")
    return short


def symmetrizing_noise(propagated_power, order: int, target_variance: float, rng: np.random.Generator, *,
                       on_shortfall: str = "raise") -> np.ndarray:
    """The noise field that makes propagated noise N-fold symmetric at a given per-pixel variance.

    A stationary Gaussian field of power ``symmetrized_power - propagated_power``
    (the least noise that makes the total N-fold symmetric) plus white noise of
    variance ``target_variance - v_sym`` (``v_sym`` the per-pixel variance of
    the symmetrized noise): added to an image holding the propagated noise, the
    total noise power is ``symmetrized_power + M^2 (target_variance - v_sym)``,
    N-fold symmetric (not white) with mean per-pixel variance
    ``target_variance``.  The cheaper alternative to :func:`whitening_noise`:
    it adds only ``v_sym - v_prop`` where whitening adds ``max_k P/M^2 - v_prop``.

    Like whitening this acts on the power spectrum only (pad with noise).  The
    kernel's output stamp is a cut-out of its larger internal grid: there the
    propagated noise keeps its stationary correlation function, and the added
    field (periodic on the stamp) adds its own, so the total correlation
    function at lag d is N-fold symmetric up to the propagated correlation
    beyond ``M - |d|`` (the periodic power's wrap-around).  The squared DFT of a
    finite cut-out is the Fejer-smoothed power (:func:`cropped_noise_power`),
    which is not symmetric where the propagated power changes over 2 pi / M;
    the tests therefore check the symmetry on the correlation function.

    Parameters
    ----------
    propagated_power : ndarray (..., M, M//2+1)
        Expected output power (:func:`propagated_noise_power`), counts^2.
    order : int
        N, even, >= 4 (:func:`symmetrized_power` says what is exact).
    target_variance : float
        Requested per-pixel variance of the total background noise, counts^2.
    rng : numpy.random.Generator
    on_shortfall : {"raise", "flag"}
        Where ``v_sym > target_variance``: raise :class:`InputError`, or add
        the symmetrizing part only (the noise is symmetric and noisier than
        requested; the caller flags the galaxy with :func:`symmetrization_shortfall`).

    Returns
    -------
    ndarray (..., M, M) float64
        Real-space field, counts.
    """
    power = _checked_power(propagated_power, on_shortfall, "symmetrizing_noise")
    M = power.shape[-2]
    sym = symmetrized_power(power, order)
    short = noise_summary(sym)["noise_variance"] - float(target_variance)
    if on_shortfall == "raise" and np.any(short > 0):
        symmetrization_shortfall(power, order, target_variance, check=True)   # raises with the message
    white_part = np.clip(-short, 0.0, None)[..., None, None]
    added = np.clip(sym - power, 0.0, None) / M ** 2 + white_part     # spectral density, counts^2
    return _gaussian_field(added, rng)
