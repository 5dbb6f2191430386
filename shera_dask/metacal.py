"""Metacalibration images on the exact kernel: deconvolve, shear by +-step, reconvolve (same pixel grid).

Metacalibration (Huff & Mandelbaum 2017; Sheldon & Huff 2017) measures a shape
estimator's response to shear on the data itself: the observed image is
deconvolved by its PSF, sheared by a small ``step`` in each component and
reconvolved by a slightly larger PSF.  That is SHERA's operation (paper
section 5, eqs. ``E:f``, ``E:pdkern``, ``E:linshearft``) with input and output
on the same pixel grid, and :func:`metacal_images` runs it through
:func:`shera_dask.kernel.reconvolve`: the image's and the PSF's transforms are
the DTFTs of the finite stamps evaluated exactly at the sheared frequencies
(type-2 non-uniform FFT), with no interpolant and no resampling.  The five
images of one input are one kernel call (the opposite shears share their
frequencies, see :func:`shera_dask.kernel.rotation_classes`); the PSF's
transforms, the frequency plan and the reconvolution PSF are computed once
per PSF and stamp shape and shared by every image that has that PSF.

Everything here is in pixels: the kernel runs at pixel scale 1, frequencies
are in radians per pixel.

The reconvolution PSF
---------------------
Every PSF in this package is an *effective* PSF (the pixel response included),
and so is the reconvolution PSF: the images are the deconvolved, sheared galaxy
convolved with it and sampled at the pixel centres, with no further pixel.
Its transform is ``G_T(k) = G_0(k) B(k) W(k)``:

* ``G_0``, by ``psf_kind``:

  - ``"dilate"``: the input PSF dilated by ``s = 1 + 2|step|`` about its centre
    pixel, ``G_0(k) = G(s k)`` with ``G`` the DTFT of the PSF stamp (the stamp's
    band-limited interpolant stretched by ``s``).  Nothing is removed: the
    pixel response is dilated with the rest.  (ngmix removes the pixel from its
    interpolated PSF, dilates, and convolves with the pixel again, which
    dilates the optical part only.)
  - ``"gauss"``: the narrowest round Gaussian whose transform is nowhere above
    the input PSF's at the sheared frequencies of the five images,
    ``exp(-sigma^2 |k|^2 / 2) <= min_j |G(S_j^-1 k)|``, over the frequencies of
    a grid twice as fine as the PSF stamp's where the PSF's transform is above
    the threshold c below: the Gaussian is no narrower than the PSF in any
    direction, so it passes the same noise-gain test as a user's PSF.  For a
    Gaussian PSF of covariance C this is ``sigma^2 = lambda_max(C) (1 + |step|)^2``
    to first order; for PSFs with wider wings (Kolmogorov, Moffat) it is set by
    the lowest frequencies (the wings).  This is not ngmix's criterion (the
    Gaussian whose transform is 3e-3 where the PSF's first drops below 1e-2):
    that one ignores the PSF's ellipticity and the shear, and is above a
    Kolmogorov PSF's transform at low and middle frequencies (by up to 9% on
    the default 0.7"/0.2" target), i.e. it amplifies the noise there.
  - a 2-D array: the user's reconvolution PSF (same pixel scale, any shape,
    normalised to unit sum), refused (:class:`~shera_dask.errors.BandLimitError`)
    where its noise gain ``max |G_T(k) / G(S_j^-1 k)|`` over the five images
    exceeds :data:`shera_dask.kernel.NOISE_GAIN_TOL` (1 + 1e-6): it would then be
    sharper than the input PSF at some frequency and amplify the noise there.

* ``B``, the box ``|k_x|, |k_y| <= pi / s`` (:func:`band_edge`).  The sheared
  deconvolution reads the input at ``q = S^-1 k``; inside the box ``q`` stays in
  the input's Nyquist square for ``|g| <= step``, so the input is never read
  where it carries no information (its DTFT there repeats lower frequencies).

* ``W(k) = Y(G_0(k))``, the pseudo-deconvolution filter ``Y = 1 / (1 + |c / G|^20)``
  (paper eq. ``E:f``) applied to the reconvolution PSF's own transform: ``G_T`` is
  cut where ``G_0`` is below ~c.  The kernel deconvolves the input PSF with the same
  filter and threshold, and undoes it (divides by G exactly) wherever its filter at
  the sheared frequency is above 1e-8; a reconvolution PSF no broader than the input
  PSF is below c wherever the input PSF is, so G_T is negligible wherever the kernel
  could not divide, and all five images have exactly the effective PSF ``G_T``
  (verified per PSF by the kernel's band-limit bound, which must be below 1e-7, and
  its noise gain, which must not exceed 1 + 1e-6).  Left to the kernel's filter
  alone, each sheared image would have a slightly different, sheared effective PSF
  where the input PSF is below c.

The threshold c is a property of the PSF stamp: the smallest of
:data:`THRESHOLD_LADDER` at which the dilated PSF (``G(s k) B W``) passes those two
tests.  For a clean, well-sampled PSF it is 1e-8 (``W = 1`` to 1e-8 wherever ``G_0``
is above 1e-8); a PSF stamp whose transform is dominated by its truncation ringing
at high frequencies (41 x 41 stamps of a Kolmogorov PSF: |G_stamp - G| up to 2.5e-3
of G(0)) needs 1e-3 to 3e-3, and the images then lack the frequencies where the stamp
is no longer a PSF's transform.  SHERA's 0.5 cuts the dilated PSF where it still has
20% of its power (images wrong by 1e-2 of their peak).  The measurements are in
``docs/estimators.md``.

The ``psf`` output is ``G_T`` sampled at the pixels of the input PSF's grid,
computed by the same kernel machinery as the images (a point source through
``G_T``), so it is exactly the PSF of the images.
"""

from __future__ import annotations

import hashlib
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from . import kernel, stamps
from .errors import BandLimitError, InputError
from .fourier import dtft, output_frequencies, stamp_dtft
from .psf import TargetPSF

__all__ = ["METACAL_TYPES", "PSF_KINDS", "DEFAULT_STEP", "THRESHOLD_LADDER", "METACAL_WRAP_MARGIN",
           "ReconvolutionPSF", "MetacalOperation", "metacal_images", "metacal_shears", "metacal_operation",
           "band_edge"]

#: the images :func:`metacal_images` returns, in order (``psf`` besides)
METACAL_TYPES = ("noshear", "1p", "1m", "2p", "2m")
#: the built-in reconvolution PSFs (besides a user's array)
PSF_KINDS = ("dilate", "gauss")
#: the default shear step (Sheldon & Huff 2017)
DEFAULT_STEP = 0.01
#: pseudo-deconvolution thresholds c tried, smallest first, for a PSF stamp (see the module docstring;
#: the measurements behind it: benchmarks/metacal_accuracy.py and docs/estimators.md)
THRESHOLD_LADDER = (1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 3e-3, 1e-2)
#: target FWHMs of margin on the kernel's internal grid (the kernel's default is 3).  Against a margin
#: of 10: |de| <= 2.4e-8 and |dR| <= 1.0e-5 for exponential galaxies of half-light radius 1-4 px on
#: 41 x 41 stamps (Kolmogorov 0.8"/0.2"), 1.4-2x fewer frequencies than a margin of 3
#: (|dR| <= 1.0e-6); 0.5 FWHM: |dR| up to 2.7e-5, none (periodic stamp): 3.3e-4
METACAL_WRAP_MARGIN = 1.0
#: exponent n of the filter Y (SHERA's)
_EXPONENT = kernel.PD_EXPONENT
#: operations (reconvolution PSF, threshold, sampled PSF) kept by :func:`metacal_operation`
OPERATION_CACHE_SIZE = 8
_OPERATIONS: "OrderedDict[tuple, MetacalOperation]" = OrderedDict()
_OPERATIONS_LOCK = threading.Lock()


def metacal_shears(step: float) -> np.ndarray:
    """The shears (g1, g2) of :data:`METACAL_TYPES`: (0, 0), (+step, 0), (-step, 0), (0, +step), (0, -step)."""
    s = float(step)
    return np.array([[0.0, 0.0], [s, 0.0], [-s, 0.0], [0.0, s], [0.0, -s]])


def band_edge(step: float) -> float:
    """Half-side (rad/pixel) of the square outside which every reconvolution PSF is zero: pi / (1 + 2|step|)."""
    return math.pi / (1.0 + 2.0 * abs(float(step)))


def check_step(step) -> float:
    """``step`` as a float in (0, 0.5), or :class:`InputError`."""
    try:
        value = float(step)
    except (TypeError, ValueError):
        raise InputError(f"metacal step must be a number, got {step!r}") from None
    if isinstance(step, bool) or not (np.isfinite(value) and 0.0 < value < 0.5):
        raise InputError(f"metacal step must be a number in (0, 0.5), got {step!r}")
    return value


def _jacobians(step: float) -> np.ndarray:
    """Observed -> intrinsic maps of the five images, (5, 2, 2)."""
    return kernel.jacobians(metacal_shears(step))[:, 0]


def _taper(g0: np.ndarray, threshold: float) -> np.ndarray:
    """``W = Y(G_0) = 1 / (1 + |threshold / G_0|^20)``: the pseudo-deconvolution filter (paper eq. ``E:f``)
    of the reconvolution PSF's own transform (0 where G_0 = 0)."""
    return kernel.pseudo_deconvolution_filter(g0, threshold, _EXPONENT)


@dataclass(eq=False)
class ReconvolutionPSF(TargetPSF):
    """A metacal reconvolution PSF on the input's own pixel grid (scale 1: frequencies in rad/pixel).

    ``G_T(k) = G_0(k) B(k) W(k)`` (module docstring): ``G_0`` the DTFT of ``array`` at ``stretch * k``
    (a stamp, dilated by ``stretch``) or, with ``array`` None, ``exp(-sigma^2 |k|^2 / 2)``; ``B`` the box
    ``|k_x|, |k_y| <= band``; ``W = Y(G_0)`` the filter of ``G_0`` itself at ``threshold``.  ``psf`` (the
    input PSF) and ``step`` are recorded with it (its content, for the kernel's caches).  Build one with
    :func:`metacal_operation`.
    """

    array: np.ndarray | None
    stretch: float
    sigma: float
    band: float
    psf: np.ndarray
    step: float
    threshold: float
    kind: str
    scale: float = 1.0
    _cache: dict = field(default_factory=dict, repr=False)

    def _base(self, kx, ky, separable: bool) -> np.ndarray:
        if self.array is None:
            return np.exp(-0.5 * self.sigma ** 2 * (kx * kx + ky * ky)).astype(complex)
        if separable:
            return stamp_dtft(self.array, kx * self.stretch, ky * self.stretch, 1.0)
        return dtft(self.array, kx * self.stretch, ky * self.stretch)

    def fourier(self, kx, ky) -> np.ndarray:
        kx, ky = np.broadcast_arrays(np.asarray(kx, float), np.asarray(ky, float))
        inside = (np.abs(kx) <= self.band) & (np.abs(ky) <= self.band)
        out = np.zeros(kx.shape, complex)
        if inside.any():
            x, y = kx[inside], ky[inside]
            g0 = self._base(x, y, False)
            out[inside] = g0 * _taper(g0, self.threshold)
        return out

    def fourier_grid(self, size: int) -> np.ndarray:
        found = self._cache.get(size)
        if found is None:
            kx, ky = output_frequencies(size, 1.0)
            inside = (np.abs(ky) <= self.band) & (np.abs(kx) <= self.band)
            kxx, kyy = np.broadcast_arrays(kx, ky)
            found = np.zeros(inside.shape, complex)
            g0 = self._base(kx, ky, True)[inside]
            found[inside] = g0 * _taper(g0, self.threshold)
            found.flags.writeable = False
            if len(self._cache) >= 16:
                self._cache.pop(next(iter(self._cache)))
            self._cache[size] = found
        return found

    @property
    def fwhm(self) -> float:
        found = self._cache.get("fwhm")
        if found is None:
            if self.array is None:
                found = self.sigma * 2.0 * math.sqrt(2.0 * math.log(2.0))
            else:
                found = stamps.fwhm_from_moments(self.array) * self.stretch
            self._cache["fwhm"] = found
        return found

    def describe(self) -> dict:
        out = {"kind": f"metacal {self.kind}", "band": self.band, "threshold": self.threshold, "step": self.step}
        if self.array is None:
            out["sigma"] = self.sigma
        else:
            out.update(shape=list(self.array.shape), stretch=self.stretch)
        return out


@dataclass(frozen=True)
class MetacalOperation:
    """Everything :func:`metacal_images` needs for one PSF, step and kind (shared by its images).

    Attributes
    ----------
    target : ReconvolutionPSF
    psf : ndarray (my, mx)
        The input PSF, unit sum.
    step : float
    threshold : float
        The pseudo-deconvolution threshold c chosen for the PSF (:data:`THRESHOLD_LADDER`).
    psf_out : ndarray (my, mx)
        The reconvolution PSF sampled on the input PSF's grid (read-only).
    noise_gain : float
        ``max |G_T(k) / G(S_j^-1 k)|`` over the five images (the kernel's ``noise_gain``).
    band_limit_excess : float
        The kernel's band-limit bound for these images (largest pixel error / flux).
    passed : bool
        Noise gain and band-limit bound within the kernel's tolerances.
    """

    target: ReconvolutionPSF
    psf: np.ndarray
    step: float
    threshold: float
    psf_out: np.ndarray
    noise_gain: float
    band_limit_excess: float
    passed: bool
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def images(self, image: np.ndarray) -> np.ndarray:
        """The five metacal images (5, ny, nx) of one finite image (ny, nx) with this PSF."""
        ny, nx = image.shape
        size = max(ny, nx)
        rec = kernel.reconvolve(image, self.psf, self.target, _jacobians(self.step), pixel_scale=1.0, size=size,
                                threshold=self.threshold, wrap_margin=METACAL_WRAP_MARGIN)
        y0, x0 = size // 2 - ny // 2, size // 2 - nx // 2
        return rec.images[:, y0:y0 + ny, x0:x0 + nx]

    def noise_transfer(self, size: int) -> np.ndarray:
        """``|H(k)|^2`` of the noshear image on the ``(size, size//2+1)`` real-FFT grid: the factor by which
        the operation multiplies the power of the input noise (``G_T / G`` where the kernel divides);
        read-only, computed once per size."""
        found = self._cache.get(("transfer", size))
        if found is None:
            kx, ky = output_frequencies(size, 1.0)
            g = stamp_dtft(self.psf, kx, ky, 1.0)
            factor, _ = kernel.deconvolution_factor(g, self.threshold, _EXPONENT)
            found = np.abs(self.target.fourier_grid(size) * factor) ** 2
            found.flags.writeable = False
            self._cache[("transfer", size)] = found
        return found

    def psf_moments(self) -> dict:
        """Adaptive moments of :attr:`psf_out` (HSM's first pass from the stamp centre), computed once."""
        found = self._cache.get("psf_moments")
        if found is None:
            # not at the top: shera_dask.measurement imports this module (measurement.metacal) from its
            # __init__, which importing measurement.hsm runs first: a cycle
            from .measurement.hsm import adaptive_moment_arrays

            ny, nx = self.psf_out.shape
            found = adaptive_moment_arrays(self.psf_out[None], np.full(1, 0.5 * (nx - 1)), np.full(1, 0.5 * (ny - 1)))
            self._cache["psf_moments"] = found
        return found


def _check(target: ReconvolutionPSF, psf: np.ndarray, step: float):
    """The kernel's noise gain and band-limit bound of the five images (image-independent: a PSF's)."""
    rec = kernel.reconvolve(psf, psf, target, _jacobians(step), pixel_scale=1.0, size=max(psf.shape),
                            threshold=target.threshold, wrap_margin=METACAL_WRAP_MARGIN)
    gain = float(np.max(rec.noise_gain))
    excess = float(np.max(rec.band_limit_excess))
    return gain, excess, gain <= kernel.NOISE_GAIN_TOL and excess <= kernel.BAND_LIMIT_TOL


def _ladder_threshold(psf: np.ndarray, step: float) -> float:
    """The smallest threshold of :data:`THRESHOLD_LADDER` at which the dilated PSF passes the kernel's
    noise-gain and band-limit tests (the last one if none does).

    The tests are those of :class:`shera_dask.kernel.Reconvolution` (``noise_gain``,
    ``band_limit_excess``), evaluated here as the kernel does on the internal grid of a PSF-sized image,
    from one transform of the PSF at the five sheared frequency sets for all thresholds;
    :func:`metacal_operation` then checks the chosen one with the kernel itself.
    """
    s = 1.0 + 2.0 * abs(step)
    band = band_edge(step)
    probe = ReconvolutionPSF(psf, s, 0.0, band, psf, step, THRESHOLD_LADDER[0], "dilate")   # (its FWHM)
    grid = kernel.internal_grid_size(psf.shape, _jacobians(step), pixel_scale=1.0, target=probe,
                                     size=max(psf.shape), wrap_margin=METACAL_WRAP_MARGIN)
    kx, ky = output_frequencies(grid, 1.0)
    kxx, kyy = np.broadcast_arrays(kx, ky)
    inside = (np.abs(kxx) <= band) & (np.abs(kyy) <= band)
    g0 = np.abs(stamp_dtft(psf, kx * s, ky * s, 1.0)[inside])
    column = np.broadcast_to(np.arange(grid // 2 + 1), kxx.shape)[inside]
    plane = np.where((column == 0) | (2 * column == grid), 1.0, 2.0) / float(grid) ** 2
    inv_t = np.linalg.inv(_jacobians(step)).swapaxes(-1, -2)
    x, y = kxx[inside], kyy[inside]
    gc = dtft(psf, inv_t[:, 0, 0, None] * x + inv_t[:, 0, 1, None] * y,
                     inv_t[:, 1, 0, None] * x + inv_t[:, 1, 1, None] * y)            # (5, P)
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = np.where(np.abs(gc) > 0, 1.0 / np.abs(gc), 0.0)
    for threshold in THRESHOLD_LADDER:
        filt = kernel.pseudo_deconvolution_filter(gc, threshold, _EXPONENT)
        gt = g0 * _taper(g0, threshold)
        keep = gt >= kernel.GT_NEGLIGIBLE
        below = filt < kernel.Y_FLOOR
        gain = np.max(gt * np.where(below, filt, 1.0) * inverse, where=keep, initial=0.0)
        excess = np.max(np.sum(np.where(below & keep, plane * gt * (1.0 - filt), 0.0), axis=1))
        if gain <= kernel.NOISE_GAIN_TOL and excess <= kernel.BAND_LIMIT_TOL:
            return threshold
    return THRESHOLD_LADDER[-1]


def _gauss_sigma(psf: np.ndarray, step: float, threshold: float) -> float:
    """The narrowest round Gaussian below the PSF's transform at the five sheared frequencies (see the
    module docstring), on a grid twice as fine as the stamp's, where the PSF's transform is above
    ``threshold`` (pixels)."""
    n = 2 * max(psf.shape) + 1
    kx, ky = output_frequencies(n, 1.0)
    kxx, kyy = np.broadcast_arrays(kx, ky)
    band = band_edge(step)
    keep = (np.abs(kxx) <= band) & (np.abs(kyy) <= band) & ((kxx != 0) | (kyy != 0))
    kxx, kyy = kxx[keep], kyy[keep]
    inv_t = np.linalg.inv(_jacobians(step)).swapaxes(-1, -2)
    qx = inv_t[:, 0, 0, None] * kxx + inv_t[:, 0, 1, None] * kyy
    qy = inv_t[:, 1, 0, None] * kxx + inv_t[:, 1, 1, None] * kyy
    g = np.abs(dtft(psf, qx, qy)).min(axis=0)
    above = g > threshold
    if not above.any():
        raise InputError("metacal psf_kind='gauss': the PSF's transform is below the threshold everywhere")
    sigma2 = np.max(-2.0 * np.log(np.minimum(g[above], 1.0)) / (kxx[above] ** 2 + kyy[above] ** 2))
    return math.sqrt(max(sigma2, 1e-6) * (1.0 + 1e-6))


def _content(array: np.ndarray) -> tuple:
    arr = np.ascontiguousarray(array, float)
    return arr.shape, hashlib.sha1(arr.view(np.uint8)).digest()


def metacal_operation(psf: np.ndarray, step: float = DEFAULT_STEP, psf_kind="dilate") -> MetacalOperation:
    """The reconvolution PSF, threshold and checks for a unit-sum PSF stamp (cached by content).

    Parameters
    ----------
    psf : ndarray (my, mx)
        The input's effective PSF, finite, unit sum.
    step : float
        The shear step.
    psf_kind : {"dilate", "gauss"} or ndarray (ty, tx)
        See the module docstring; an array is normalised to unit sum.

    Returns
    -------
    MetacalOperation
        ``passed`` False where no threshold of :data:`THRESHOLD_LADDER` gives the dilated PSF a noise
        gain within tolerance, or where the chosen reconvolution PSF fails the kernel's checks (a user
        array sharper than the input PSF somewhere).

    Raises
    ------
    InputError
        An unknown kind, a bad user array, a PSF without usable transform ("gauss").
    """
    if isinstance(psf_kind, str):
        if psf_kind not in PSF_KINDS:
            raise InputError(f"metacal psf_kind must be one of {', '.join(PSF_KINDS)} or a 2-D array, "
                             f"got {psf_kind!r}")
        kind, user = psf_kind, None
    else:
        user, _ = stamps.normalised_psf(psf_kind, "metacal reconvolution PSF")
        kind = "array"
    step = float(step)
    key = (kind, step, _content(psf), None if user is None else _content(user))
    with _OPERATIONS_LOCK:
        found = _OPERATIONS.get(key)
        if found is not None:
            _OPERATIONS.move_to_end(key)
            return found
    psf = np.array(psf, float)
    psf.flags.writeable = False
    s = 1.0 + 2.0 * abs(step)
    band = band_edge(step)
    threshold = _ladder_threshold(psf, step)
    if kind == "dilate":
        target = ReconvolutionPSF(psf, s, 0.0, band, psf, step, threshold, "dilate")
    elif kind == "gauss":
        target = ReconvolutionPSF(None, 1.0, _gauss_sigma(psf, step, threshold), band, psf, step, threshold, "gauss")
    else:
        user.flags.writeable = False
        target = ReconvolutionPSF(user, 1.0, 0.0, band, psf, step, threshold, "array")
    target = kernel.canonical_target(target)
    gain, excess, passed = _check(target, psf, step)
    # the PSF of the images: a point source through the kernel, on the grid of a PSF-sized image's
    grid = kernel.internal_grid_size(psf.shape, _jacobians(step), pixel_scale=1.0, target=target,
                                     size=max(psf.shape), wrap_margin=METACAL_WRAP_MARGIN)
    delta = np.ones((1, 1))
    point = kernel.reconvolve(delta, delta, target, np.eye(2)[None], pixel_scale=1.0, size=grid,
                              pseudo_deconvolve=False, wrap_margin=METACAL_WRAP_MARGIN).images[0]
    my, mx = psf.shape
    psf_out = np.ascontiguousarray(point[grid // 2 - my // 2:grid // 2 - my // 2 + my,
                                         grid // 2 - mx // 2:grid // 2 - mx // 2 + mx])
    psf_out.flags.writeable = False
    op = MetacalOperation(target, psf, step, threshold, psf_out, gain, excess, passed)
    with _OPERATIONS_LOCK:
        _OPERATIONS[key] = op
        while len(_OPERATIONS) > OPERATION_CACHE_SIZE:
            _OPERATIONS.popitem(last=False)
    return op


def refusal_message(op: MetacalOperation) -> str:
    """Why ``op`` failed its checks (for :class:`BandLimitError` and logs)."""
    what = {"dilate": "the dilated PSF", "gauss": "the round Gaussian", "array": "the reconvolution PSF array"}
    kind = op.target.kind
    if op.noise_gain > kernel.NOISE_GAIN_TOL:
        if kind == "array":
            return (f"metacal: {what[kind]} is sharper than the input PSF at some frequency (noise gain "
                    f"max |G_target / G_psf| = {op.noise_gain:.6g} > {kernel.NOISE_GAIN_TOL:.7g}): it would amplify "
                    "the noise; give a broader reconvolution PSF")
        return (f"metacal: {what[kind]} amplifies the noise (gain {op.noise_gain:.6g}) even at the pseudo-"
                f"deconvolution threshold {op.threshold:g}: the PSF stamp's transform is not a PSF's "
                "(noise, or truncation ringing)")
    return (f"metacal: {what[kind]} has power where the input PSF's transform is negligible (bound on the "
            f"pixel error {op.band_limit_excess:.3g} of the flux > {kernel.BAND_LIMIT_TOL:g})")


def metacal_images(image, psf, *, step: float = DEFAULT_STEP, psf_kind="dilate") -> dict:
    """The metacalibration images of one image: deconvolved, sheared by +-step, reconvolved.

    Parameters
    ----------
    image : array_like (ny, nx)
        The observed image, counts per pixel, centre pixel (ny//2, nx//2) (the shear's centre);
        odd or even sides, square or not.
    psf : array_like (my, mx)
        Its effective PSF (pixel response included) on the same pixel grid, any shape,
        normalised to unit sum here.
    step : float
        The shear step, 0 < step < 0.5 (default 0.01).
    psf_kind : {"dilate", "gauss"} or array_like (ty, tx)
        The reconvolution PSF: the input PSF dilated by 1 + 2 step ("dilate", nothing removed),
        the narrowest round Gaussian nowhere above the PSF's transform ("gauss"), or a user's
        stamp on the same pixel grid (see :mod:`shera_dask.metacal`).

    Returns
    -------
    dict of ndarray
        ``noshear``, ``1p``, ``1m``, ``2p``, ``2m`` (ny, nx): the images sheared by (0, 0),
        (+-step, 0), (0, +-step) after the deconvolution, in the input's units; ``psf`` (my, mx):
        the reconvolution PSF sampled on the input PSF's grid.

    Raises
    ------
    InputError
        Non-finite or non-2-D inputs, a PSF without positive sum, a bad step or kind.
    BandLimitError
        The reconvolution PSF would amplify the noise (noise gain above 1 + 1e-6: a user array
        sharper than the PSF somewhere, or a PSF stamp whose transform is noise), or has power
        where the deconvolution cannot recover the galaxy.
    """
    img = stamps.validate_image(image, "metacal image")
    p, _ = stamps.normalised_psf(psf, "metacal PSF")
    op = metacal_operation(p, check_step(step), psf_kind)
    if not op.passed:
        raise BandLimitError(refusal_message(op))
    out = dict(zip(METACAL_TYPES, op.images(img)))
    out["psf"] = op.psf_out.copy()
    return out
