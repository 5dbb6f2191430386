"""``shera-dask simulate``: one galaxy, one shear and rotation, written to FITS (the IDL code's mode)."""

from __future__ import annotations

import math
import os
import warnings

import numpy as np
from astropy.io import fits

from .. import __version__, stamps
from ..catalog import parse_path_hdu, read_stamp
from ..config import add_noise_arguments, noise_config_from_args
from ..errors import InputError
from ..noise import noise_realizations
from ..psf import StampPSF, analytic_psf_from_string
from ..simulation import simulate
from ..stamps import stamp_pedestal
from . import DefaultsHelpFormatter, add_command

#: the analytic --target-psf profiles (KIND:FWHM...)
ANALYTIC_KINDS = ("gaussian", "kolmogorov", "moffat")


def add_parser(subparsers) -> None:
    p = add_command(
        subparsers, "simulate",
        "Pseudo-deconvolve a high-resolution galaxy stamp of its PSF, rotate and shear it, reconvolve it with a "
        "target PSF and sample it on the target pixel grid. Writes a float FITS image whose header records every "
        "input.",
        formatter_class=DefaultsHelpFormatter,
    )
    p.add_argument("--image", required=True, metavar="PATH[:HDU]", help="high-resolution galaxy stamp")
    p.add_argument("--psf", required=True, metavar="PATH[:HDU]", help="its PSF, on the same pixel scale")
    p.add_argument("--pixel-scale", required=True, type=float, metavar="S", help="input pixel scale, arcsec/pixel")
    p.add_argument("--target-psf", required=True, metavar="PATH[:HDU]|KIND:FWHM[:BETA][:g1=G1][:g2=G2]",
                   help="target PSF stamp sampled at --target-scale (already including the pixel), or an "
                        "analytic profile: gaussian:FWHM, kolmogorov:FWHM, moffat:FWHM[:BETA] (arcsec), "
                        "optionally sheared by the PSF shear g1, g2 (e.g. moffat:0.7:beta=3:g1=0.03:g2=-0.02)")
    p.add_argument("--target-psf-bias", type=float, default=0.0, metavar="B",
                   help="soft bias to subtract from the target PSF stamp (1000 for SDSS psField stamps)")
    p.add_argument("--target-scale", required=True, type=float, metavar="S", help="output pixel scale, arcsec/pixel")
    p.add_argument("--g1", type=float, default=0.0, metavar="G", help="reduced shear, component 1")
    p.add_argument("--g2", type=float, default=0.0, metavar="G", help="reduced shear, component 2")
    p.add_argument("--rotation", type=float, default=0.0, metavar="DEG",
                   help="counter-clockwise rotation of the intrinsic galaxy, degrees (before the shear)")
    p.add_argument("--flux", type=float, default=None, metavar="F",
                   help="total counts of the sheared galaxy on the kernel's internal grid, before the output "
                        "stamp is cut from it (default: the input stamp's sum); the stamp holds that less the net "
                        "flux beyond its edge (usually a little less: the PSF wings; a little more where negative "
                        "PSF pixels lie beyond it); both totals are printed and stored (FLUX, FLUXGRID)")
    p.add_argument("--size", type=int, default=None, metavar="N",
                   help="output side in target pixels (default: the paper's section 4.1 rule)")
    p.add_argument("--no-pseudo-deconvolve", action="store_true",
                   help="shear and convolve the stamp without removing the HST PSF (STEP2-like)")
    p.add_argument("--band-limit", choices=("raise", "warn", "ignore"), default="raise",
                   help="what to do when the target PSF is not broad enough for the HST PSF")
    add_noise_arguments(p)
    p.add_argument("--out", required=True, metavar="OUT.fits", help="output FITS file (overwritten)")
    p.set_defaults(func=run)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def target_from_argument(spec: str, scale: float, bias: float):
    """Parse ``--target-psf``: a FITS stamp ``PATH[:HDU]`` or ``KIND:FWHM[:BETA][:g1=G1][:g2=G2]``."""
    analytic = analytic_psf_from_string(spec, scale)
    if analytic is not None:
        return analytic
    head, _, rest = spec.partition(":")
    if rest and not os.path.exists(spec) and not os.path.exists(head) and _is_number(rest.split(":")[0]):
        raise InputError(f"--target-psf {spec!r}: unknown profile {head!r} (and no such file); "
                         f"use {', '.join(k + ':FWHM' for k in ANALYTIC_KINDS)} or a FITS stamp PATH[:HDU]")
    path, hdu = parse_path_hdu(spec)
    stamp = read_stamp(path, hdu)

    pedestal = stamp_pedestal(stamp - bias)
    if pedestal is not None:
        warnings.warn(f"--target-psf {spec}: the stamp sits on a constant pedestal of {pedestal:.6g} counts "
                      f"(the median of its border{f' after --target-psf-bias {bias:g}' if bias else ''}); "
                      "give it as --target-psf-bias (1000 for SDSS psField stamps)", UserWarning, stacklevel=2)
    return StampPSF(stamp, scale, bias=bias, name=f"{path}:{hdu}")


def measured_fwhm(target) -> float | None:
    """The target PSF's FWHM in arcsec, or None when it cannot be measured (narrower than a pixel)."""
    fwhm = float(target.fwhm)
    return fwhm if math.isfinite(fwhm) and fwhm >= target.scale else None


def check_output_path(out, inputs: dict) -> None:
    """Refuse an ``--out`` that is one of the inputs, a folder, or in a folder that does not exist.

    Parameters
    ----------
    out : str
        The output FITS path.
    inputs : dict
        Option name -> input FITS path (without ``:HDU``).

    Raises
    ------
    InputError
    """
    target = os.path.realpath(os.path.expanduser(str(out)))
    for option, path in inputs.items():
        path = os.path.expanduser(str(path))
        same = os.path.realpath(path) == target
        if not same and os.path.exists(path) and os.path.exists(target):
            same = os.path.samefile(path, target)
        if same:
            raise InputError(f"--out {out!r} is the {option} input file: refusing to overwrite it; "
                             "choose another --out")
    if os.path.isdir(target):
        raise InputError(f"--out {out!r} is a folder; give a FITS file name, e.g. {os.path.join(str(out), 'sheared.fits')}")
    parent = os.path.dirname(target)
    if not os.path.isdir(parent):
        raise InputError(f"--out {out!r}: the folder {os.path.dirname(str(out)) or parent!r} does not exist")


def run(args) -> int:
    image_path, image_hdu = parse_path_hdu(args.image)
    psf_path, psf_hdu = parse_path_hdu(args.psf)
    inputs = {"--image": image_path, "--psf": psf_path}
    head = args.target_psf.partition(":")[0]
    if head.lower() not in ANALYTIC_KINDS:
        inputs["--target-psf"] = parse_path_hdu(args.target_psf)[0]
    check_output_path(args.out, inputs)
    image = read_stamp(image_path, image_hdu)
    psf = read_stamp(psf_path, psf_hdu)
    if args.flux is not None and not (np.isfinite(args.flux) and args.flux > 0):
        raise InputError(f"--flux {args.flux:g}: the output's total counts must be a positive number")
    if args.flux is None and not np.nansum(image) > 0:
        raise InputError(f"--image {args.image}: the stamp's total flux is {np.nansum(image):g}; it must be "
                         "positive (or give --flux)")
    target = target_from_argument(args.target_psf, args.target_scale, args.target_psf_bias)
    shear = [(args.g1, args.g2)]
    out = simulate(image, psf, target, pixel_scale=args.pixel_scale, target_scale=args.target_scale,
                   shears=shear, rotations=[args.rotation], flux=args.flux, size=args.size,
                   pseudo_deconvolve=not args.no_pseudo_deconvolve, band_limit=args.band_limit)[0, 0]
    if not np.all(np.isfinite(out)):
        raise InputError(f"the simulated image is not finite (check --image {args.image} and --psf {args.psf})")
    size = out.shape[-1]
    # what the kernel conserves: the flux on its internal grid (pure shears and rotations keep it)
    grid_flux = float(args.flux) if args.flux is not None else float(np.sum(image))
    fwhm = measured_fwhm(target)
    noise_info = {}
    noisy = _noisy_images(out, args, noise_info)

    header = fits.Header()
    header["ORIGIN"] = ("shera-dask", "SHEar Reconvolution Analysis")
    header["SHERAVER"] = (__version__, "shera-dask version")
    _set_text(header, "IMAGE", f"{image_path}:{image_hdu}", "input galaxy stamp")
    _set_text(header, "PSF", f"{psf_path}:{psf_hdu}", "input PSF stamp")
    header["PIXSCALE"] = (args.pixel_scale, "[arcsec/pixel] input pixel scale")
    _set_text(header, "TPSF", args.target_psf, "target PSF")
    header["TPSFBIAS"] = (args.target_psf_bias, "soft bias subtracted from the target PSF")
    if fwhm is not None:
        header["TPSFFWHM"] = (fwhm, "[arcsec] target PSF FWHM (adaptive moments)")
    else:
        header.add_comment("target PSF FWHM not measured: the stamp is narrower than one pixel")
    header["TSCALE"] = (args.target_scale, "[arcsec/pixel] output pixel scale")
    header["G1"] = (args.g1, "reduced shear component 1")
    header["G2"] = (args.g2, "reduced shear component 2")
    header["ROTATION"] = (args.rotation, "[deg] counter-clockwise rotation before shear")
    header["FLUX"] = (float(out.sum()), "total counts of the noiseless stamp")
    header["FLUXGRID"] = (grid_flux, "total counts before the stamp cut (conserved)")
    header["SIZE"] = (size, "[pixels] output side")
    header["PSEUDODC"] = (not args.no_pseudo_deconvolve, "HST PSF pseudo-deconvolved")
    header["EDGERAT"] = (float(stamps.edge_flux_ratio(out)), "max edge pixel / max pixel (flag > 0.01)")
    header["CENTER"] = (f"{size // 2},{size // 2}", "0-based [y,x] pixel of the galaxy centre")
    for key, value in noise_info.items():
        header[key] = value
    header.add_history(f"shera-dask {__version__}: simulate (exact target-grid Fourier reconvolution)")
    if noisy is None:
        hdus = [fits.PrimaryHDU(data=out.astype(np.float64), header=header)]
    else:  # realisation 0 in the primary HDU, the others and the noiseless image after it
        hdus = [fits.PrimaryHDU(data=noisy[0].astype(np.float64), header=header)]
        hdus += [fits.ImageHDU(data=n.astype(np.float64), name=f"NOISY{i}") for i, n in enumerate(noisy[1:], 1)]
        hdus.append(fits.ImageHDU(data=out.astype(np.float64), name="NOISELESS"))
    fits.HDUList(hdus).writeto(args.out, overwrite=True)
    print(f"wrote {args.out}: {size}x{size} pixels at {args.target_scale}\"/pixel, {flux_in_words(out.sum(), grid_flux)}"
          + (f", target PSF FWHM {fwhm:.3g}\"" if fwhm is not None else ", target PSF FWHM not measured (< 1 pixel)")
          + (f", {len(noisy)} noisy realisation(s)" if noisy is not None else ""))
    return 0


def flux_in_words(stamp_flux: float, grid_flux: float) -> str:
    """What ``simulate`` says of the flux: the stamp's, the conserved total, and why they differ.

    The kernel conserves the total on its internal (periodic) grid; the stamp is
    cut from its centre, so it lacks the net flux beyond its edge: the target
    PSF's wings spread light there (the stamp holds less), and a PSF or input
    stamp with negative pixels (an SDSS psField stamp after its soft bias) can
    make that net negative (the stamp holds a little more).
    """
    diff = grid_flux - stamp_flux
    head = (f"flux {stamp_flux:.6g} in the stamp, of {grid_flux:.6g} on the kernel's grid before the stamp is cut "
            "from it (the conserved total)")
    if abs(diff) <= 1e-6 * abs(grid_flux):
        return f"{head}: all of it in the stamp"
    if diff > 0:
        return (f"{head}: {diff:.3g} ({100 * diff / grid_flux:.2g}%) lies beyond the stamp's edge (the galaxy's "
                "outskirts and the target PSF's wings)")
    return (f"{head}: the stamp holds {-diff:.3g} ({-100 * diff / grid_flux:.2g}%) more, because what lies beyond its edge "
            "sums negative (negative pixels of the target PSF or input stamp, spread there)")


def _set_text(header, key: str, value: str, comment: str) -> None:
    """A string card; its comment is left out where value and comment would not fit one card
    (astropy would truncate the comment with a warning; long values continue on CONTINUE cards)."""
    header[key] = (value, comment) if len(value) + len(comment) <= 60 else value


def _noisy_images(image, args, info):
    """The ``--noise`` realisations (N, size, size), or None for a noiseless output."""
    config = noise_config_from_args(args)
    if config.kind == "none":
        return None
    if config.whiten or config.symmetrize or config.padding != "zero":
        raise InputError("--whiten, --symmetrize and --padding noise need the propagated COSMOS noise of a "
                         "catalogue galaxy: use `shera-dask run` (noise: {whiten: true, padding: noise})")
    seed = getattr(args, "seed", 0) or 0
    noisy = noise_realizations(image[None, None], config, seed=seed, galaxy_id=0)[0, 0]
    info["NOISE"] = (config.kind, "noise model")
    info["NOISEVAR"] = (float(config.pixel_variance), "[counts^2] noise variance per pixel")
    info["NREAL"] = (len(noisy), "noisy realisations; primary HDU = no. 0")
    info["SEED"] = (seed, "noise seed (galaxy id 0, variant 0)")
    return noisy
