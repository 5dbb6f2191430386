"""Tests of shera_dask.catalog.sources: open_catalog by name, alias or path, its errors, and ``shera-dask info``."""

from __future__ import annotations

import numpy as np
import pytest
from astropy.io import fits
from catalog_files import fits_table

from shera_dask.catalog import (
    bundled_path,
    open_catalog,
    parametric_fits,
    read_stamp,
)
from shera_dask.errors import DataError, SheraError


@pytest.mark.parametrize("alias, name", [("test", "test100533"), ("cosmos23.5-psf", "cosmos23.5")])
def test_catalogue_aliases_open_the_named_sample(alias, name):
    from shera_dask.catalog import open_catalog

    a, b = open_catalog(alias), open_catalog(name)
    assert len(a) == len(b) > 0
    np.testing.assert_array_equal(a.ids, b.ids)
    np.testing.assert_array_equal(a.table["mag"], b.table["mag"])


def test_missing_files_and_hdus():
    with pytest.raises(DataError, match="nowhere.fits"):
        open_catalog("/nonexistent/nowhere.fits")
    with pytest.raises(DataError, match="neither a bundled sample"):
        open_catalog("cosmos27")
    path = bundled_path("cosmos/test_images.fits")
    with pytest.raises(DataError, match=r"test_images\.fits has no HDU 9: it has 4 HDUs"):
        read_stamp(path, 9)
    with pytest.raises(DataError, match="not found"):
        read_stamp("/nonexistent/x.fits")
    # the bright 23.5 sample: metadata and PSFs bundled, images not
    bright = open_catalog("cosmos23.5")
    assert len(bright) == 100
    psf, total = bright.psf(2)
    raw = fits.getdata(bundled_path("cosmos/real_galaxy_PSF_images.fits"), 2)
    np.testing.assert_allclose(psf, raw / raw.sum(), rtol=1e-14)
    assert total == pytest.approx(raw.sum(), rel=1e-14)
    with pytest.raises(DataError, match=r"galaxy 100027 \(cosmos23\.5\).*real_galaxy_images\.fits"):
        bright.galaxy(0)
    assert issubclass(DataError, SheraError)


def test_info_command(capsys):
    from shera_dask.cli import main

    assert main(["info", "aegis"]) == 0
    out = capsys.readouterr().out
    t = fits_table("cosmos/AEGIS_F814w_catalog.fits")
    assert "5 galaxies" in out
    assert f"{t['MAG'].min():.2f}" in out and f"{t['MAG'].max():.2f}" in out
    # stamp sizes (longest side) min / median / max, here from the pixels themselves
    sides = [max(fits.getdata(bundled_path(f"cosmos/{f}"), h).shape) for f, h in zip(t["GAL_FILENAME"], t["GAL_HDU"])]
    assert f"{min(sides)} / {np.median(sides):g} / {max(sides)}" in out
    assert main(["info", "cosmos23.5"]) == 0  # images not bundled: sizes unknown, the rest printed
    out = capsys.readouterr().out
    assert "100 galaxies" in out and "unknown (image file not found" in out and "real_galaxy_images.fits" in out
    n = parametric_fits("cosmos23.5")["sersic_n"]
    assert f"Sersic index n (single-Sersic fits): {np.nanmin(n):.2f} .. {np.nanmax(n):.2f}\n" in out
    assert main(["info", "test100533"]) == 0 and "Sersic index n" in capsys.readouterr().out
    assert main(["info", "aegis"]) == 0 and "Sersic" not in capsys.readouterr().out   # no parametric fits
    assert main(["info", "/nonexistent/cat.fits"]) == 2
    assert "cat.fits" in capsys.readouterr().err
