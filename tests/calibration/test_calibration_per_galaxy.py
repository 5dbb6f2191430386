"""shera_dask.calibration.per_galaxy: the exact solution of the original/rotated pair."""

import numpy as np
import pytest

from shera_dask import calibration as cal
from shera_dask.errors import InputError

from calibration_cases import random_shapes
from paper_calibration import moment_distortion as _moment_distortion


def test_pair_solver_recovers_exact_shears():
    rng = np.random.default_rng(2)
    n = 4000
    e_int = random_shapes(rng, n, emax=0.9)
    g = random_shapes(rng, n, emax=0.3)
    for rot in ((0.0, 90.0), (0.0, 45.0), (10.0, 70.0)):
        phases = np.exp(2j * np.deg2rad(rot))
        obs = _moment_distortion(e_int[:, None] * phases, g[:, None])
        g_hat, e_hat, ok = cal.solve_pair_shears(obs, rot)
        assert ok.all()
        assert np.abs(g_hat - g).max() < 1e-8, rot
        assert np.abs(e_hat - e_int).max() < 1e-8, rot


def test_pair_solver_flags_bad_input():
    obs = np.array([[0.1 + 0.1j, -0.05 - 0.1j], [np.nan, 0.2], [0.1, 0.3]])
    g, e, ok = cal.solve_pair_shears(obs, (0, 90))
    assert ok[0] and not ok[1] and np.isnan(g[1]) and np.isnan(e[1])
    with pytest.raises(InputError):
        cal.solve_pair_shears(obs, (0, 180))
    with pytest.raises(InputError):
        cal.solve_pair_shears(obs[:, :1], (0,))
