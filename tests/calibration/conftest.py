"""Fixtures of the calibration tests: synthetic measurement Datasets with the bias M_TRUE, C_TRUE."""

import pytest

from shera_dask.testing import synthetic_measurements

from calibration_cases import C_TRUE, M_TRUE


@pytest.fixture(scope="module")
def exact_ds():
    return synthetic_measurements(3000, m=(M_TRUE, M_TRUE), c=(C_TRUE, C_TRUE), seed=11)


@pytest.fixture(scope="module")
def noisy_ds():
    return synthetic_measurements(3000, m=(M_TRUE, M_TRUE), c=(C_TRUE, C_TRUE), n_realizations=2, seed=21)
