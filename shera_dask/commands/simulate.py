"""``shera-dask simulate``: one galaxy, one shear and rotation, written to FITS (the IDL code's mode)."""

from __future__ import annotations

import argparse

from ..errors import InputError

ANALYTIC_KINDS = ("gaussian", "kolmogorov", "moffat")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="simulate one galaxy at one shear and rotation (SHERA's single-galaxy mode)",
        description="Pseudo-deconvolve a high-resolution galaxy stamp of its PSF, rotate and shear it, "
                    "reconvolve it with a target PSF and sample it on the target pixel grid. Writes a "
                    "float FITS image whose header records every input.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--image", required=True, metavar="PATH[:HDU]", help="high-resolution galaxy stamp")
    p.add_argument("--psf", required=True, metavar="PATH[:HDU]", help="its PSF, on the same pixel scale")
    p.add_argument("--pixel-scale", required=True, type=float, metavar="S", help="input pixel scale, arcsec/pixel")
    p.add_argument("--target-psf", required=True, metavar="PATH[:HDU]|KIND:FWHM[:BETA]",
                   help="target PSF stamp sampled at --target-scale (already including the pixel), or an "
                        "analytic profile: gaussian:FWHM, kolmogorov:FWHM, moffat:FWHM[:BETA] (arcsec)")
    p.add_argument("--target-psf-bias", type=float, default=0.0, metavar="B",
                   help="soft bias to subtract from the target PSF stamp (1000 for SDSS psField stamps)")
    p.add_argument("--target-scale", required=True, type=float, metavar="S", help="output pixel scale, arcsec/pixel")
    p.add_argument("--g1", type=float, default=0.0, metavar="G", help="reduced shear, component 1")
    p.add_argument("--g2", type=float, default=0.0, metavar="G", help="reduced shear, component 2")
    p.add_argument("--rotation", type=float, default=0.0, metavar="DEG",
                   help="counter-clockwise rotation of the intrinsic galaxy, degrees (before the shear)")
    p.add_argument("--flux", type=float, default=None, metavar="F",
                   help="total counts of the output (default: the input stamp's sum)")
    p.add_argument("--size", type=int, default=None, metavar="N",
                   help="output side in target pixels (default: the paper's section 4.1 rule)")
    p.add_argument("--no-pseudo-deconvolve", action="store_true",
                   help="shear and convolve the stamp without removing the HST PSF (STEP2-like)")
    p.add_argument("--band-limit", choices=("raise", "warn", "ignore"), default="raise",
                   help="what to do when the target PSF is not broad enough for the HST PSF")
    _add_noise_arguments(p)
    p.add_argument("--out", required=True, metavar="OUT.fits", help="output FITS file (overwritten)")
    p.set_defaults(func=run)


def _add_noise_arguments(parser) -> None:
    from ..noise import add_noise_arguments

    add_noise_arguments(parser)


def target_from_argument(spec: str, scale: float, bias: float):
    """Parse ``--target-psf``: a FITS stamp ``PATH[:HDU]`` or ``KIND:FWHM[:BETA]``."""
    from ..catalog import parse_path_hdu, read_stamp
    from ..psf import GaussianPSF, KolmogorovPSF, MoffatPSF, StampPSF

    head, _, rest = spec.partition(":")
    if head.lower() in ANALYTIC_KINDS:
        try:
            values = [float(v) for v in rest.split(":")] if rest else []
        except ValueError:
            raise InputError(f"--target-psf {spec!r}: expected {head}:FWHM[:BETA] with numbers in arcsec") from None
        if not values:
            raise InputError(f"--target-psf {spec!r}: give the FWHM in arcsec, e.g. {head}:0.8")
        kind = head.lower()
        if kind == "moffat":
            return MoffatPSF(values[0], scale, *values[1:2])
        return (GaussianPSF if kind == "gaussian" else KolmogorovPSF)(values[0], scale)
    path, hdu = parse_path_hdu(spec)
    return StampPSF(read_stamp(path, hdu), scale, bias=bias, name=f"{path}:{hdu}")


def run(args) -> int:
    import numpy as np
    from astropy.io import fits

    from .. import __version__, stamps
    from ..catalog import parse_path_hdu, read_stamp
    from ..simulation import simulate

    image_path, image_hdu = parse_path_hdu(args.image)
    psf_path, psf_hdu = parse_path_hdu(args.psf)
    image = read_stamp(image_path, image_hdu)
    psf = read_stamp(psf_path, psf_hdu)
    target = target_from_argument(args.target_psf, args.target_scale, args.target_psf_bias)
    shear = [(args.g1, args.g2)]
    out = simulate(image, psf, target, pixel_scale=args.pixel_scale, target_scale=args.target_scale,
                   shears=shear, rotations=[args.rotation], flux=args.flux, size=args.size,
                   pseudo_deconvolve=not args.no_pseudo_deconvolve, band_limit=args.band_limit)[0, 0]
    size = out.shape[-1]
    noise_info = {}
    noisy = _noisy_images(out, args, noise_info)

    header = fits.Header()
    header["ORIGIN"] = ("shera-dask", "SHEar Reconvolution Analysis")
    header["SHERAVER"] = (__version__, "shera-dask version")
    header["IMAGE"] = (f"{image_path}:{image_hdu}", "input galaxy stamp")
    header["PSF"] = (f"{psf_path}:{psf_hdu}", "input PSF stamp")
    header["PIXSCALE"] = (args.pixel_scale, "[arcsec/pixel] input pixel scale")
    header["TPSF"] = (args.target_psf, "target PSF")
    header["TPSFBIAS"] = (args.target_psf_bias, "soft bias subtracted from the target PSF")
    header["TPSFFWHM"] = (float(target.fwhm), "[arcsec] target PSF FWHM")
    header["TSCALE"] = (args.target_scale, "[arcsec/pixel] output pixel scale")
    header["G1"] = (args.g1, "reduced shear component 1")
    header["G2"] = (args.g2, "reduced shear component 2")
    header["ROTATION"] = (args.rotation, "[deg] counter-clockwise rotation before shear")
    header["FLUX"] = (float(out.sum()), "total counts of the noiseless image")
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
    print(f"wrote {args.out}: {size}x{size} pixels at {args.target_scale}\"/pixel, flux {out.sum():.6g}"
          + (f", {len(noisy)} noisy realisation(s)" if noisy is not None else ""))
    return 0


def _noisy_images(image, args, info):
    """The ``--noise`` realisations (N, size, size), or None for a noiseless output."""
    from ..noise import noise_config_from_args, noise_realizations

    config = noise_config_from_args(args)
    if config.kind == "none":
        return None
    if config.whiten or config.padding != "zero":
        raise InputError("--whiten and --padding noise need the propagated COSMOS noise of a catalogue galaxy: "
                         "use `shera-dask run` (noise: {whiten: true, padding: noise})")
    seed = getattr(args, "seed", 0) or 0
    noisy = noise_realizations(image[None, None], config, seed=seed, galaxy_id=0)[0, 0]
    info["NOISE"] = (config.kind, "noise model")
    info["NOISEVAR"] = (float(config.pixel_variance), "[counts^2] noise variance per pixel")
    info["NREAL"] = (len(noisy), "noisy realisations; primary HDU = no. 0")
    info["SEED"] = (seed, "noise seed (galaxy id 0, variant 0)")
    return noisy
