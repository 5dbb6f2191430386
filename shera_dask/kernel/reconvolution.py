"""The SHERA Fourier reconvolution kernel, evaluated exactly on the target grid.

Given a high-resolution galaxy stamp ``I_C`` and its PSF ``G_C`` (same pixel
scale ``p_C``), a target PSF ``G_T`` (pixel scale ``p_T``, including the
target pixel response) and lensing Jacobians ``A`` (observed -> intrinsic
coordinates, ``x_i = A x_o``), the simulated target image has the Fourier
transform (paper eqs. E:f, E:pdkern, E:linshearft)

    H(k) = G_T(k) / |det A| * I_C(q) T(q) / Y(q),      q = A^(-T) k,
    T(q) = Y(q) / G_C(q),    Y(q) = 1 / (1 + |c / G_C(q)|^n)   (c = 0.5, n = 20),

i.e. the pseudo-deconvolved image sheared, divided by its (sheared)
effective PSF ``Y`` and multiplied by the target PSF.  SHERA evaluated the
sheared spectrum by cubic interpolation on the big high-resolution grid and
then resampled the real-space image with ``congrid``; both steps are
interpolation errors of ~1e-3 (paper section 8.1).

Here nothing is interpolated.  ``H`` is band-limited by ``G_T``, so only the
``N_T x N_T`` frequencies of the output stamp are needed.  At each of them
``I_C(q)`` and ``G_C(q)`` are the discrete-time Fourier transforms of the
*finite* input stamps, evaluated at the sheared, off-grid frequency ``q``
with a type-2 non-uniform FFT (finufft) to ~1e-9 relative accuracy
(:data:`NUFFT_EPS`).  The DTFT of a finite stamp is the transform of that
stamp zero-padded to infinity, so no explicit padding is needed at all: the
input FFT is only as large as the stamp (rounded up to a multiple of 8 pixels,
so that similar stamps share finufft plans; times finufft's oversampling).  The
output stamp then comes from one inverse real DFT: an FFT of the internal
grid, or, where its side has a large prime factor, direct sums at the
stamp's own pixels only.

Everything is vectorised over the variants (shear x rotation): the image
and the PSF (and their exact quarter turns, for 90-degree rotations) are
transformed at all variants' frequencies in one NUFFT call per stamp, and variants
related by quarter turns of the galaxy and of the sky frame (opposite shears)
share those frequencies (:func:`rotation_classes`).  One compiled pass
(numba) then applies the deconvolution and the target PSF and folds the
aliases onto the output spectra.  The result is cut from a periodic grid
that holds the sheared input plus a margin (:func:`internal_grid_size`), and
what the wings of the grid's periodic copies still put into the stamp is
subtracted to second order in the galaxy's size over the grid period (the
target PSF's own wrap-around and its derivatives, weighted by the sheared
galaxy's flux, centroid and second moments: :func:`wrap_correction_terms`).

The band limit (paper section 5.2), for this kernel.  ``T / Y = 1 / G_C`` is
applied wherever ``Y >= Y_FLOOR`` (|G_C| >= 0.199): there the output is the
sheared galaxy times G_T exactly, whatever Y (0.999 or 0.5).  Only where
``Y < Y_FLOOR`` is the filter kept, and the output misses
``G_T(k) (1 - Y(q)) I(q)`` of the galaxy's PSF-free transform I.  With
``|I(q)| <= flux``, every output pixel is wrong by at most ``flux * B``,

    B = (1 / N^2) sum_{k: Y(q) < Y_FLOOR} |G_T(k)| (1 - Y(q))

over the ``N x N`` internal grid's frequencies (aliases included):
:attr:`Reconvolution.band_limit_excess`, flagged above :data:`BAND_LIMIT_TOL`.
The input noise is multiplied by ``|G_T(k) / G_C(q)|`` (``Y / G_C`` below the
floor); its maximum, :attr:`Reconvolution.noise_gain`, is 1 at k = 0 and
must not exceed it (:data:`NOISE_GAIN_TOL`): a larger gain means the target is
sharper than the HST PSF somewhere and the HST noise would be amplified.
"""

from __future__ import annotations

import hashlib
import threading
import weakref
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ..fourier import FoldedPoints, dtft, dtft_at
from ..psf import TargetPSF
from .deconvolution import PD_EXPONENT, PD_THRESHOLD, Y_FLOOR, deconvolution_factor
from .grid import (
    WRAP_MARGIN_FWHM,
    internal_grid_size,
    output_frequencies_with_aliases,
    plane_weights,
    sheared_frequencies,
    stamps_from_spectra,
)
from .targets import canonical_target
from .variants import (
    frame_turn_lookup,
    quarter_turn_classes,
    quarter_turned,
    rotation_classes,
)
from .wrap import wrap_coefficients, wrap_terms

#: default tolerance on the band-limit bound (`Reconvolution.band_limit_excess`): the largest output
#: pixel error, as a fraction of the output's total flux, that the frequencies where the division by Y
#: is not undone can cause.  1e-7 of the flux is ~1e-6 of the peak of a PSF-sized image; a target
#: sharper than the HST PSF gives 1e-2 to 1e-1, a broad one 1e-12 or less (docs/interfaces.md).
BAND_LIMIT_TOL = 1e-7
#: default tolerance on the noise gain (`Reconvolution.noise_gain`): the largest factor by which the
#: kernel multiplies the input's Fourier amplitude, max |G_T(k) / G_C(A^(-T) k)|.  Above 1 the output
#: is sharper than the HST image at some frequency and the HST noise there is amplified.
NOISE_GAIN_TOL = 1.0 + 1e-6  # the gain is 1 at k = 0 (to round-off and NUFFT_EPS)
#: output frequencies (aliases of an analytic target included) where |G_T| (relative to G_T(0) = 1)
#: is below this are not evaluated: each would add at most this fraction of the flux to one output
#: mode, and all of them together at most `Reconvolution.truncation_bound` of the flux to any pixel
GT_NEGLIGIBLE = 1e-8


@dataclass
class Reconvolution:
    """Result of :func:`reconvolve` for one galaxy.

    Attributes
    ----------
    images : ndarray (..., size, size)
        Noiseless target images in input flux units (counts per target pixel
        if the input is in counts); leading dims are those of the Jacobians.
    band_limit_excess : ndarray (...)
        Bound on the largest output pixel error caused by the band limit, as a
        fraction of the image's total flux: ``(1 / N^2) sum_k |G_T(k)| (1 - Y(q))``
        over the output frequencies k of the ``N x N`` internal grid (aliases
        included) where the division by the sheared filter Y(q), q = A^(-T) k, is
        not undone (Y < :data:`Y_FLOOR`).  0 if there are none; NaN without
        pseudo-deconvolution.
    band_limited : ndarray (...) of bool
        ``band_limit_excess <= band_limit_tol`` and ``noise_gain <= noise_gain_tol``:
        the variant satisfies the band-limit condition of paper section 5.2 for
        this kernel.
    worst_wavenumber : ndarray (..., 2)
        (kx, ky) in rad/arcsec of the largest term of ``band_limit_excess`` (NaN if none).
    input_flux : float
        Sum of the input stamp's pixels.
    total_flux : ndarray (...)
        Flux of each simulated image on the whole internal grid (= input_flux / |det A|
        to round-off); the stamp holds this minus what falls outside it.
    grid_size : int
        Side of the internal periodic grid (see :func:`internal_grid_size`).
    noise_gain : ndarray (...)
        Largest factor by which the kernel multiplies the input's Fourier
        amplitude: ``max_k |G_T(k)| |F(q)|`` with F = 1/G_C (Y/G_C below the floor).
        At most 1 for a target broader than the HST PSF at every frequency; NaN
        without pseudo-deconvolution.
    truncation_bound : float
        Bound on the largest output pixel error, as a fraction of the total flux,
        from the frequencies not evaluated at all (|G_T| < :data:`GT_NEGLIGIBLE`):
        ``(1 / N^2) sum |G_T|`` over them (they carry at most the flux each).
    wrap_coefficients : ndarray (..., 6)
        Weights of :func:`wrap_correction_terms` in what was subtracted from the periodic output
        (:func:`wrap_coefficients`; zeros with ``wrap_margin=None``): ``images +
        wrap_coefficients @ terms`` is the periodic grid's central stamp.
    """

    images: np.ndarray
    band_limit_excess: np.ndarray
    band_limited: np.ndarray
    worst_wavenumber: np.ndarray
    input_flux: float
    total_flux: np.ndarray
    grid_size: int
    noise_gain: np.ndarray | None = None
    truncation_bound: float = 0.0
    wrap_coefficients: np.ndarray | None = None


def transfer_function(psf: np.ndarray, target: TargetPSF, jac: np.ndarray, *, pixel_scale: float,
                      size: int, pseudo_deconvolve: bool = True, threshold: float = PD_THRESHOLD,
                      exponent: float = PD_EXPONENT):
    """The linear map from an input stamp's DTFT to the output's real FFT.

    For any input stamp ``I`` on the high-resolution grid, the periodic output on a grid of side
    ``size`` has ``numpy.fft.rfft2(numpy.fft.ifftshift(output, axes=(-2, -1)))`` equal to
    ``(T * dtft(I, qx, qy)).sum(axis=-3)`` (before flux renormalisation); T is 0 where
    |G_T| < :data:`GT_NEGLIGIBLE`, as the kernel does not evaluate those frequencies.
    :func:`reconvolve` returns that periodic image minus ``total_flux * wrap_correction(...)``
    (a rank-one term, ~1e-4 of the peak: the far-field wrap of the flux at k = 0), which this
    map leaves out.  Used to propagate the input's noise through the kernel.

    Parameters
    ----------
    psf : ndarray (my, mx)
        High-resolution PSF, normalised to unit sum.
    target : TargetPSF
        Target PSF (its ``scale`` is the output pixel scale).
    jac : ndarray (..., 2, 2)
        Observed -> intrinsic Jacobians (see :func:`jacobians`).
    pixel_scale : float
        Input pixel scale in arcsec/pixel.
    size : int
        Output stamp side in target pixels.
    pseudo_deconvolve : bool
        False: shear and convolve the input as if it were the intrinsic galaxy
        (the HST PSF is sheared along; STEP2-like, paper section 8.3).

    Returns
    -------
    T : ndarray (..., A, size, size//2+1), complex
        One slice per alias of the target PSF (A = 1 for a stamp; see
        :meth:`shera_dask.psf.TargetPSF.aliased_fourier_grid`); the output's
        real FFT is the sum over the alias axis of ``T * dtft(I, qx, qy)``.
    qx, qy : ndarray (..., A, size, size//2+1)
        Input frequencies in radians per input pixel.
    Y : ndarray (..., A, size, size//2+1) or None
        The sheared pseudo-deconvolution filter (None without pseudo-deconvolution).
    """
    jac = np.asarray(jac, float)
    qx, qy, gt, _ = sheared_frequencies(jac, size, target, pixel_scale)
    det = np.abs(np.linalg.det(jac))[..., None, None, None]
    gt = np.broadcast_to(np.where(np.abs(gt) >= GT_NEGLIGIBLE, gt, 0.0), qx.shape)  # as the kernel evaluates
    if not pseudo_deconvolve:
        return gt / det, qx, qy, None
    factor, y = deconvolution_factor(dtft(psf, qx, qy), threshold, exponent)
    return gt * factor / det, qx, qy, y


@dataclass(frozen=True)
class _FrequencyPlan:
    """What a kernel call needs besides the stamps: the evaluated frequencies and variant classes."""

    k: np.ndarray             # (P, 2) output frequencies (aliases included) where G_T has power, rad/arcsec
    n_freq: int               # rfft bins of the internal grid
    inv_t: np.ndarray         # (U, 2, 2) A^(-T) of the class representatives
    used_turns: list          # quarter turns (0 and/or 1) of the input stamps that are transformed
    slot: np.ndarray          # (V,) position in used_turns of each variant's turn
    rep_of: np.ndarray        # (V,) class of each variant
    points: np.ndarray        # (V, P) evaluated frequency each variant reads
    conjugate: np.ndarray     # (V, P) bool: read the complex conjugate
    gt_over_det: np.ndarray   # (V, P) G_T / |det A|
    abs_gt: np.ndarray        # (P,) |G_T|
    plane_weight: np.ndarray  # (P,) 1 / grid^2 times the number of full-plane frequencies a point stands for
    bins: np.ndarray          # (P,) rfft bin (flat) each frequency folds onto (aliases share bins)
    truncation_bound: float   # (1/grid^2) sum of |G_T| over the frequencies not evaluated
    folded: dict = field(default_factory=dict, compare=False, repr=False)  # pixel scale -> FoldedPoints


#: frequency plans kept per target PSF (keyed by grid size and Jacobians; up to a few MB each)
PLAN_CACHE_PER_TARGET = 8
_PLANS_BY_TARGET: "weakref.WeakKeyDictionary[TargetPSF, dict]" = weakref.WeakKeyDictionary()


def _frequency_plan(target: TargetPSF, grid: int, flat_jac: np.ndarray) -> _FrequencyPlan:
    """The frequencies and variant classes of a kernel call, cached per target PSF.

    Everything here depends only on the target, the internal grid size and the
    Jacobians, which a workflow repeats for every galaxy with the same grid.
    (Keyed by the target object, which :func:`reconvolve` makes the canonical one of
    its content (:func:`canonical_target`): a target must not be changed after use.)
    """
    cache = _PLANS_BY_TARGET.setdefault(target, {})
    key = (int(grid), flat_jac.tobytes())
    plan = cache.get(key)
    if plan is not None:
        return plan
    k_all, gt_all = output_frequencies_with_aliases(target, grid)
    n_freq = grid * (grid // 2 + 1)
    keep = np.abs(gt_all) >= GT_NEGLIGIBLE
    needed, dropped = np.flatnonzero(keep), np.flatnonzero(~keep)
    k, gt = k_all[needed], gt_all[needed]
    det = np.abs(np.linalg.det(flat_jac))[:, None]
    # variants that differ by quarter turns of the galaxy and of the output frame share their
    # frequencies: they are read from the input stamps turned by an exact index permutation, at
    # turned (permuted) output frequencies; a turn by 180 degrees is a complex conjugation
    reps, rep_of, turns, frame_turns = rotation_classes(flat_jac)
    lookup = frame_turn_lookup(np.rint(k * (grid * target.scale / (2.0 * np.pi))), frame_turns)
    if lookup is None:  # |G_T| without 90-degree symmetry: turn the galaxy only
        reps, rep_of, turns = quarter_turn_classes(flat_jac)
        frame_turns = np.zeros_like(turns)
        lookup = {0: (np.arange(len(k)), np.zeros(len(k), bool))}
    used_turns = sorted(set((turns % 2).tolist()))
    plan = _FrequencyPlan(
        k=k, n_freq=n_freq,
        inv_t=np.linalg.inv(flat_jac[reps]).swapaxes(-1, -2),
        used_turns=used_turns,
        slot=np.searchsorted(used_turns, turns % 2).astype(np.int64),
        rep_of=np.asarray(rep_of, np.int64),
        points=np.stack([lookup[s][0] for s in frame_turns]).astype(np.int64),
        conjugate=np.stack([lookup[s][1] for s in frame_turns]) ^ (turns >= 2)[:, None],
        gt_over_det=gt[None, :] / det,
        abs_gt=np.abs(gt),
        plane_weight=plane_weights(needed % n_freq, grid),
        bins=(needed % n_freq).astype(np.int64),
        truncation_bound=float(np.sum(plane_weights(dropped % n_freq, grid) * np.abs(gt_all[dropped]))),
    )
    for array in (plan.k, plan.inv_t, plan.slot, plan.rep_of, plan.points, plan.conjugate,
                  plan.gt_over_det, plan.abs_gt, plan.plane_weight, plan.bins):
        array.flags.writeable = False
    if len(cache) >= PLAN_CACHE_PER_TARGET:
        cache.pop(next(iter(cache)))
    cache[key] = plan
    return plan


@njit(cache=True, nogil=True)
def _assembled_spectrum(values, filt, factor, check_band_limit, slot, rep_of, points, conjugate, gt_over_det,
                        abs_gt, plane_weight, bins, n_freq, y_floor):
    """The output spectra from the (deconvolved) transforms, in one pass over (variant, frequency).

    For variant v and evaluated frequency p: read ``values`` (the image transforms, divided by G_C
    with :func:`deconvolution_factor`) of v's stamp turn and class at
    ``points[v, p]`` (conjugated where ``conjugate``), multiply by G_T / |det A| and add it to rfft
    bin ``bins[p]`` (aliases of an analytic target share bins).  With ``check_band_limit``, also
    returns per variant the band-limit bound ``sum plane_weight |G_T| (1 - Y)`` over the
    frequencies where the filter ``filt`` < ``y_floor`` (the division by Y is not undone there),
    the frequency index of its largest term, and the noise gain ``max |G_T| |factor|``.

    Returns
    -------
    spectrum : ndarray (V, n_freq), complex
    excess : ndarray (V,)
    worst : ndarray (V,) of int
        -1 where no frequency has Y < ``y_floor``.
    gain : ndarray (V,)
    """
    n_var, n_pts = points.shape
    spectrum = np.zeros((n_var, n_freq), np.complex128)
    excess = np.zeros(n_var)
    gain = np.zeros(n_var)
    worst = np.full(n_var, -1, np.int64)
    for v in range(n_var):
        s = slot[v]
        u = rep_of[v]
        largest = 0.0
        for p in range(n_pts):
            j = points[v, p]
            value = values[s, u, j]
            if conjugate[v, p]:
                value = value.conjugate()
            if check_band_limit:
                y = filt[s, u, j]
                if y < y_floor:
                    term = abs_gt[p] * (1.0 - y)
                    excess[v] += plane_weight[p] * term
                    if term > largest:
                        largest = term
                        worst[v] = p
                f = factor[s, u, j]
                amplification = abs_gt[p] * np.sqrt(f.real * f.real + f.imag * f.imag)
                if amplification > gain[v]:
                    gain[v] = amplification
            spectrum[v, bins[p]] += value * gt_over_det[v, p]
    return spectrum, excess, worst, gain


#: deconvolution factors kept for the last few PSFs (keyed by content and frequencies): a stack of
#: images sharing one PSF (metacal's images, their noise fields) transforms it once; a new PSF per call
#: (the workflow's galaxies) costs a digest of its pixels (~10 us)
PSF_FACTOR_CACHE_SIZE = 4
_PSF_FACTORS: dict = {}
_PSF_FACTORS_LOCK = threading.Lock()


def _psf_factors(psf: np.ndarray, used_turns, points: FoldedPoints, threshold: float, exponent: float):
    """:func:`deconvolution_factor` of the PSF's DTFTs (with its quarter turns) at ``points``, cached."""
    arr = np.ascontiguousarray(psf)
    key = (id(points), tuple(used_turns), arr.shape, arr.dtype.str, float(threshold), float(exponent),
           hashlib.sha1(arr.view(np.uint8)).digest())
    with _PSF_FACTORS_LOCK:
        found = _PSF_FACTORS.pop(key, None)
        if found is not None and found[0] is points:  # (the points object itself: ids can be reused)
            _PSF_FACTORS[key] = found  # most recently used last
            return found[1], found[2]
    factor, filt = deconvolution_factor(dtft_at([quarter_turned(arr, t) for t in used_turns], points),
                                         threshold, exponent)
    factor.flags.writeable = False
    filt.flags.writeable = False
    with _PSF_FACTORS_LOCK:
        while len(_PSF_FACTORS) >= PSF_FACTOR_CACHE_SIZE:
            _PSF_FACTORS.pop(next(iter(_PSF_FACTORS)))
        _PSF_FACTORS[key] = (points, factor, filt)
    return factor, filt


def reconvolve(image: np.ndarray, psf: np.ndarray, target: TargetPSF, jac: np.ndarray, *,
               pixel_scale: float, size: int, pseudo_deconvolve: bool = True,
               threshold: float = PD_THRESHOLD, exponent: float = PD_EXPONENT,
               band_limit_tol: float = BAND_LIMIT_TOL, wrap_margin: float | None = WRAP_MARGIN_FWHM,
               noise_gain_tol: float = NOISE_GAIN_TOL) -> Reconvolution:
    """Simulate the target-resolution images of one galaxy for all variants at once.

    Parameters
    ----------
    image : ndarray (ny, nx)
        High-resolution galaxy stamp (any size, need not be square), centred
        on pixel (ny//2, nx//2); finite values (see :mod:`shera_dask.stamps`).
    psf : ndarray (my, mx)
        Its PSF on the same pixel scale, centred on (my//2, mx//2), unit sum.
    target : TargetPSF
        Target PSF, including the target pixel response; ``target.scale`` is
        the output pixel scale.
    jac : ndarray (..., 2, 2)
        Observed -> intrinsic Jacobians, e.g. ``jacobians(shears, rotations)``.
    pixel_scale : float
        Input pixel scale in arcsec/pixel.
    size : int
        Output stamp side in target pixels; the galaxy centre lands on pixel size//2.
    pseudo_deconvolve : bool
        Pseudo-deconvolve the HST PSF (SHERA); False shears the PSF along (STEP2-like).
    threshold, exponent : float
        Parameters of the pseudo-deconvolution filter Y (paper eq. E:f).
    band_limit_tol : float
        Tolerance on the band-limit bound ``band_limit_excess`` (largest pixel error / total flux).
    wrap_margin : float or None
        Target FWHMs of margin around the sheared input on the internal grid
        (see :func:`internal_grid_size`); None: no internal grid, the stamp is
        periodic (faster, with the wrap-around errors of SHERA and GalSim).
    noise_gain_tol : float
        Tolerance on the noise gain max |G_T / G_C| (``noise_gain``).

    Returns
    -------
    Reconvolution
        Images (..., size, size): the central part of the simulated sky,
        computed on a periodic grid holding the sheared input and the target
        PSF's reach (:func:`internal_grid_size`), minus the far-field wrap-around
        of that grid (``wrap_coefficients`` times :func:`wrap_correction_terms`; with
        ``wrap_margin=None`` the stamp is periodic and nothing is subtracted);
        their total flux on that grid is ``sum(image) / |det A|`` exactly,
        whatever the stamp truncation.  Plus band-limit diagnostics.
    """
    jac = np.asarray(jac, float)
    lead = jac.shape[:-2]
    target = canonical_target(target)
    grid = internal_grid_size(np.shape(image), jac, pixel_scale=pixel_scale, target=target, size=size,
                              wrap_margin=wrap_margin)
    flat_jac = jac.reshape(-1, 2, 2)
    plan = _frequency_plan(target, grid, flat_jac)
    k = plan.k
    points = plan.folded.get(float(pixel_scale))
    if points is None:
        qx = (plan.inv_t[:, 0, 0, None] * k[:, 0] + plan.inv_t[:, 0, 1, None] * k[:, 1]) * pixel_scale  # (U, P)
        qy = (plan.inv_t[:, 1, 0, None] * k[:, 0] + plan.inv_t[:, 1, 1, None] * k[:, 1]) * pixel_scale
        points = plan.folded.setdefault(float(pixel_scale), FoldedPoints.of(qx, qy))
    images_turned = [quarter_turned(image, t) for t in plan.used_turns]
    # one NUFFT per stamp (with its turn): padding the image to the PSF's size (or the reverse) for a
    # single call costs more in the larger FFT than the second call does (5-15% of the kernel on
    # COSMOS stamps, whose 65 x 51 PSFs are larger than most galaxy stamps)
    transforms = dtft_at(images_turned, points)  # (n_slots, U, P)
    if pseudo_deconvolve:
        # per (stamp turn, class, frequency): the variants that read a frequency conjugated share it,
        # since the factor depends on G_C only through conj(G_C) / |G_C|^2
        factor, filt = _psf_factors(psf, plan.used_turns, points, threshold, exponent)
        values = transforms * factor
    else:
        values, filt, factor = transforms, np.ones((1, 1, 1)), np.ones((1, 1, 1), complex)
    spectrum, excess, worst_index, gain = _assembled_spectrum(
        values, filt, factor, bool(pseudo_deconvolve), plan.slot, plan.rep_of, plan.points, plan.conjugate,
        plan.gt_over_det, plan.abs_gt, plan.plane_weight, plan.bins, plan.n_freq, Y_FLOOR)
    spectrum = spectrum.reshape(lead + (grid, grid // 2 + 1))
    images = stamps_from_spectra(spectrum, grid, size)
    # the image's sum over the whole periodic grid is its zero-frequency bin
    total_flux = spectrum[..., 0, 0].real.copy()
    if wrap_margin is not None:
        coefficients = wrap_coefficients(image, psf if pseudo_deconvolve else None, flat_jac,
                                         scale_ratio=pixel_scale / target.scale, total_flux=total_flux.reshape(-1))
        terms = wrap_terms(target, grid, int(size))
        images = images - (coefficients @ terms.reshape(6, -1)).reshape(images.shape)
        coefficients = coefficients.reshape(lead + (6,))
    else:
        coefficients = np.zeros(lead + (6,))

    if not pseudo_deconvolve:
        excess = np.full(lead, np.nan)
        gain = np.full(lead, np.nan)
        worst = np.full(lead + (2,), np.nan)
    else:
        excess = excess.reshape(lead)
        gain = gain.reshape(lead)
        worst = np.full(worst_index.shape + (2,), np.nan)
        found = worst_index >= 0
        worst[found] = k[worst_index[found]]
        worst = worst.reshape(lead + (2,))
    return Reconvolution(images=images, band_limit_excess=excess,
                         band_limited=~((excess > band_limit_tol) | (gain > noise_gain_tol)),
                         worst_wavenumber=worst, noise_gain=gain, truncation_bound=plan.truncation_bound,
                         input_flux=float(np.sum(image)), total_flux=total_flux, grid_size=grid,
                         wrap_coefficients=coefficients)
