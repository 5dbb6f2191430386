"""Files shared by the tests of shera_dask.catalog: bundled paths, FITS tables, a minimal RealGalaxyCatalog."""

from __future__ import annotations

import pathlib

import numpy as np
from astropy.io import fits

from shera_dask.catalog import bundled_path

COSMOS = "cosmos/real_galaxy_catalog_26_extension_example.fits"
SHERA_STEM = "shera/147246.0_150.416558_1.998697"


def fits_table(rel):
    """HDU 1 of a bundled FITS file, read by astropy (the independent truth)."""
    return fits.getdata(bundled_path(rel), 1)


def write_rgc(folder: pathlib.Path, images, psfs, **columns) -> pathlib.Path:
    """A minimal RealGalaxyCatalog in ``folder`` with file names relative to it."""
    fits.HDUList([fits.PrimaryHDU(images[0])] + [fits.ImageHDU(a) for a in images[1:]]).writeto(folder / "gal.fits")
    fits.HDUList([fits.PrimaryHDU(psfs[0])] + [fits.ImageHDU(a) for a in psfs[1:]]).writeto(folder / "psf.fits")
    n = len(images)
    cols = [
        fits.Column("IDENT", "K", array=columns.get("ident", np.arange(n) + 7)),
        fits.Column("MAG", "D", array=np.full(n, 23.0)),
        fits.Column("WEIGHT", "D", array=np.full(n, 0.5)),
        fits.Column("GAL_FILENAME", "16A", array=["gal.fits"] * n),
        fits.Column("PSF_FILENAME", "16A", array=["psf.fits"] * n),
        fits.Column("GAL_HDU", "K", array=np.arange(n)),
        fits.Column("PSF_HDU", "K", array=columns.get("psf_hdu", np.arange(n))),
        fits.Column("PIXEL_SCALE", "D", array=np.full(n, 0.03)),
        fits.Column("NOISE_VARIANCE", "D", array=np.full(n, 2e-6)),
    ]
    path = folder / "my_catalog.fits"
    fits.BinTableHDU.from_columns(cols).writeto(path)
    return path
