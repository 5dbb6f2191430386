"""Tests of shera_dask.catalog.bundled: the bundled package data, installed with the package, and its samples."""

from __future__ import annotations

import importlib.resources
import os
import pathlib
import shutil
import subprocess
import sys

import numpy as np
import pytest
from astropy.io import fits
from catalog_files import COSMOS

import shera_dask.catalog as catalog_package
from shera_dask.catalog import (
    bundled_path,
    cosmos_noise_correlation,
    open_catalog,
)
from shera_dask.errors import DataError


def test_bundled_path_uses_installed_package_data():
    via_resources = pathlib.Path(str(importlib.resources.files("shera_dask.data") / COSMOS))
    assert bundled_path(COSMOS) == via_resources
    assert via_resources.is_file()
    assert bundled_path("").is_dir() and (bundled_path("") / "README.md").is_file()
    with pytest.raises(DataError, match="no_such_file.fits"):
        bundled_path("cosmos/no_such_file.fits")


def test_package_data_is_installed_with_the_package(tmp_path):
    """Build the package as pip would (setuptools build_py, driven by pyproject.toml) into a
    fresh folder and read the bundled sample from there, away from the source tree."""
    repo = pathlib.Path(catalog_package.__file__).resolve().parents[2]
    src = tmp_path / "src"
    shutil.copytree(repo / "shera_dask", src / "shera_dask",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    shutil.copy(repo / "pyproject.toml", src)
    (src / "README.md").write_text("stub\n")
    build = tmp_path / "build"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    subprocess.run([sys.executable, "-c", "from setuptools import setup; setup()", "-q", "build_py", "-d", str(build)],
                   cwd=src, env=env, check=True, capture_output=True)
    probe = ("import warnings, shera_dask.catalog as c; warnings.simplefilter('ignore');"
             "cat = c.open_catalog(); gals = list(cat); c.parametric_fits(); c.cosmos_noise_correlation();"
             "c.open_catalog('cosmos23.5').psf(0);"
             "print(c.__file__); print(c.bundled_path('')); print(len(gals))")
    out = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, env={**env, "PYTHONPATH": str(build)},
                         check=True, capture_output=True, text=True).stdout.split()
    assert pathlib.Path(out[0]).is_relative_to(build)
    assert pathlib.Path(out[1]) == build / "shera_dask" / "data"
    assert out[2] == "107"
    assert (build / "shera_dask" / "data" / "README.md").is_file()


def test_bundled_sample_composition(bundled):
    assert len(bundled) == 107
    sources = bundled.table["source"]
    counts = {s: int((sources == s).sum()) for s in np.unique(sources)}
    assert counts == {"cosmos26": 100, "test100533": 1, "aegis": 5, "shera147246": 1}
    assert bundled.ids.dtype == np.int64
    assert len(np.unique(bundled.ids)) == len(bundled), "IDENTs must be unique across pieces"
    assert 100533 in bundled.ids and 147246 in bundled.ids
    for key in ("ident", "mag", "weight", "pixel_scale", "noise_variance", "r_half", "source"):
        assert len(bundled.table[key]) == len(bundled)
    # the pieces opened by name are the same rows
    for name in ("cosmos26", "test100533", "aegis", "shera147246"):
        piece = open_catalog(name)
        np.testing.assert_array_equal(piece.ids, bundled.ids[sources == name])


def test_cosmos_noise_correlation():
    cf, scale = cosmos_noise_correlation()
    raw = fits.getdata(bundled_path("cosmos/acs_I_unrot_sci_20_cf.fits"))
    assert cf.shape == (81, 81) and cf.dtype == np.float64 and scale == 0.03
    np.testing.assert_array_equal(cf, raw)
    assert np.unravel_index(np.argmax(cf), cf.shape) == (40, 40)  # zero lag = variance
    # a correlation function is point-symmetric: xi(d) = xi(-d)
    np.testing.assert_allclose(cf, cf[::-1, ::-1], rtol=0, atol=1e-3 * cf.max())
