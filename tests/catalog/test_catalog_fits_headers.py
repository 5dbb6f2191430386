"""Tests of shera_dask.catalog.fits_headers: the header-block scan and direct pixel reads, against astropy."""

from __future__ import annotations

import os
import pathlib

import numpy as np
import pytest
from astropy.io import fits

from shera_dask.catalog import fits_headers
from shera_dask.errors import DataError


def test_header_scan_gives_astropy_layouts(tmp_path):
    """The block-by-block header scan finds the offsets, shapes and scalings astropy finds, every HDU type."""
    rng = np.random.default_rng(6)
    scaled = fits.ImageHDU(rng.integers(-100, 100, size=(5, 7)).astype(np.int16), name="SCALED")
    scaled.header["BSCALE"], scaled.header["BZERO"] = 0.5, 10.0
    blank = fits.ImageHDU(np.array([[1, 2], [-99, 4]], np.int32))
    blank.header["BLANK"] = -99
    long_header = fits.ImageHDU(rng.normal(size=(4, 3)).astype(">f4"))
    for k in range(60):  # a header of more than one 2880-byte block
        long_header.header[f"KEY{k}"] = (k * 0.5, "a comment / with a slash")
    hdus = [fits.PrimaryHDU(), scaled, blank, long_header, fits.ImageHDU(rng.normal(size=(2, 3, 4))),
            fits.CompImageHDU(rng.normal(size=(8, 8)).astype(np.float32)),
            fits.BinTableHDU.from_columns([fits.Column("a", "E", array=np.ones(3))]), fits.ImageHDU(np.ones((3, 3)))]
    mixed = tmp_path / "mixed.fits"
    fits.HDUList(hdus).writeto(mixed)
    data = pathlib.Path(fits_headers.__file__).parent.parent / "data"  # shera_dask/data, beside the package
    files = [mixed, *sorted((data / "cosmos").glob("*images*.fits"))]
    for path in files:
        scanned = fits_headers._scanned_layouts(str(path))
        assert scanned is not None and scanned == fits_headers._astropy_layouts(str(path), "t"), path.name
    assert [x is None for x in fits_headers._scanned_layouts(str(mixed))] == [True, False, False, False, True, True,
                                                                        True, False]
    truncated = tmp_path / "truncated.fits"
    truncated.write_bytes(mixed.read_bytes()[:-2880])
    assert fits_headers._scanned_layouts(str(truncated)) is None  # astropy decides what is wrong with it


def test_direct_pixel_reads_equal_astropy_and_follow_rewritten_files(tmp_path):
    """Batches read pixels from cached byte offsets: the same numbers as astropy for every HDU type."""
    rng = np.random.default_rng(5)
    u16 = rng.integers(0, 65535, size=(7, 9)).astype(np.uint16)  # stored as int16 + BZERO 32768
    u16[0, :3] = [0, 1, 999]
    scaled = fits.ImageHDU(rng.integers(-100, 100, size=(5, 5)).astype(np.int16))
    scaled.header["BSCALE"], scaled.header["BZERO"] = 0.5, 10.0
    blank = fits.ImageHDU(np.array([[1, 2], [-99, 4]], np.int32))
    blank.header["BLANK"] = -99
    fscaled = fits.ImageHDU(rng.normal(size=(4, 4)).astype(">f4"))
    fscaled.header["BSCALE"], fscaled.header["BZERO"] = 2.0, -1.0
    hdus = [fits.PrimaryHDU(rng.normal(size=(6, 4)).astype(">f4")), fits.ImageHDU(u16), scaled, blank, fscaled,
            fits.ImageHDU(rng.normal(size=(3, 3))), fits.CompImageHDU(rng.normal(size=(8, 8)).astype(np.float32)),
            fits.BinTableHDU.from_columns([fits.Column("a", "E", array=np.ones(3))])]
    path = tmp_path / "mixed.fits"
    fits.HDUList(hdus).writeto(path)
    for index in range(7):
        with fits.open(path) as hdul:
            expected = np.asarray(hdul[index].data, np.float64)
        if index == 3:
            expected[1, 0] = np.nan
        if index == 4:  # astropy scales float32 data in float32; the physical values in float64:
            with fits.open(path, do_not_scale_image_data=True) as raw:
                expected = 2.0 * raw[index].data.astype(np.float64) - 1.0
        got = fits_headers.read_pixels(path, index, "test file")
        assert got.dtype == np.float64
        np.testing.assert_allclose(got, expected, rtol=1e-15, atol=0)
        with fits.open(path, do_not_scale_image_data=True) as raw:  # the astropy path of read_stamp agrees
            np.testing.assert_allclose(fits_headers.stamp_from_hdul(raw, index, path), expected, rtol=1e-15, atol=0)
    assert fits_headers.read_pixels(path, 1, "t")[0, :3].tolist() == [0.0, 1.0, 999.0]  # no uint16 wrap-around
    with pytest.raises(DataError, match="HDU 7 is not a 2-D image"):
        fits_headers.read_pixels(path, 7, "t")
    with pytest.raises(DataError, match="has no HDU 8: it has 8 HDUs"):
        fits_headers.read_pixels(path, 8, "t")
    # a rewritten file is indexed again (size/modification time are part of the cache key)
    fits.HDUList([fits.PrimaryHDU(np.full((11, 3), 2.5))]).writeto(path, overwrite=True)
    os.utime(path, ns=(1, 1))
    np.testing.assert_array_equal(fits_headers.read_pixels(path, 0, "t"), np.full((11, 3), 2.5))
    with pytest.raises(DataError, match="has no HDU 1: it has 1 HDUs"):
        fits_headers.read_pixels(path, 1, "t")
