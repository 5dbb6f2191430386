"""Tests of shera_dask.catalog.parametric: parametric fits and the ``*_fits.fits`` companion of a catalogue."""

from __future__ import annotations

import pathlib

import numpy as np
from astropy.io import fits
from catalog_files import fits_table
from catalogues import catalogue_with_columns, fits_companion

from shera_dask.catalog import (
    open_catalog,
    parametric,
    parametric_fits,
)


def test_sersic_index_from_the_parametric_fits_by_ident(bundled, tmp_path):
    """``sersic_n``: the single-Sérsic index of the fits file, by IDENT (100533 is row 0 of its
    catalogue, row 2 of the bright sample's fits), NaN where not viable or absent; no column for a
    catalogue whose fits have no Sérsic fit (cosmos26: flux_radius only)."""
    bright = parametric_fits("cosmos23.5")
    t = bundled.table
    expected = bright["sersicfit"][bright["ident"] == 100533, 2]
    assert expected.size == 1 and bright["ident"][2] == 100533 and bright["sersic_n"][0] != expected[0]
    np.testing.assert_array_equal(t["sersic_n"][t["ident"] == 100533], expected)
    assert np.isnan(t["sersic_n"][t["ident"] != 100533]).all()      # cosmos26, AEGIS, SHERA: no fits
    np.testing.assert_array_equal(open_catalog("test100533").table["sersic_n"], expected)
    np.testing.assert_array_equal(open_catalog("cosmos23.5").table["sersic_n"], bright["sersic_n"])
    for name in ("cosmos26", "aegis", "shera147246"):
        assert "sersic_n" not in open_catalog(name).table
    # a user catalogue's companion, rows reversed, one galaxy missing and one fit not viable
    path = catalogue_with_columns(tmp_path / "cat.fits", n=4)
    ids = fits.getdata(path, 1)["IDENT"]
    fit = bright["sersicfit"][:3]
    written = fits_companion(path, ids[3:0:-1], sersicfit=fit, viable_sersic=[1, 0, 1])
    assert pathlib.Path(written) == parametric.fits_companion(pathlib.Path(path))   # GalSim's name for it
    cat = open_catalog(path)
    np.testing.assert_array_equal(cat.table["sersic_n"], [np.nan, fit[2, 2], np.nan, fit[0, 2]])
    np.testing.assert_array_equal(cat.subset([3, 1]).table["sersic_n"], [fit[0, 2], fit[2, 2]])
    assert np.isnan(cat.table["r_half"]).all()                     # this companion has no flux_radius


def test_parametric_fits_columns_and_documented_meanings():
    p = parametric_fits()
    raw = fits_table("cosmos/real_galaxy_catalog_23.5_example_fits.fits")
    assert p["sersicfit"].shape == (100, 8) and p["bulgefit"].shape == (100, 16)
    assert p["hlr"].shape == (100, 3) and p["flux"].shape == (100, 4) and p["fit_status"].shape == (100, 5)
    np.testing.assert_array_equal(p["ident"], raw["IDENT"])
    np.testing.assert_array_equal(p["ident"], open_catalog("cosmos23.5").ids)  # same order as the catalogue
    # hlr is the circularised radius in arcsec: sqrt(q) * (major-axis radius in 0.03" pixels) * 0.03
    s, b, use_b = p["sersicfit"], p["bulgefit"], p["use_bulgefit"] == 1
    np.testing.assert_allclose(p["hlr"][:, 0], 0.03 * s[:, 1] * np.sqrt(s[:, 3]), rtol=1e-6)
    np.testing.assert_allclose(p["hlr"][use_b, 2], 0.03 * b[use_b, 1] * np.sqrt(b[use_b, 3]), rtol=1e-6)
    np.testing.assert_allclose(p["hlr"][use_b, 1], 0.03 * b[use_b, 9] * np.sqrt(b[use_b, 11]), rtol=1e-6)
    np.testing.assert_allclose(p["flux"][use_b, 3], p["flux"][use_b, 1] + p["flux"][use_b, 2], rtol=1e-6)
    np.testing.assert_array_equal(b[use_b, 2], 1.0)   # disk: n = 1
    np.testing.assert_array_equal(b[use_b, 10], 4.0)  # bulge: n = 4
    np.testing.assert_array_equal(p["sersic_n"], np.where(p["viable_sersic"] == 1, s[:, 2], np.nan))
    assert np.isnan(p["bulge_hlr"][~use_b]).all() and (p["bulge_hlr"][use_b] > 0).all()
    small = parametric_fits("cosmos26")
    assert "flux_radius" in small and "sersicfit" not in small and len(small["ident"]) == 100
