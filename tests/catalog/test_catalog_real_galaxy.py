"""Tests of shera_dask.catalog.real_galaxy: Catalog and Galaxy against astropy, laziness, pickling, subsets,
columns and errors."""

from __future__ import annotations

import pathlib
import pickle
import shutil

import numpy as np
import pytest
from astropy.io import fits
from catalog_files import COSMOS, SHERA_STEM, fits_table, write_rgc
from catalogues import catalogue_with_columns

from shera_dask.catalog import (
    bundled_path,
    fits_headers,
    open_catalog,
    real_galaxy,
)
from shera_dask.errors import DataError, InputError


def test_duplicate_idents_are_refused():
    a = open_catalog("aegis")
    with pytest.raises(DataError, match="duplicate galaxy IDENTs.*23409"):
        real_galaxy.concat_catalogs([a, a])


def test_every_galaxy_matches_astropy(bundled, galaxies):
    assert len(galaxies) == len(bundled)
    opened = {}

    def pixels(path, hdu):  # astropy directly, each file opened once
        if path not in opened:
            opened[path] = fits.open(path)
        return opened[path][hdu].data

    for i, gal in enumerate(galaxies):
        (gfile, ghdu), (pfile, phdu) = bundled.image_location(i), bundled.psf_location(i)
        raw_image = pixels(gfile, ghdu)
        raw_psf = pixels(pfile, phdu).astype(np.float64)
        assert gal.ident == bundled.ids[i]
        assert gal.image.dtype == np.float64 and gal.psf.dtype == np.float64
        np.testing.assert_array_equal(gal.image, raw_image.astype(np.float64))
        assert gal.psf_sum == pytest.approx(raw_psf.sum(), rel=1e-14)
        np.testing.assert_allclose(gal.psf, raw_psf / raw_psf.sum(), rtol=1e-14, atol=0)
        assert abs(gal.psf.sum() - 1.0) < 1e-12
        assert gal.pixel_scale == 0.03
    for hdul in opened.values():
        hdul.close()


def test_specific_bundled_galaxies(bundled, galaxies):
    by_id = {g.ident: g for g in galaxies}
    g = by_id[100533]  # test_catalog entry 0: HDU 0 image, HDU 2 PSF (not the analytic entry 1)
    np.testing.assert_array_equal(g.image, fits.getdata(bundled_path("cosmos/test_images.fits"), 0))
    assert g.image.shape == (197, 67) and g.psf.shape == (39, 39)
    assert g.meta["image_hdu"] == 0 and g.meta["psf_hdu"] == 2
    g = by_id[147246]
    assert g.image.shape == (543, 543) and g.psf.shape == (101, 101)
    assert g.meta["sdss_psf_scale"] == 0.396 and g.meta["sdss_psf_bias"] == 1000
    assert pathlib.Path(g.meta["sdss_psf"]) == bundled_path(SHERA_STEM + ".sdsspsf.fits")
    assert [pathlib.Path(p).name for p in g.meta["shera_outputs"]] == [
        "147246.0_150.416558_1.998697.g1_0.02.g2_0.00.fits"]


def test_metadata_matches_catalogue_tables(bundled):
    t = bundled.table
    for name, rel, rows in (("cosmos26", COSMOS, slice(None)), ("aegis", "cosmos/AEGIS_F814w_catalog.fits", slice(None)),
                            ("test100533", "cosmos/test_catalog.fits", slice(0, 1))):
        raw = fits_table(rel)[rows]
        sel = t["source"] == name
        np.testing.assert_array_equal(t["ident"][sel], raw["IDENT"])
        np.testing.assert_array_equal(t["mag"][sel], raw["MAG"])
        np.testing.assert_array_equal(t["weight"][sel], raw["WEIGHT"])
        np.testing.assert_array_equal(t["noise_variance"][sel], raw["NOISE_VARIANCE"])
        np.testing.assert_allclose(t["pixel_scale"][sel], raw["PIXEL_SCALE"], rtol=1e-7)
    # r_half: flux_radius of the *_fits.fits companion, matched by IDENT
    fr = fits_table("cosmos/real_galaxy_catalog_26_extension_example_fits.fits")
    lookup = dict(zip(fr["IDENT"].tolist(), fr["flux_radius"].tolist()))
    sel = t["source"] == "cosmos26"
    np.testing.assert_array_equal(t["r_half"][sel], [lookup[i] for i in t["ident"][sel]])
    fr23 = fits_table("cosmos/real_galaxy_catalog_23.5_example_fits.fits")
    assert t["r_half"][t["ident"] == 100533][0] == fr23["flux_radius"][fr23["IDENT"] == 100533][0]
    assert np.isnan(t["r_half"][t["source"] == "aegis"]).all()
    assert np.isnan(t["r_half"][t["ident"] == 147246]).all()
    assert np.isnan(t["mag"][t["ident"] == 147246]).all()


def test_stamp_shapes_from_headers(bundled, galaxies):
    shapes = bundled.stamp_shapes()
    np.testing.assert_array_equal(shapes, [g.image.shape for g in galaxies])


def test_open_reads_no_pixels_until_galaxy(monkeypatch):
    calls = []
    real = fits_headers.read_pixels

    def counting(path, index, what):
        calls.append((pathlib.Path(path).name, index))
        return real(path, index, what)

    monkeypatch.setattr(real_galaxy, "read_pixels", counting)  # the name Catalog reads through
    cat = open_catalog()
    assert calls == []
    gal = cat.galaxy(3)
    assert calls == [("real_galaxy_images_extension.fits", 3), ("real_galaxy_PSF_images_extension.fits", 3)]
    assert gal.ident == cat.ids[3]


def test_catalogue_without_image_files_opens(tmp_path):
    # Only the catalogue (and its fits companion) is copied: opening must not need the pixels.
    for rel in (COSMOS, COSMOS.replace(".fits", "_fits.fits")):
        shutil.copy(bundled_path(rel), tmp_path)
    cat = open_catalog(tmp_path / pathlib.Path(COSMOS).name)
    assert len(cat) == 100 and np.isfinite(cat.table["r_half"]).all()
    with pytest.raises(DataError, match=r"image file of galaxy 0 .*real_galaxy_images_extension\.fits"):
        cat.galaxy(0)


def test_pickle_is_small_and_reads_the_same(bundled, galaxies):
    blob = pickle.dumps(bundled)
    assert len(blob) < 64_000  # table + file list, no pixels or handles
    clone = pickle.loads(blob)
    j = int(np.flatnonzero(bundled.ids == 147246)[0])
    np.testing.assert_array_equal(clone.galaxy(j).image, galaxies[j].image)
    part = bundled.subset([j, 0])
    assert len(pickle.dumps(part)) < len(blob) / 3
    assert len(part._files) == 4  # unused files dropped
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(part)).galaxy(0).psf, galaxies[j].psf)


def test_subset_and_indices(bundled):
    sub = open_catalog(indices=[5, 2, 104])
    np.testing.assert_array_equal(sub.ids, bundled.ids[[5, 2, 104]])
    np.testing.assert_array_equal(sub.table["mag"], bundled.table["mag"][[5, 2, 104]])
    mask = bundled.table["source"] == "aegis"
    np.testing.assert_array_equal(bundled.subset(mask).ids, bundled.ids[mask])
    np.testing.assert_array_equal(bundled.subset(slice(10, 20, 3)).ids, bundled.ids[10:20:3])
    assert len(bundled.subset([])) == 0
    assert bundled.index_of(100533) == int(np.flatnonzero(bundled.ids == 100533)[0])
    with pytest.raises(InputError, match="out of range"):
        bundled.subset([0, 107])
    with pytest.raises(InputError, match="out of range for a catalogue of 107"):
        bundled.galaxy(107)
    with pytest.raises(InputError, match="IDENT 999999999"):
        bundled.index_of(999999999)


def test_bad_pixels_and_bad_psfs_name_the_galaxy(tmp_path):
    good = np.ones((9, 9))
    nan_image = good.copy()
    nan_image[4, 4] = np.nan
    zero_psf = np.zeros((5, 5))
    path = write_rgc(tmp_path, [good, nan_image, good, good * 2],
                      [good / 81, good / 81, zero_psf, np.full((5, 5), np.inf)], ident=np.array([11, 12, 13, 14]))
    cat = open_catalog(path)
    assert cat.table["source"].tolist() == ["my_catalog"] * 4
    gal = cat.galaxy(0)
    assert gal.ident == 11 and gal.weight == 0.5 and gal.mag == 23.0 and gal.noise_variance == 2e-6
    assert np.isnan(gal.r_half)
    with pytest.raises(InputError, match=r"galaxy 12 \(my_catalog\) image: 1 non-finite"):
        cat.galaxy(1)
    with pytest.raises(InputError, match=r"galaxy 13 \(my_catalog\) PSF: pixel sum is 0"):
        cat.galaxy(2)
    with pytest.raises(InputError, match=r"galaxy 14 \(my_catalog\) PSF: 25 non-finite"):
        cat.galaxy(3)


def test_missing_hdu_in_catalogue_entry(tmp_path):
    good = np.ones((9, 9))
    path = write_rgc(tmp_path, [good], [good], psf_hdu=np.array([5]))
    with pytest.raises(DataError, match=r"psf\.fits has no HDU 5: it has 1 HDUs"):
        open_catalog(path).galaxy(0)


def test_not_a_real_galaxy_catalog(tmp_path):
    path = tmp_path / "t.fits"
    fits.BinTableHDU.from_columns([fits.Column("IDENT", "K", array=[1])]).writeto(path)
    with pytest.raises(DataError, match="missing columns GAL_FILENAME"):
        open_catalog(path)


def test_any_fits_column_is_read_case_insensitively_and_follows_subsets(tmp_path):
    sky = np.array([0.3, 0.5, np.nan, 0.8, -0.1, 0.4])
    path = catalogue_with_columns(tmp_path / "cat.fits", SKY_VAR=sky, my_depth=np.arange(6, dtype=np.int16),
                                   LABEL=np.array(["a", "b", "c", "d", "e", "f"]),
                                   VEC=np.zeros((6, 2)), FLAG=np.ones(6, bool))
    cat = open_catalog(path)
    assert "SKY_VAR" not in cat.table and "my_depth" in cat.column_names()
    np.testing.assert_array_equal(cat.column("SKY_VAR"), sky)
    np.testing.assert_array_equal(cat.column("sky_var"), sky)  # FITS column names are case-insensitive
    depth = cat.column("MY_DEPTH")
    assert depth.dtype == np.float64 and depth.tolist() == [0, 1, 2, 3, 4, 5]
    np.testing.assert_array_equal(cat.column("mag"), cat.table["mag"])  # the standard table columns too
    sub = pickle.loads(pickle.dumps(cat.subset([4, 1])))
    np.testing.assert_array_equal(sub.column("Sky_Var"), sky[[4, 1]])
    with pytest.raises(DataError, match=r"^the catalogue has no column 'SKY_VARR'; did you mean 'SKY_VAR'\?"):
        cat.column("SKY_VARR")
    with pytest.raises(DataError, match="no column 'zzz'; its columns: ra, dec, .*SKY_VAR"):
        cat.column("zzz")
    for name in ("LABEL", "VEC", "FLAG"):
        with pytest.raises(DataError, match=f"column '{name}' of .* is not a numeric column with one value"):
            cat.column(name)


def test_a_column_missing_from_one_piece_of_a_combined_catalogue_is_nan_there(bundled):
    np.testing.assert_array_equal(bundled.column("noise_mean"), bundled.table["noise_mean"])
    psf_hdu = bundled.column("PSF_HDU")  # every RealGalaxyCatalog piece has it, the SHERA piece has no table
    shera = bundled.table["source"] == "shera147246"
    assert shera.sum() == 1 and np.isnan(psf_hdu[shera]).all()
    np.testing.assert_array_equal(psf_hdu[~shera], [bundled.psf_location(int(j))[1] for j in np.flatnonzero(~shera)])
