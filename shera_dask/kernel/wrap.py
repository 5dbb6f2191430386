"""The far-field wrap-around correction of the kernel's periodic output.

The kernel's output is periodic on its internal grid (:mod:`.grid`); what the
wings of the grid's periodic copies still put into the stamp is subtracted to
second order in the galaxy's size over the grid period:

* :func:`wrap_correction_terms` -- the target PSF's own wrap-around ``W`` and
  its first and second derivatives (cached per target, grid and stamp size);
  :func:`wrap_correction` is ``W`` alone;
* :func:`wrap_coefficients` -- their weights: the sheared, deconvolved galaxy's
  flux, centroid and raw second moments, exact from the stamps' own sums.
"""

from __future__ import annotations

import functools
import weakref

import numpy as np

from ..errors import InputError
from ..psf import TargetPSF
from .targets import canonical_target

#: the far wings of the target PSF that still wrap around the internal grid are subtracted (see
#: :func:`wrap_correction`); the reference they are measured against is periodic on a grid this many
#: times larger (its own wrap is 4^(-11/3) = 0.6% of the correction for Kolmogorov wings)
WRAP_REFERENCE_FACTOR = 4


#: wrap corrections kept per target PSF (keyed by grid and stamp size; one small stamp each)
WRAP_CACHE_PER_TARGET = 256
_WRAP_BY_TARGET: "weakref.WeakKeyDictionary[TargetPSF, dict]" = weakref.WeakKeyDictionary()
#: reference PSFs kept per target (keyed by their period; the central part only)
REFERENCE_CACHE_PER_TARGET = 8
_REFERENCE_BY_TARGET: "weakref.WeakKeyDictionary[TargetPSF, dict]" = weakref.WeakKeyDictionary()


def _reference_periods() -> list:
    """Odd 7-smooth periods (fast FFTs), each >= 1.25 times the previous one: the few reference grids
    that all internal grids share (a workflow meets many grid sizes, each maps to one of these)."""
    smooth = sorted(n for n in (3**a * 5**b * 7**c for a in range(11) for b in range(8) for c in range(6))
                    if n < 10**5)
    ladder = [75]
    for n in smooth:
        if n >= 1.25 * ladder[-1]:
            ladder.append(n)
    return ladder


_LADDER = _reference_periods()


def _reference_period(grid: int) -> int:
    """The reference period for ``grid``: the first of :func:`_reference_periods` >= WRAP_REFERENCE_FACTOR * grid."""
    need = WRAP_REFERENCE_FACTOR * int(grid)
    for n in _LADDER:
        if n >= need:
            return n
    return need + 1 - need % 2


def _sampled_psf(target: TargetPSF, n: int, size: int, *, keep_cached: bool = True) -> np.ndarray:
    """The target PSF sampled on an ``n``-periodic grid (aliases folded), its central ``size`` x ``size``
    pixels (``size`` may exceed ``n``: the period is repeated).  All frequencies are kept (not only
    |G_T| >= :data:`GT_NEGLIGIBLE`, as the kernel does): the difference of two such grids is then the
    wrap-around alone, not a difference of truncations."""
    cached = target.holds_grid(n)
    gt, _ = target.aliased_fourier_grid(n)
    if not keep_cached and not cached:
        target.release_grid(n)  # a one-off large grid: keep the target's cache for the kernel's own grids
    image = np.fft.fftshift(np.fft.irfft2(gt.sum(axis=0), s=(n, n)))
    if size > n:
        image = np.pad(image, (size - n + 1) // 2 + 1, mode="wrap")
    start = image.shape[0] // 2 - size // 2
    return image[start:start + size, start:start + size]


def wrap_correction(target: TargetPSF, grid: int, size: int) -> np.ndarray:
    """The far-field wrap-around of the kernel's ``grid``-periodic output, per unit flux of a point source.

    The periodic output holds, besides the image, the wings of every periodic copy of it.  At the
    grid's period (the sheared input plus :data:`WRAP_MARGIN_FWHM` target FWHMs on each side) those
    copies are far from the stamp, where the image is its total flux times the target PSF to first
    order.  This first-order term is the target PSF sampled on the ``grid``-periodic grid minus the
    same PSF on a period at least :data:`WRAP_REFERENCE_FACTOR` times larger (where its own wrap is
    negligible), at the stamp's pixels; it is term 0 of :func:`wrap_correction_terms`, whose
    derivatives carry the galaxy's centroid and size.  0 for a target stamp smaller than the grid.

    Parameters
    ----------
    target : TargetPSF
    grid : int
        Side of the kernel's internal periodic grid (:func:`internal_grid_size`).
    size : int
        Side of the output stamp, <= grid.

    Returns
    -------
    ndarray (size, size)
        Per unit of total flux; read-only.
    """
    return wrap_correction_terms(target, grid, size)[0]


def wrap_correction_terms(target: TargetPSF, grid: int, size: int) -> np.ndarray:
    """The far-field wrap-around ``W`` of :func:`wrap_correction` and its derivatives, per unit flux.

    A galaxy of light ``g(y)`` (positions from the stamp centre, target pixels) puts
    ``integral g(y) W(x - y) dy`` into output pixel ``x`` through the wrap-around.  ``W`` is smooth
    over the stamp (its peaks are the copies' centres, a grid period away), so to second order in
    the galaxy's size over that distance this is

        F W - m_x dW/dx - m_y dW/dy + (M_xx d2W/dx2 + 2 M_xy d2W/dxdy + M_yy d2W/dy2) / 2

    with F, m and M the galaxy's flux and raw first and second moments (what :func:`reconvolve`
    subtracts: :func:`wrap_coefficients` times these terms).  On bundled galaxies the second-order
    terms take the wrap error at a 4-FWHM margin from 0.4-9e-6 of the peak to 0.02-1.7e-6, at the
    default 3 FWHM from 0.6-68e-6 to 0.2-6.7e-6 (Kolmogorov 0.6-0.8", Moffat 0.7", vs 14 FWHM).
    The derivatives are central differences on the pixel grid (W varies over a grid period, so their
    error is ~1/(12 d^2) of the term at distance d pixels).

    Returns
    -------
    ndarray (6, size, size)
        ``W, dW/dx, dW/dy, d2W/dx2, d2W/dxdy, d2W/dy2`` (x along columns, y along rows, per pixel);
        read-only.
    """
    if not 0 < int(size) <= int(grid):
        raise InputError(f"wrap_correction_terms: the stamp side must be in 1..grid ({grid}), got {size}")
    return wrap_terms(canonical_target(target), int(grid), int(size))


def wrap_terms(target: TargetPSF, grid: int, size: int) -> np.ndarray:
    """:func:`wrap_correction_terms` for a target that is already the canonical one of its content."""
    cache = _WRAP_BY_TARGET.setdefault(target, {})
    found = cache.get((grid, size))
    if found is not None:
        return found
    period = _reference_period(grid)
    references = _REFERENCE_BY_TARGET.setdefault(target, {})
    reference = references.get(period)
    if reference is None:
        # the central part that any grid mapped to this period can ask for (grid <= period / factor),
        # with one more pixel on each side for the derivatives
        side = period // WRAP_REFERENCE_FACTOR + 2
        side += 1 - side % 2
        reference = _sampled_psf(target, period, side, keep_cached=False)
        if len(references) >= REFERENCE_CACHE_PER_TARGET:
            references.pop(next(iter(references)))
        references[period] = reference
    wide = size + 2
    start = reference.shape[0] // 2 - wide // 2
    w = _sampled_psf(target, grid, wide) - reference[start:start + wide, start:start + wide]
    inner = w[1:-1, 1:-1]
    terms = np.stack([
        inner,
        (w[1:-1, 2:] - w[1:-1, :-2]) / 2.0,
        (w[2:, 1:-1] - w[:-2, 1:-1]) / 2.0,
        w[1:-1, 2:] - 2.0 * inner + w[1:-1, :-2],
        (w[2:, 2:] - w[2:, :-2] - w[:-2, 2:] + w[:-2, :-2]) / 4.0,
        w[2:, 1:-1] - 2.0 * inner + w[:-2, 1:-1],
    ])
    terms.flags.writeable = False
    if len(cache) >= WRAP_CACHE_PER_TARGET:
        cache.pop(next(iter(cache)))
    cache[(grid, size)] = terms
    return terms


@functools.lru_cache(maxsize=64)
def _moment_polynomials(n: int) -> np.ndarray:
    """``(1, t, t^2)`` at the pixel offsets ``t`` of a side of ``n`` pixels from its centre pixel: (n, 3)."""
    t = np.arange(n, dtype=float) - n // 2
    out = np.stack([np.ones(n), t, t * t], axis=1)
    out.flags.writeable = False
    return out


def _raw_moments(stamp: np.ndarray):
    """Sum, first and second raw moments of a stamp about its centre pixel (pixels; x = column).

    Returns ``m0`` (float), ``m1`` (2,) = (sum x I, sum y I) and ``m2`` (2, 2)."""
    m = _moment_polynomials(stamp.shape[0]).T @ stamp @ _moment_polynomials(stamp.shape[1])  # sum y^a x^b I
    return float(m[0, 0]), np.array([m[0, 1], m[1, 0]]), np.array([[m[0, 2], m[1, 1]], [m[1, 1], m[2, 0]]])


@functools.lru_cache(maxsize=64)
def _moment_map(jac_bytes: bytes, scale_ratio: float) -> np.ndarray:
    """The linear map from a galaxy's intrinsic raw moments ``(m_x, m_y, M_xx, M_xy, M_yy)`` (input pixels)
    to the weights 1-5 of :func:`wrap_coefficients` of each variant: (V * 5, 5)."""
    jac = np.frombuffer(jac_bytes, float).reshape(-1, 2, 2)
    inv = np.linalg.inv(jac) * scale_ratio       # intrinsic input pixels -> observed output pixels
    per_det = 1.0 / np.abs(np.linalg.det(jac))   # surface brightness is conserved
    out = np.zeros((len(jac), 5, 5))
    out[:, 0:2, 0:2] = -inv                      # -m = -A^-1 m_intrinsic
    a, b, c, d = inv[:, 0, 0], inv[:, 0, 1], inv[:, 1, 0], inv[:, 1, 1]
    # M = A^-1 M_intrinsic A^-T, written out for (M_xx / 2, M_xy, M_yy / 2)
    out[:, 2, 2:] = np.stack([a * a, 2 * a * b, b * b], axis=1) / 2
    out[:, 3, 2:] = np.stack([a * c, a * d + b * c, b * d], axis=1)
    out[:, 4, 2:] = np.stack([c * c, 2 * c * d, d * d], axis=1) / 2
    out *= per_det[:, None, None]
    out = out.reshape(-1, 5)
    out.flags.writeable = False
    return out


def wrap_coefficients(image: np.ndarray, psf: np.ndarray | None, jac: np.ndarray, *, scale_ratio: float,
                      total_flux: np.ndarray) -> np.ndarray:
    """The weights of :func:`wrap_correction_terms` for each variant of a galaxy.

    The galaxy is the input stamp deconvolved of its PSF (``psf=None``: not deconvolved), sheared:
    its raw moments follow from the stamps' own (the moments of a convolution add up binomially, so
    those of ``I / G`` are exact from the sums over the two stamps, whatever their noise), mapped
    through ``A^-1`` onto the output grid.

    Parameters
    ----------
    image : ndarray (ny, nx)
    psf : ndarray (my, mx) or None
    jac : ndarray (V, 2, 2)
        Observed -> intrinsic Jacobians.
    scale_ratio : float
        Input pixel scale over output pixel scale.
    total_flux : ndarray (V,)
        Each variant's flux on the internal grid (the zero-frequency bin), the weight of ``W``.

    Returns
    -------
    ndarray (V, 6)
        ``F, -m_x, -m_y, M_xx / 2, M_xy, M_yy / 2`` (output pixels).
    """
    i0, i1, i2 = _raw_moments(image)
    if psf is None:
        r0, r1, r2 = i0, i1, i2
    else:
        g0, g1, g2 = _raw_moments(psf)
        r0 = i0 / g0
        r1 = (i1 - r0 * g1) / g0
        r2 = (i2 - r0 * g2 - np.outer(r1, g1) - np.outer(g1, r1)) / g0
    jac = np.ascontiguousarray(jac, float)
    moments = np.array([r1[0], r1[1], r2[0, 0], r2[0, 1], r2[1, 1]])
    out = np.empty((len(jac), 6))
    out[:, 0] = total_flux
    out[:, 1:] = (_moment_map(jac.tobytes(), float(scale_ratio)) @ moments).reshape(-1, 5)
    return out
