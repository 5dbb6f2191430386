"""Accuracy of the kernel and of GalSim's RealGalaxy against GalSim-rendered truth.

Galaxies: the parametric (Sérsic / bulge+disk) fits of the bright COSMOS sample, truncated at 2".
Input: the galaxy convolved with an HST-like PSF and drawn at 0.03" (the same stamp for both codes):
  * "airy": obscured Airy, 2.4 m at 814 nm, slightly elliptical (an exact analytic PSF);
  * "cosmos": a real COSMOS PSF stamp of the bundled catalogue, as a GalSim InterpolatedImage
    (GalSim's interpolation of the stamp then limits the truth itself).
Truth: GalSim's Convolve(galaxy.rotate(theta).shear(g), Kolmogorov) sampled on the target grid from
its exact Fourier transform (tests/galsim_truth.py).  Targets: Kolmogorov 0.7" at 0.2" and 1.2" at 0.396".
Reported: adaptive-moment |de| per image, the shear response per galaxy and its mean (the
simulation's multiplicative bias m), for shera-dask and for galsim.RealGalaxy on the same input.

    python benchmarks/kernel_accuracy.py [--galaxies N]
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import warnings

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))

import galsim  # noqa: E402

import galsim_truth as gt  # noqa: E402
import shera_dask  # noqa: E402
from shera_dask.catalog import open_catalog  # noqa: E402
from shera_dask.psf import KolmogorovPSF  # noqa: E402

SHEARS = [(0.0, 0.0), (0.05, 0.0), (0.0, 0.05), (-0.035, 0.035)]
ROTATIONS = [0.0, 90.0]
#: (target pixel scale, Kolmogorov FWHM, stamp size); the band-limit check of the kernel (docs/interfaces.md)
#: accepts 0.7" at 0.2" with the real COSMOS PSFs too
CASES = {"airy": [(0.2, 0.7, 41), (0.396, 1.2, 21)], "cosmos": [(0.2, 0.7, 41), (0.396, 1.2, 21)]}


def realgalaxy_images(image, psf_image, fwhm, scale, size):
    real = galsim.RealGalaxy.makeFromImage(galsim.Image(image, scale=gt.PIXEL_SCALE),
                                           galsim.InterpolatedImage(galsim.Image(psf_image, scale=gt.PIXEL_SCALE)),
                                           xi=galsim.UncorrelatedNoise(1e-30, scale=gt.PIXEL_SCALE))
    out = np.empty((len(SHEARS), len(ROTATIONS), size, size))
    for s, g in enumerate(SHEARS):
        for r, rot in enumerate(ROTATIONS):
            prof = galsim.Convolve(real.rotate(rot * galsim.degrees).shear(g1=g[0], g2=g[1]),
                                   galsim.Kolmogorov(fwhm=fwhm))
            out[s, r] = prof.drawImage(nx=size, ny=size, scale=scale).array
    return out


def compare(psf_kind, galaxies):
    if psf_kind == "airy":
        hst = gt.hst_like_psf()
    else:
        cosmos_psf = open_catalog("cosmos26").galaxy(0).psf
        hst = galsim.InterpolatedImage(galsim.Image(cosmos_psf, scale=gt.PIXEL_SCALE))
    stats = {"shera": ([], []), "galsim": ([], [])}
    for ident, gal in galaxies:
        image, psf_image = gt.observed(gal, hst)
        for scale, fwhm, size in CASES[psf_kind]:
            ours = shera_dask.simulate(image, psf_image, KolmogorovPSF(fwhm, scale), pixel_scale=gt.PIXEL_SCALE,
                                       target_scale=scale, shears=SHEARS, rotations=ROTATIONS, size=size,
                                       flux=gal.flux)
            theirs = realgalaxy_images(image, psf_image, fwhm, scale, size)
            truth = np.empty_like(ours)
            for s, g in enumerate(SHEARS):
                for r, rot in enumerate(ROTATIONS):
                    prof = galsim.Convolve(gal.rotate(rot * galsim.degrees).shear(g1=g[0], g2=g[1]),
                                           galsim.Kolmogorov(fwhm=fwhm), galsim.Pixel(scale))
                    truth[s, r] = gt.sky_truth(prof, size, scale)
            for name, imgs in (("shera", ours), ("galsim", theirs)):
                de, m = stats[name]
                mom = np.array([[gt.adaptive_moments(imgs[s, r]) for r in range(len(ROTATIONS))]
                                for s in range(len(SHEARS))])
                tru = np.array([[gt.adaptive_moments(truth[s, r]) for r in range(len(ROTATIONS))]
                                for s in range(len(SHEARS))])
                de.extend(np.abs(mom[..., :2] - tru[..., :2]).max(axis=-1).ravel())
                for s in range(1, len(SHEARS)):
                    d = np.array(SHEARS[s]) / np.hypot(*SHEARS[s])
                    for r in range(len(ROTATIONS)):
                        resp = np.dot(mom[s, r, :2] - mom[0, r, :2], d)
                        resp_truth = np.dot(tru[s, r, :2] - tru[0, r, :2], d)
                        m.append(resp / resp_truth - 1)
    return stats


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--galaxies", type=int, default=6)
    args = parser.parse_args(argv)
    warnings.simplefilter("ignore")
    galaxies = gt.bright_sample_galaxies(args.galaxies)
    for psf_kind in ("airy", "cosmos"):
        stats = compare(psf_kind, galaxies)
        print(f"HST PSF: {psf_kind}  ({len(galaxies)} galaxies x {len(SHEARS)} shears x {len(ROTATIONS)} rotations "
              f"x targets {CASES[psf_kind]})")
        for name, (de, m) in stats.items():
            de, m = np.array(de), np.array(m)
            print(f"  {name:7s} |de|: median {np.median(de):.2e}  99% {np.percentile(de, 99):.2e}  max {de.max():.2e}"
                  f"   shear response: max |m| {np.abs(m).max():.2e}  mean m {m.mean():+.2e}")


if __name__ == "__main__":
    main()
