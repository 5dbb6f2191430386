"""Tests of shera_dask.catalog.shera_files: galaxies in the IDL SHERA per-galaxy layout."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from astropy.io import fits
from catalog_files import SHERA_STEM

from shera_dask.catalog import (
    bundled_path,
    open_catalog,
    read_shera_galaxy,
)
from shera_dask.errors import DataError


def test_read_shera_galaxy_from_stem_file_or_folder(tmp_path):
    stem = bundled_path(SHERA_STEM + "_masknoise.fits").with_name("147246.0_150.416558_1.998697")
    a = read_shera_galaxy(stem)
    b = read_shera_galaxy(bundled_path(SHERA_STEM + ".psf.fits"))
    assert a.ident == b.ident == 147246
    np.testing.assert_array_equal(a.image, fits.getdata(bundled_path(SHERA_STEM + "_masknoise.fits")))
    raw_psf = fits.getdata(bundled_path(SHERA_STEM + ".psf.fits"))
    np.testing.assert_allclose(a.psf, raw_psf / raw_psf.sum(), rtol=1e-14)
    assert a.meta["ra"] == 150.416558 and a.meta["dec"] == 1.998697 and a.pixel_scale == 0.03
    # a folder holding one SHERA galaxy (here a copy without the SDSS PSF)
    for suffix in ("_masknoise.fits", ".psf.fits"):
        shutil.copy(bundled_path(SHERA_STEM + suffix), tmp_path)
    c = read_shera_galaxy(tmp_path)
    np.testing.assert_array_equal(c.image, a.image)
    assert c.meta["sdss_psf"] is None
    assert len(open_catalog(tmp_path)) == 1
    with pytest.raises(DataError, match="exactly one"):
        read_shera_galaxy(tmp_path / "..")
