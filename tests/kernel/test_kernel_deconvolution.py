"""The pseudo-deconvolution filter's parameters, in the filter and in the kernel (shera_dask.kernel.deconvolution)."""

import numpy as np
import pytest

from shera_dask import kernel
from shera_dask.fourier import dtft
from shera_dask.psf import GaussianPSF

from analytic import gaussian_stamp
from kernel_reference import wrapped_back


@pytest.mark.parametrize("threshold, exponent", [(0.3, 8.0), (0.7, 40.0)])
def test_threshold_and_exponent_reach_the_filter_and_the_kernel(threshold, exponent):
    """Y = 1 / (1 + |threshold / G_C|^exponent) with the given parameters, and reconvolve uses them."""
    rng = np.random.default_rng(3)
    gc = rng.uniform(0.0, 1.0, 200) * np.exp(1j * rng.uniform(0, 2 * np.pi, 200))
    y = kernel.pseudo_deconvolution_filter(gc, threshold=threshold, exponent=exponent)
    np.testing.assert_allclose(y, 1 / (1 + np.abs(threshold / gc) ** exponent), rtol=1e-12, atol=1e-300)
    image = gaussian_stamp(41, 0.03, np.diag([0.1, 0.06]) ** 2) + 1e-3 * rng.normal(size=(41, 41))
    psf = gaussian_stamp(61, 0.03, 0.2**2 * np.eye(2))    # broad: Y < 1 inside the target band
    psf /= psf.sum()
    target = GaussianPSF(0.9, 0.2)
    jac = kernel.jacobians([(0.02, 0.01)], [0.0, 90.0])
    grid = kernel.internal_grid_size(image.shape, jac, pixel_scale=0.03, target=target, size=15)
    kw = dict(pixel_scale=0.03, size=grid, band_limit_tol=1.0, noise_gain_tol=np.inf)
    res = kernel.reconvolve(image, psf, target, jac, threshold=threshold, exponent=exponent, **kw)
    tf, qx, qy, _ = kernel.transfer_function(psf, target, jac, pixel_scale=0.03, size=grid, threshold=threshold,
                                             exponent=exponent)
    periodic = res.images + wrapped_back(res, target, grid)
    rfft = np.fft.rfft2(np.fft.ifftshift(periodic, axes=(-2, -1)))
    predicted = (tf * dtft(image, qx, qy)).sum(axis=-3)
    assert np.abs(rfft - predicted).max() < 2e-9 * np.abs(predicted).max()
    default = kernel.reconvolve(image, psf, target, jac, **kw)
    assert np.abs(default.images - res.images).max() > 1e-4 * np.abs(res.images).max()
