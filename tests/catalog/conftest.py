"""The bundled catalogue and its galaxies, opened once per test module that asks for them."""

import warnings

import pytest

from shera_dask.catalog import Catalog, PSFNormalisationWarning, open_catalog


@pytest.fixture(scope="module")
def bundled() -> Catalog:
    return open_catalog()


@pytest.fixture(scope="module")
def galaxies(bundled):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PSFNormalisationWarning)
        return list(bundled)
