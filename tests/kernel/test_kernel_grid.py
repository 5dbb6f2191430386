"""The kernel's internal grid: its size and the inversion back to the stamp (shera_dask.kernel.grid)."""

import numpy as np
import pytest

from shera_dask import kernel
from shera_dask.kernel import grid as kernel_grid
from shera_dask.psf import GaussianPSF


@pytest.mark.parametrize("grid, size", [(43, 29), (43, 43), (45, 31), (121, 81), (37, 1), (44, 30), (22, 21)])
def test_stamps_from_spectra_are_the_centre_of_the_inverse_fft(grid, size):
    """Both inversion paths (FFT on smooth sides, direct sums at the stamp's pixels on others) agree."""
    rng = np.random.default_rng(grid + size)
    images = rng.normal(size=(3, 2, grid, grid))
    spectra = np.fft.rfft2(np.fft.ifftshift(images, axes=(-2, -1)))
    start = grid // 2 - size // 2
    expected = images[..., start:start + size, start:start + size]
    got = kernel_grid.stamps_from_spectra(spectra, grid, size)
    assert got.shape == (3, 2, size, size)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12 * np.abs(images).max())
    assert kernel_grid._largest_prime_factor(grid) == {43: 43, 45: 5, 121: 11, 37: 37, 44: 11, 22: 11}[grid]


def test_internal_grid_holds_the_sheared_input_and_the_psf():
    target = GaussianPSF(1.0, 0.2)
    jac = kernel.jacobians([(0.05, 0.0)], [0.0, 45.0])
    n = kernel.internal_grid_size((543, 301), jac, pixel_scale=0.03, target=target, size=11)
    stretch = np.linalg.norm(np.linalg.inv(jac[0, 0]), 2)
    assert n % 2 == 1
    assert n * 0.2 >= 543 * 0.03 * stretch + 2 * kernel.WRAP_MARGIN_FWHM * 1.0
    assert kernel.internal_grid_size((21, 21), jac, pixel_scale=0.03, target=target, size=61) == 61
