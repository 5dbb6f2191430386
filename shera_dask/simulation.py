"""One galaxy, all variants: the user-facing :func:`simulate`.

Validates the inputs, chooses the output stamp size, runs the kernel for
every shear x rotation pair at once, checks the band limit and normalises
the flux.  Pure numpy; the Dask workflow calls the same pieces per batch.
"""

from __future__ import annotations

import warnings

import numpy as np

from . import kernel, stamps
from .errors import BandLimitError, InputError
from .psf import StampPSF, TargetPSF

#: target stamps recognised by :func:`as_target_psf` without building a new StampPSF (a copy of each
#: array is kept and compared pixel by pixel)
RECENT_TARGET_STAMPS = 4
_RECENT_STAMPS: list = []


def as_target_psf(target_psf, target_scale: float) -> TargetPSF:
    """A :class:`TargetPSF` from a PSF object or a stamp array at ``target_scale``."""
    if isinstance(target_psf, TargetPSF):
        if not np.isclose(target_psf.scale, target_scale, rtol=1e-9, atol=0):
            raise InputError(f"target PSF has pixel scale {target_psf.scale} but target_scale={target_scale}")
        return kernel.canonical_target(target_psf)
    # the same stamp in every call gives the same object: its moments and plans are computed once.  A
    # stamp equal, pixel for pixel, to a recent one (a loop over galaxies passing the same array) is
    # that one's target without a new object, its validation and its content digest
    array = np.asarray(target_psf)
    for scale, stamp, target in _RECENT_STAMPS:
        if scale == target_scale and stamp.dtype == array.dtype and np.array_equal(stamp, array):
            return target
    target = kernel.canonical_target(StampPSF(array, target_scale, name="target_psf"))
    if len(_RECENT_STAMPS) >= RECENT_TARGET_STAMPS:
        _RECENT_STAMPS.pop(0)
    _RECENT_STAMPS.append((target_scale, array.copy(), target))
    return target


def band_limit_message(result: kernel.Reconvolution, target: TargetPSF, tol: float,
                       gain_tol: float = kernel.NOISE_GAIN_TOL) -> str:
    """Explain which variants break the band limit, naming the PSFs, the bound and the wavenumber."""
    bad = np.argwhere(~result.band_limited)
    psf = f"the target PSF ({target.describe()['kind']}, FWHM {target.fwhm:.3g}\", {target.scale}\"/pixel)"
    head = f"{len(bad)} of {result.band_limited.size} variants violate the band limit: "
    tail = ": the target PSF must be broader than the HST PSF (paper section 5.2)"
    excess = np.nan_to_num(result.band_limit_excess, nan=0.0)
    if excess.max() > tol:
        worst = np.unravel_index(np.argmax(excess), excess.shape)
        kx, ky = result.worst_wavenumber[worst]
        return (f"{head}{psf} has power where the HST PSF's pseudo-deconvolution filter is below "
                f"{kernel.Y_FLOOR:g} (|G_HST| < {kernel.PD_THRESHOLD * kernel.Y_FLOOR ** (1 / kernel.PD_EXPONENT):.2g}),"
                f" largest at k = ({kx:.3g}, {ky:.3g}) rad/arcsec (|k| = {np.hypot(kx, ky):.3g}); the output pixels "
                f"may be wrong by up to {excess[worst]:.3g} of the flux (tolerance {tol:g}){tail}")
    gain = np.nan_to_num(result.noise_gain, nan=0.0)
    return (f"{head}{psf} is sharper than the HST PSF at some frequency: |G_T / G_HST| = {gain.max():.4g} > "
            f"{gain_tol:.7g}, so the HST noise there would be amplified{tail}")


def simulate(image, psf, target_psf, *, pixel_scale, target_scale, shears=((0.0, 0.0),), rotations=(0.0,),
             flux=None, size=None, pseudo_deconvolve=True, band_limit="raise",
             band_limit_tol=kernel.BAND_LIMIT_TOL, kappa=0.0, wrap_margin=kernel.WRAP_MARGIN_FWHM):
    """Simulate noiseless target-resolution images of one galaxy for every shear x rotation.

    Parameters
    ----------
    image : array_like (ny, nx)
        High-resolution galaxy stamp (e.g. HST COSMOS, 0.03"/pixel), counts per
        pixel, centred on pixel (ny//2, nx//2).  Any size, square or not.
    psf : array_like (my, mx)
        Its PSF on the same pixel grid (renormalised to unit sum here).
    target_psf : array_like (ty, tx) or TargetPSF
        Target PSF stamp sampled at ``target_scale`` (already including the
        pixel response), or an analytic :class:`shera_dask.psf.TargetPSF`.
    pixel_scale : float
        Input pixel scale, arcsec/pixel.
    target_scale : float
        Output pixel scale, arcsec/pixel; must exceed ``pixel_scale``.
    shears : sequence of (g1, g2)
        Reduced shears applied after the rotation.
    rotations : sequence of float
        Counter-clockwise rotations of the intrinsic galaxy, degrees.
    flux : float, optional
        Total counts of the unlensed galaxy in the output; None keeps the
        input stamp's sum.  Magnified variants (``kappa != 0``) carry the
        extra flux 1/|det A|; pure shears conserve it exactly.
    size : int, optional
        Output stamp side in target pixels; None applies the paper's rule
        (section 4.1) to the stamp's half-light radius and the target FWHM.
    pseudo_deconvolve : bool
        False shears and convolves the image without removing the HST PSF.
    band_limit : {"raise", "warn", "ignore"}
        What to do when the target PSF is not band-limited well inside the
        HST PSF's support (paper section 5.2): when the bound on the output
        pixel error from the frequencies where the division by the filter is
        not undone exceeds ``band_limit_tol`` of the flux, or the kernel would
        amplify the HST noise at some frequency (see
        :class:`shera_dask.kernel.Reconvolution`).
    band_limit_tol : float
        Largest tolerated bound on the output pixel error / total flux
        (``Reconvolution.band_limit_excess``).
    kappa : float
        Convergence (magnification) applied with every shear.
    wrap_margin : float or None
        Margin (target FWHMs) of the kernel's internal grid around the sheared
        input, which keeps light from wrapping around the periodic FFT grid;
        None makes the output stamp itself the periodic grid (faster; errors of
        ~1e-4 in e for stamps as large as the output, as in SHERA and GalSim).

    Returns
    -------
    ndarray (len(shears), len(rotations), size, size), float64

    Raises
    ------
    InputError
        For non-finite pixels, a PSF with non-positive sum, a target scale not
        larger than the input scale, a bad size or shear.
    BandLimitError
        When ``band_limit="raise"`` and a variant violates the band limit.
    """
    img = stamps.validate_image(image, "galaxy image")
    hst_psf, _ = stamps.normalised_psf(psf, "HST PSF")
    if not (np.isfinite(pixel_scale) and pixel_scale > 0):
        raise InputError(f"pixel_scale must be a positive number of arcsec/pixel, got {pixel_scale}")
    if not (np.isfinite(target_scale) and target_scale > pixel_scale):
        raise InputError(f"target_scale ({target_scale}\"/pixel) must be larger than the input pixel scale "
                         f"({pixel_scale}\"/pixel): shera-dask simulates lower-resolution images")
    if band_limit not in ("raise", "warn", "ignore"):
        raise InputError(f"band_limit must be 'raise', 'warn' or 'ignore', got {band_limit!r}")
    target = as_target_psf(target_psf, target_scale)
    if size is None:
        size = stamps.stamp_size(stamps.half_light_radius(img), target.fwhm, pixel_scale, target_scale)
    elif int(size) != size or size < 1:
        raise InputError(f"size must be a positive integer number of target pixels, got {size}")
    size = int(size)

    jac = kernel.jacobians(shears, rotations, kappa=kappa)
    result = kernel.reconvolve(img, hst_psf, target, jac, pixel_scale=pixel_scale, size=size,
                               pseudo_deconvolve=pseudo_deconvolve, band_limit_tol=band_limit_tol,
                               wrap_margin=wrap_margin)
    if pseudo_deconvolve and not result.band_limited.all() and band_limit != "ignore":
        message = band_limit_message(result, target, band_limit_tol)
        if band_limit == "raise":
            raise BandLimitError(message)
        warnings.warn(message, stacklevel=2)
    images = result.images
    if flux is not None:
        if result.input_flux == 0:
            raise InputError("flux normalisation requested but the input stamp sums to zero")
        images = images * (float(flux) / result.input_flux)
    return images
