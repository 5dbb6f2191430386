"""PSFEx model files for tests, written by the package's own writer from GalSim-drawn PSFs.

A model is fitted (``shera_dask.psfex.fit_basis``, least squares, as PSFEx fits its basis) to
the effective PSF (profile convolved with the 0.2" pixel, sampled exactly from its transform:
``galsim_truth.periodic_truth``) at a grid of "star" positions on a 2048 x 4096 chip, whose
size and ellipticity vary across the chip.
"""

from __future__ import annotations

import numpy as np

import galsim

import galsim_truth as gt
from shera_dask.psfex import fit_basis, write_psfex

PIXEL = 0.2
CHIP = (2048.0, 4096.0)
#: POLZERO / POLSCAL of a model fitted on stars covering the whole chip (1-based pixel centres)
ZERO = (0.5 * (1.0 + CHIP[0]), 0.5 * (1.0 + CHIP[1]))
SCALE = (CHIP[0] - 1.0, CHIP[1] - 1.0)


def varying_profile(x, y, kind="moffat"):
    """The PSF (no pixel) at chip position (x, y): FWHM 0.65-0.85", g1 and g2 up to ~+-0.04."""
    tx = (x - ZERO[0]) / SCALE[0]
    ty = (y - ZERO[1]) / SCALE[1]
    fwhm = 0.75 + 0.2 * tx + 0.1 * ty * ty
    g1, g2 = 0.06 * ty, -0.01 + 0.08 * tx * ty + 0.03 * tx
    base = galsim.Moffat(beta=3.5, fwhm=fwhm) if kind == "moffat" else galsim.Gaussian(fwhm=fwhm)
    return base.shear(g1=g1, g2=g2)


def star_positions(n=7):
    """An n x n grid of positions over the chip."""
    x, y = np.meshgrid(np.linspace(1.0, CHIP[0], n), np.linspace(1.0, CHIP[1], n))
    return x.ravel(), y.ravel()


def write_varying_model(path, *, sampling=1.0, size=25, degree=2, profile=varying_profile) -> str:
    """A PSFEx file whose PSF varies in size and ellipticity across the chip (PSF_SAMP = ``sampling``)."""
    xs, ys = star_positions()
    images = np.array([gt.periodic_truth(galsim.Convolve(profile(x, y), galsim.Pixel(PIXEL)), size,
                                         PIXEL * sampling, rings=3) for x, y in zip(xs, ys)])
    basis = fit_basis(images, xs, ys, degree=degree, zero=ZERO, scale=SCALE)
    return write_psfex(path, basis, degree=degree, zero=ZERO, scale=SCALE, sampling=sampling, overwrite=True)
