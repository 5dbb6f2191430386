"""Write the small PSFEx model of ``workflows/psfex.yaml`` (``workflows/psfex_model.psf``).

    python workflows/make_psfex_model.py [OUT]

A survey-like PSF whose size and anisotropy vary across a 2048 x 4096-pixel chip of 0.2"
pixels: a Moffat profile (beta 5) with FWHM from 0.69" to 0.87" (a gradient along x and a
bowl along y) and a PSF shear up to |g| ~ 0.04 (g1 growing along y, g2 with a twist across the
chip), plus the pixel.  The effective PSF (profile convolved with the 0.2" pixel) is sampled at
PSF_SAMP = 0.5 image pixels (0.1") on 71 x 71 samples at a 7 x 7 grid of "stars", and a degree-2
polynomial in the stars' scaled positions is fitted to them by least squares, as PSFEx fits its
basis (``shera_dask.psfex.fit_basis``; POLZERO the middle of the chip, POLSCAL its extent).  Only
shera-dask is used: the profile's exact transform (``MoffatPSF.fourier``, pixel included) is
sampled at the 0.1" spacing, its aliases folded in.  The model is deterministic (no random
numbers): rerunning the script writes the same samples.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from shera_dask.psf import MoffatPSF
from shera_dask.psfex import fit_basis, write_psfex

PIXEL = 0.2            # arcsec
SAMPLING = 0.5         # PSF_SAMP: samples per image pixel = 1 / SAMPLING
SIZE = 71              # samples on a side (7.1")
CHIP = (2048.0, 4096.0)
DEGREE = 2
ZERO = (0.5 * (1.0 + CHIP[0]), 0.5 * (1.0 + CHIP[1]))
SCALE = (CHIP[0] - 1.0, CHIP[1] - 1.0)


def psf_at(x: float, y: float) -> MoffatPSF:
    """The PSF (pixel included) at chip position (x, y), 1-based pixels."""
    tx = (x - ZERO[0]) / SCALE[0]
    ty = (y - ZERO[1]) / SCALE[1]
    fwhm = 0.75 + 0.12 * tx + 0.24 * ty * ty
    return MoffatPSF(fwhm, PIXEL, beta=5.0, g1=0.015 + 0.05 * ty, g2=-0.01 + 0.04 * tx + 0.06 * tx * ty)


def effective_samples(psf, size: int, spacing: float, rings: int = 3) -> np.ndarray:
    """The effective PSF sampled every ``spacing`` arcsec on a ``size`` x ``size`` grid centred on sample
    size // 2: the inverse DFT of its transform on the grid's frequencies, aliases ``2 pi m / spacing``
    (|m| <= rings) folded in, normalised to unit sum."""
    k = 2.0 * np.pi * np.fft.fftfreq(size) / spacing
    period = 2.0 * np.pi / spacing
    spectrum = np.zeros((size, size), complex)
    for my in range(-rings, rings + 1):
        for mx in range(-rings, rings + 1):
            spectrum += psf.fourier(k[None, :] + mx * period, k[:, None] + my * period)
    samples = np.fft.fftshift(np.fft.ifft2(spectrum).real)
    return samples / samples.sum()


def main(out: str) -> str:
    xs, ys = np.meshgrid(np.linspace(1.0, CHIP[0], 7), np.linspace(1.0, CHIP[1], 7))
    xs, ys = xs.ravel(), ys.ravel()
    stars = np.array([effective_samples(psf_at(x, y), SIZE, SAMPLING * PIXEL) for x, y in zip(xs, ys)])
    basis = fit_basis(stars, xs, ys, degree=DEGREE, zero=ZERO, scale=SCALE)
    return write_psfex(out, basis, degree=DEGREE, zero=ZERO, scale=SCALE, sampling=SAMPLING, overwrite=True)


if __name__ == "__main__":
    target = sys.argv[1] if len(sys.argv) > 1 else str(Path(__file__).with_name("psfex_model.psf"))
    print(main(target))
