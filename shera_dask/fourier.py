"""Fourier transforms of finite pixel stamps, exact at any frequency (the bottom layer of the kernel).

The discrete-time Fourier transform (DTFT) of a finite stamp is the transform
of that stamp zero-padded to infinity; evaluating it at the frequencies one
needs replaces any padding or interpolation of a discrete FFT.

* :func:`dtft`, :func:`dtft_stack` -- at arbitrary (sheared, off-grid)
  frequencies, with a type-2 non-uniform FFT (finufft) to ~1e-9 relative
  accuracy (:data:`NUFFT_EPS`).  The input FFT is only as large as the stamp
  (rounded up to a multiple of :data:`NUFFT_SHAPE_STEP` pixels, so that
  similar stamps share finufft plans; times finufft's oversampling); plans are
  kept per thread (:data:`PLAN_CACHE_SIZE`), and a :class:`FoldedPoints` object
  lets a plan keep its points between calls (:func:`dtft_at`).
* :func:`stamp_dtft` -- at rectilinear frequencies, by two matrix products.
* :func:`output_frequencies` -- the real-FFT frequencies of a target stamp;
  :func:`pixel_response` -- the transform of a square pixel.

Frequencies are angular: radians per pixel for :func:`dtft`, radians per
arcsec where a pixel scale is given.  The origin of an N-pixel axis is index
``N // 2``.
"""

from __future__ import annotations

import threading

import finufft
import numpy as np

#: requested relative accuracy of the non-uniform FFTs.  The kernel width it needs sets the speed
#: (1e-7 is ~1.3x faster); the GalSim comparison of tests/test_simulation.py gives the same |de| and
#: shear response (to 3 digits) for 1e-9, 1e-8 and 1e-7.  1e-9 keeps the exactness tests (flux,
#: rotations, linearity) at the 1e-9 level.
NUFFT_EPS = 1e-9
#: stamps with more pixels than this use finufft's low oversampling (1.25; smaller FFT, wider kernel)
NUFFT_LOW_UPSAMPLING_PIXELS = 200 * 200
#: the stamp sides of a NUFFT plan are rounded up to a multiple of this (see `dtft_at`)
NUFFT_SHAPE_STEP = 8
_PLANS = threading.local()
#: finufft plans kept per thread (one per stamp shape and transform count); planning costs ~1 ms a call
PLAN_CACHE_SIZE = 32


def output_frequencies(size: int, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Angular frequencies of the real-FFT grid of a ``size`` x ``size`` stamp.

    Parameters
    ----------
    size : int
        Stamp side in pixels.
    scale : float
        Pixel scale in arcsec/pixel.

    Returns
    -------
    kx, ky : ndarray, shapes (1, size // 2 + 1) and (size, 1)
        Wavenumbers in rad/arcsec, in ``numpy.fft.rfft2`` order (broadcast
        together they give the ``(size, size // 2 + 1)`` grid).
    """
    kx = 2.0 * np.pi * np.fft.rfftfreq(size) / scale
    ky = 2.0 * np.pi * np.fft.fftfreq(size) / scale
    return kx[np.newaxis, :], ky[:, np.newaxis]


def pixel_response(kx, ky, scale: float) -> np.ndarray:
    """Fourier transform of a square top-hat pixel of side ``scale`` arcsec."""
    half = scale / (2.0 * np.pi)
    return np.sinc(np.asarray(kx) * half) * np.sinc(np.asarray(ky) * half)


def stamp_dtft(stamp: np.ndarray, kx, ky, scale: float) -> np.ndarray:
    """Exact DTFT of a stamp (origin at its centre pixel) at rectilinear frequencies.

    Parameters
    ----------
    stamp : ndarray (ny, nx)
        Pixel values.
    kx : ndarray (1, mx) or (mx,)
        Wavenumbers along x in rad/arcsec.
    ky : ndarray (my, 1) or (my,)
        Wavenumbers along y in rad/arcsec.
    scale : float
        Pixel scale of the stamp in arcsec/pixel.

    Returns
    -------
    ndarray (my, mx), complex
        ``sum_{y,x} stamp[y, x] exp(-i (kx (x - cx) + ky (y - cy)) scale)``.
    """
    ny, nx = stamp.shape
    xs = (np.arange(nx) - nx // 2) * scale
    ys = (np.arange(ny) - ny // 2) * scale
    ex = np.exp(-1j * np.outer(np.ravel(kx), xs))  # (mx, nx)
    ey = np.exp(-1j * np.outer(np.ravel(ky), ys))  # (my, ny)
    return ey @ stamp @ ex.T


def dtft(array: np.ndarray, qx, qy, *, eps: float | None = None) -> np.ndarray:
    """Discrete-time Fourier transform of a 2-D stamp at arbitrary frequencies.

    Parameters
    ----------
    array : ndarray (ny, nx), real or complex
        The stamp; its origin is the centre pixel ``(ny // 2, nx // 2)``.
    qx, qy : array_like, broadcastable to a common shape ``S``
        Frequencies in radians per pixel (any value; the DTFT is 2 pi periodic).
    eps : float, optional
        Requested relative accuracy of the non-uniform FFT (default :data:`NUFFT_EPS`).

    Returns
    -------
    ndarray S, complex
        ``sum_{y,x} array[y, x] exp(-i (qx (x - nx//2) + qy (y - ny//2)))``.
    """
    return dtft_stack([array], qx, qy, eps=eps)[0]


def dtft_stack(arrays, qx, qy, *, eps: float | None = None) -> np.ndarray:
    """DTFTs of several stamps (any shapes) at the same frequencies, in one non-uniform FFT.

    The stamps are zero-padded to a common shape with their centre pixels
    aligned, which leaves each DTFT unchanged.

    Returns
    -------
    ndarray (len(arrays),) + S, complex
    """
    return dtft_at(arrays, FoldedPoints.of(qx, qy), eps=eps)


class FoldedPoints:
    """Frequencies folded into [-pi, pi) for finufft, with where the zero frequency is; read-only.

    A kernel call reuses the same object for every galaxy with the same frequency plan and pixel
    scale (cached on the plan), so the finufft plan of a stamp shape keeps its points set between
    calls instead of sorting them again."""

    __slots__ = ("shape", "fx", "fy", "zero")

    @classmethod
    def of(cls, qx, qy):
        qx, qy = np.broadcast_arrays(np.asarray(qx, float), np.asarray(qy, float))
        self = cls()
        self.shape = qx.shape
        # folding is exact, since the DTFT is 2 pi periodic
        self.fx = np.remainder(qx.ravel() + np.pi, 2.0 * np.pi) - np.pi
        self.fy = np.remainder(qy.ravel() + np.pi, 2.0 * np.pi) - np.pi
        self.zero = np.flatnonzero((self.fx == 0.0) & (self.fy == 0.0))
        for a in (self.fx, self.fy, self.zero):
            a.flags.writeable = False
        return self


def dtft_at(arrays, points: FoldedPoints, *, eps: float | None = None) -> np.ndarray:
    """:func:`dtft_stack` at prepared frequencies."""
    shape = points.shape
    if points.fx.size == 0:
        return np.zeros((len(arrays),) + shape, complex)
    # stamps are padded to a multiple of NUFFT_SHAPE_STEP pixels: the DTFT is unchanged, and a run's many
    # stamp shapes share a few finufft plans, which then keep their points between galaxies
    ny = -(-max(a.shape[0] for a in arrays) // NUFFT_SHAPE_STEP) * NUFFT_SHAPE_STEP
    nx = -(-max(a.shape[1] for a in arrays) // NUFFT_SHAPE_STEP) * NUFFT_SHAPE_STEP
    coeffs = np.zeros((len(arrays), ny, nx), complex)
    for i, a in enumerate(arrays):
        y0, x0 = ny // 2 - a.shape[0] // 2, nx // 2 - a.shape[1] // 2
        coeffs[i, y0:y0 + a.shape[0], x0:x0 + a.shape[1]] = a
    plan = _nufft_plan(ny, nx, len(arrays), eps or NUFFT_EPS)
    if getattr(plan, "_shera_points", None) is not points:
        plan.setpts(points.fy, points.fx)
        plan._shera_points = points  # (finufft keeps references to the point arrays it was given)
    out = plan.execute(coeffs if len(arrays) > 1 else coeffs[0]).reshape(len(arrays), -1)
    # the zero frequency is the total flux: make it exact, so fluxes are conserved to round-off
    out[:, points.zero] = coeffs.sum(axis=(-2, -1))[:, None]
    return out.reshape((len(arrays),) + shape)


#: the stamp sides of a NUFFT plan are rounded up to a multiple of this (see `dtft_at`)
NUFFT_SHAPE_STEP = 8
_PLANS = threading.local()
#: finufft plans kept per thread (one per stamp shape and transform count); planning costs ~1 ms a call
PLAN_CACHE_SIZE = 32


def _nufft_plan(ny: int, nx: int, n_trans: int, eps: float):
    """A reusable single-threaded type-2 finufft plan for (n_trans, ny, nx) stamps (per thread)."""
    cache = getattr(_PLANS, "plans", None)
    if cache is None:
        cache = _PLANS.plans = {}
    key = (ny, nx, n_trans, eps)
    plan = cache.get(key)
    if plan is None:
        if len(cache) >= PLAN_CACHE_SIZE:
            cache.pop(next(iter(cache)))
        upsampfac = 1.25 if ny * nx > NUFFT_LOW_UPSAMPLING_PIXELS else 2.0
        plan = cache[key] = finufft.Plan(2, (ny, nx), n_trans=n_trans, eps=eps, isign=-1, nthreads=1,
                                         upsampfac=upsampfac)
    return plan
