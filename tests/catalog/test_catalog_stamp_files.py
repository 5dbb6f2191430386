"""Tests of shera_dask.catalog.stamp_files: single stamps (soft bias, ``file:N``) and the PSF sum warning."""

from __future__ import annotations

import pathlib
import warnings

import numpy as np
import pytest
from astropy.io import fits
from catalog_files import SHERA_STEM

from shera_dask.catalog import (
    PSFNormalisationWarning,
    bundled_path,
    open_catalog,
    parse_path_hdu,
    read_stamp,
)


def test_soft_bias_cast_before_subtracting(tmp_path):
    values = np.array([[0, 943, 999, 1000], [1001, 1500, 32768, 65535]], dtype=np.uint16)
    path = tmp_path / "psf_uint16.fits"
    fits.PrimaryHDU(values).writeto(path)
    assert fits.getheader(path)["BZERO"] == 32768  # stored like SDSS PSFs
    out = read_stamp(path, bias=1000)
    assert out.dtype == np.float64
    np.testing.assert_array_equal(out, values.astype(np.float64) - 1000.0)
    assert out[0, 1] == -57.0 and out[0, 0] == -1000.0

    # the real SDSS PSF of galaxy 147246: uint16 with pixels below the bias of 1000
    sdss = bundled_path(SHERA_STEM + ".sdsspsf.fits")
    raw = fits.getdata(sdss)
    assert raw.dtype == np.uint16 and raw.min() < 1000
    psf = read_stamp(sdss, bias=1000)
    np.testing.assert_array_equal(psf, raw.astype(np.float64) - 1000.0)
    assert psf.min() < 0 and psf.max() < 30000


def test_read_stamp_and_path_hdu_spec():
    path = bundled_path("cosmos/test_images.fits")
    np.testing.assert_array_equal(read_stamp(f"{path}:2"), fits.getdata(path, 2))
    np.testing.assert_array_equal(read_stamp(path, 1), fits.getdata(path, 1).astype(np.float64))
    assert parse_path_hdu("dir/file.fits:2") == (pathlib.Path("dir/file.fits"), 2)
    assert parse_path_hdu("dir/file.fits[3]") == (pathlib.Path("dir/file.fits"), 3)
    assert parse_path_hdu("file.fits") == (pathlib.Path("file.fits"), 0)
    assert parse_path_hdu("file.fits", 4) == (pathlib.Path("file.fits"), 4)


def test_psf_far_from_unit_sum_warns_and_is_recorded():
    aegis = open_catalog("aegis")
    with pytest.warns(PSFNormalisationWarning, match=r"galaxy 23409 \(aegis\).*0\.91"):
        gal = aegis.galaxy(0)
    assert 0.9 < gal.psf_sum < 0.95 and abs(gal.psf.sum() - 1) < 1e-12
    with warnings.catch_warnings():
        warnings.simplefilter("error", PSFNormalisationWarning)  # COSMOS PSFs sum to 0.98: no warning
        open_catalog("cosmos26").galaxy(0)
