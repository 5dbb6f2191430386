"""The DTFT of finite stamps at arbitrary frequencies (shera_dask.fourier) against direct sums."""

import numpy as np
import pytest

from shera_dask.fourier import dtft, dtft_stack

from kernel_reference import direct_dtft


@pytest.mark.parametrize("shape", [(17, 17), (16, 23), (65, 51)])
def test_dtft_matches_direct_sum(shape):
    rng = np.random.default_rng(1)
    arr = rng.normal(size=shape)
    qx = rng.uniform(-4, 4, 50)  # outside [-pi, pi) too: the DTFT is periodic
    qy = rng.uniform(-4, 4, 50)
    exact = direct_dtft(arr, qx, qy)
    got = dtft(arr, qx, qy)
    assert np.abs(got - exact).max() <= 1e-8 * np.abs(arr).sum()


def test_dtft_stack_matches_direct_sums_of_each_stamp():
    """Stamps of different (odd and even) shapes in one NUFFT: each one's own DTFT, centre at n//2."""
    rng = np.random.default_rng(8)
    stamps = [rng.normal(size=shape) for shape in ((17, 17), (16, 23), (9, 30), (31, 12))]
    qx, qy = rng.uniform(-4, 4, 60), rng.uniform(-4, 4, 60)
    got = dtft_stack(stamps, qx, qy)
    assert got.shape == (4, 60)
    for stamp, row in zip(stamps, got):
        assert np.abs(row - direct_dtft(stamp, qx, qy)).max() <= 1e-9 * np.abs(stamp).sum()
