"""The kernel's internal periodic grid: its size, its frequencies, and the way back to the stamp.

* :func:`internal_grid_size` -- the side of the grid holding the sheared input
  plus :data:`WRAP_MARGIN_FWHM` target FWHMs (cached).
* :func:`sheared_frequencies`, :func:`output_frequencies_with_aliases` -- the
  output grid's frequencies (aliases of the target PSF included) and the
  sheared input frequencies ``q = A^(-T) k`` they read.
* :func:`plane_weights` -- the weight of each real-FFT bin in sums over the full plane.
* :func:`stamps_from_spectra` -- the output stamps from their spectra: an
  inverse FFT of the grid, or direct sums at the stamp's pixels where the
  grid's side has a large prime factor (:data:`FFT_FRIENDLY_PRIME`).
"""

from __future__ import annotations

import functools

import numpy as np

from ..fourier import output_frequencies
from ..psf import TargetPSF

#: the internal output grid extends this many target-PSF FWHMs beyond the sheared input stamp on each side.
#: With the second-order wrap correction, 3 FWHM leaves 0.2-7e-6 of the peak on the bundled galaxies
#: (vs a 14-FWHM margin), the worst case per target below what the first-order correction left at 4 FWHM
#: (Kolmogorov 0.8": 2.9e-6 vs 4.3e-6, 0.6": 3.9e-6 vs 9.2e-6, Moffat 0.7": 6.7e-6 vs 9.0e-6), on a grid
#: ~20% smaller per side for small stamps (1.3-1.4x faster)
WRAP_MARGIN_FWHM = 3.0


def sheared_frequencies(jac: np.ndarray, size: int, target: TargetPSF, pixel_scale: float):
    """Input-grid frequencies q = A^(-T) k (radians per input pixel) of the output grid and its aliases.

    Returns
    -------
    qx, qy : ndarray (..., A, size, size//2+1)
        For every variant (leading dims of ``jac``) and alias of the target PSF.
    gt : ndarray (A, size, size//2+1)
        The target PSF's transform at the same output frequencies.
    k : ndarray (A, size, size//2+1, 2)
        The output frequencies (kx, ky) in rad/arcsec, aliases included.
    """
    kx, ky = output_frequencies(size, target.scale)
    gt, offsets = target.aliased_fourier_grid(size)
    kxa = kx[np.newaxis] + offsets[:, 0, None, None]  # (A, 1, nh)
    kya = ky[np.newaxis] + offsets[:, 1, None, None]  # (A, size, 1)
    inv_t = np.linalg.inv(jac).swapaxes(-1, -2)  # A^(-T)
    a = inv_t[..., 0, 0, None, None, None]
    b = inv_t[..., 0, 1, None, None, None]
    c = inv_t[..., 1, 0, None, None, None]
    d = inv_t[..., 1, 1, None, None, None]
    qx = (a * kxa + b * kya) * pixel_scale
    qy = (c * kxa + d * kya) * pixel_scale
    k = np.stack(np.broadcast_arrays(kxa, kya), axis=-1)
    return qx, qy, gt, k


def output_frequencies_with_aliases(target: TargetPSF, size: int):
    """All output frequencies, aliases included, as flat lists.

    Returns ``k`` (A * size * (size//2+1), 2) in rad/arcsec and the target
    PSF's transform ``gt`` at them; flat index ``i`` is alias ``i // n`` and
    rfft-grid position ``i % n`` with ``n = size * (size//2+1)``.
    """
    _, _, gt, k = sheared_frequencies(np.eye(2), size, target, 1.0)
    return k.reshape(-1, 2), np.asarray(gt).reshape(-1)


def internal_grid_size(input_shape, jac: np.ndarray, *, pixel_scale: float, target: TargetPSF,
                       size: int, wrap_margin: float = WRAP_MARGIN_FWHM) -> int:
    """Side of the periodic grid the kernel works on before cutting out the ``size`` x ``size`` stamp.

    The output of a discrete Fourier method is periodic.  If its period were
    smaller than the sheared input stamp plus the target PSF's reach, light
    (and the stamp's own truncation edge) from one side would wrap onto the
    other -- an error of ~1e-5 in the ellipticity for realistic HST stamps.
    The grid therefore covers the sheared input's bounding box plus
    ``wrap_margin`` target FWHMs on each side (default :data:`WRAP_MARGIN_FWHM`),
    and is at least ``size``; ``wrap_margin=None`` uses ``size`` itself (a
    periodic stamp, as SHERA's and GalSim's FFTs produce).  The result is odd,
    so that the centre pixel is the grid's symmetry centre.
    """
    if wrap_margin is None:
        return int(size)
    jac = np.ascontiguousarray(jac, float)
    return _cached_grid_size(tuple(int(n) for n in input_shape), jac.tobytes(), float(pixel_scale),
                             float(target.fwhm), float(target.scale), int(size), float(wrap_margin))


@functools.lru_cache(maxsize=256)
def _cached_grid_size(input_shape, jac_bytes, pixel_scale, fwhm, scale, size, wrap_margin) -> int:
    """:func:`internal_grid_size` from hashable arguments (the Jacobians as bytes)."""
    ny, nx = input_shape
    corners = np.array([[sx * (nx // 2 + 0.5), sy * (ny // 2 + 0.5)] for sx in (-1, 1) for sy in (-1, 1)]) * pixel_scale
    inv = np.linalg.inv(np.frombuffer(jac_bytes, float).reshape(-1, 2, 2))  # observed = A^-1 intrinsic
    half = np.abs(np.einsum("vij,cj->vci", inv, corners)).max()
    half += wrap_margin * fwhm
    n = max(int(size), int(np.ceil(2.0 * half / scale)) + 1)
    return n + 1 - n % 2


def plane_weights(bins: np.ndarray, grid: int) -> np.ndarray:
    """Per rfft bin (flat index): 1 / grid^2 times the number of full-plane frequencies it stands for.

    A bin of the half plane stands for itself and its mirror image -k, except on the zero (and, on
    even grids, the Nyquist) column, which holds both halves already.  Summing ``weight * |X(k)|``
    over the bins is then ``(1 / grid^2) sum_k |X(k)|`` over the whole plane: a bound on the largest
    pixel of the image whose spectrum is X.
    """
    column = np.asarray(bins) % (grid // 2 + 1)
    return np.where((column == 0) | (2 * column == grid), 1.0, 2.0) / float(grid) ** 2


#: grids whose sides have no prime factor above this are inverted with an FFT; others (e.g. a prime
#: side, where pocketfft's generic pass is O(n^2) per line) by direct sums at the stamp's pixels only,
#: even where the stamp is the whole grid (28 stamps of 41 x 41: 0.55 ms by sums, 0.85 ms by FFT)
FFT_FRIENDLY_PRIME = 7


def _largest_prime_factor(n: int) -> int:
    n, p, largest = int(n), 2, 1
    while p * p <= n:
        while n % p == 0:
            n //= p
            largest = p
        p += 1
    return max(largest, n) if n > 1 else largest


@functools.lru_cache(maxsize=64)
def _inverse_dft_matrices(grid: int, size: int):
    """Matrices of the inverse real DFT of a ``grid``-periodic spectrum at the stamp's pixels only.

    Returns ``ey`` (size, grid) complex and ``cx``, ``sx`` (grid//2+1, size) real such that the
    stamp is ``(ey @ S).real @ cx - (ey @ S).imag @ sx`` for an rfft-layout spectrum ``S``:
    the central ``size`` x ``size`` pixels of ``fftshift(irfft2(S))``.
    """
    offsets = np.arange(size) - size // 2
    ky = np.fft.fftfreq(grid) * grid
    ey = np.exp(2j * np.pi * np.outer(offsets, ky) / grid) / grid
    kx = np.arange(grid // 2 + 1)
    # the half plane stands for both halves, except the zero and (even grids) Nyquist columns
    weight = np.where((kx == 0) | (2 * kx == grid), 1.0, 2.0) / grid
    phase = 2.0 * np.pi * np.outer(kx, offsets) / grid
    matrices = ey, np.cos(phase) * weight[:, None], np.sin(phase) * weight[:, None]
    for m in matrices:
        m.flags.writeable = False  # cached: shared by every call with this grid and size
    return matrices


def stamps_from_spectra(spectrum: np.ndarray, grid: int, size: int) -> np.ndarray:
    """The central ``size`` x ``size`` pixels of the images with rfft spectra ``spectrum`` (..., grid, grid//2+1)."""
    if _largest_prime_factor(grid) <= FFT_FRIENDLY_PRIME:
        full = np.fft.fftshift(np.fft.irfft2(spectrum, s=(grid, grid)), axes=(-2, -1))
        start = grid // 2 - size // 2
        return full[..., start:start + size, start:start + size]
    ey, cx, sx = _inverse_dft_matrices(grid, size)
    rows = ey @ spectrum
    return rows.real @ cx - rows.imag @ sx
