"""Noise stamps through a sheared, band-limited kernel and the statistics that compare their power
with the predictions: shared by test_noise_propagation.py and test_noise_shaping.py (the fixtures
``propagated`` and ``propagated_anisotropic`` of conftest.py)."""

import numpy as np
from scipy import stats

from shera_dask import noise as N


def kernel_setup():
    """A band-limited kernel whose pass band covers much of the output grid, with large shears.

    HST-like Gaussian PSF (sigma 1 input pixel at 0.03"), Gaussian target of FWHM 0.25" on
    0.06" pixels; shears big enough that the sheared power differs from the unsheared one by
    many statistical errors (the shear-free negative controls of the propagation tests).
    """
    from shera_dask import kernel
    from shera_dask.psf import GaussianPSF

    y, x = np.mgrid[-15:16, -15:16]
    psf = np.exp(-(x * x + y * y) / (2 * 1.0 ** 2))
    psf /= psf.sum()
    target = GaussianPSF(fwhm=0.25, scale=0.06)
    jac = kernel.jacobians([(0.3, 0.0), (0.1, -0.25)], [0.0, 30.0, 90.0])
    return kernel, psf, target, jac


def through_kernel(kernel, psf, target, jac, fields, M, ps=0.03, eps=1e-9):
    """Noise stamps through the kernel as reconvolve does it: the internal periodic grid, cut to M.

    One batched NUFFT for all stamps; equality with kernel.reconvolve stamp by stamp is checked
    in test_transfer_application_matches_reconvolve and the aliased test.
    """
    G = kernel.internal_grid_size(fields.shape[-2:], jac, pixel_scale=ps, target=target, size=M)
    TG, qxG, qyG, _ = kernel.transfer_function(psf, target, jac, pixel_scale=ps, size=G)
    return N.noise_field_through_transfer(fields, TG, qxG, qyG, size=M, eps=eps)


def predictions(kernel, psf, target, jac, xi, M, ps=0.03):
    """Stationary-noise predictions: the periodic power M^2 P_out (for whitening) on the M grid, and
    the expected power of an M x M cut-out (cropped_noise_power of the correlation function from a
    grid 4M wide, where it does not wrap)."""
    T, qx, qy, _ = kernel.transfer_function(psf, target, jac, pixel_scale=ps, size=M)
    periodic = N.propagated_noise_power(xi, T, qx, qy)
    Tb, qxb, qyb, _ = kernel.transfer_function(psf, target, jac, pixel_scale=ps, size=4 * M)
    big = N.propagated_noise_power(xi, Tb, qxb, qyb)
    crop = N.cropped_noise_power(N.output_correlation(big, 4 * M), M)
    return periodic, crop, big


def gaussian_correlation(sigma, half=20):
    d = np.arange(-half, half + 1)
    return np.exp(-(d[:, None] ** 2 + d[None, :] ** 2) / (4 * sigma ** 2))


def propagate(R=200, xi=None, M=32, n=160):
    """R pure-noise stamps (COSMOS by default) through the kernel; n input pixels cover the preimage
    of the M-pixel output stamp for every variant, with a margin for the kernel's reach."""
    kernel, psf, target, jac = kernel_setup()
    xi = N.cosmos_correlation(1.0) if xi is None else xi
    periodic, crop, big = predictions(kernel, psf, target, jac, xi, M)
    rng = np.random.default_rng(12)
    fields = np.stack([N.correlated_noise((n, n), xi, rng) for _ in range(R)])
    outs = through_kernel(kernel, psf, target, jac, fields, M)
    # the no-shear prediction, for the negative control
    _, crop0, _ = predictions(kernel, psf, target, kernel.jacobians([(0.0, 0.0)], [0.0]), xi, M)
    return dict(outs=outs, pred=crop, periodic=periodic, big=big, pred0=crop0[0, 0], M=M, n=n, xi=xi,
                field=fields[-1], kernel=kernel, psf=psf, target=target, jac=jac)


def bins(M, keep, nrad=5, nang=4):
    """Bin index of each rfft2 mode in |k| annuli x orientation sectors (-1: unused).

    Annuli span the kept modes (k > 0); orientation is taken mod pi (F(-k) = F(k)*), in
    sectors centred on 0, 45, 90, 135 degrees, where g1 and g2 change the power with
    opposite signs.
    """
    ky = np.fft.fftfreq(M)[:, None] * np.ones((1, M // 2 + 1))
    kx = np.fft.rfftfreq(M)[None, :] * np.ones((M, 1))
    k = np.hypot(kx, ky)
    ang = np.mod(np.arctan2(ky, kx) + np.pi / (2 * nang), np.pi)
    kmax = k[keep].max()
    r = np.minimum(np.floor(k / kmax * nrad).astype(int), nrad - 1)
    a = np.floor(ang / np.pi * nang).astype(int) % nang
    return np.where((k > 0) & keep, r * nang + a, -1), nrad * nang


def binned_chi2(power_samples, model, M, keep):
    """chi^2 of per-bin mean power (R samples) against a model, errors from the sample scatter.

    Errors come from the scatter of the per-realisation bin means, so correlations between
    modes of a finite stamp are accounted for.
    """
    b, nb = bins(M, keep)
    used = [j for j in range(nb) if np.count_nonzero(b == j) > 0]
    means = np.stack([power_samples[:, b == j].mean(axis=1) for j in used], axis=1)   # (R, nbins)
    data = means.mean(axis=0)
    err = means.std(axis=0, ddof=1) / np.sqrt(means.shape[0])
    mod = np.array([model[b == j].mean() for j in used])
    return float(np.sum(((data - mod) / err) ** 2)), len(used)


def accept(nb, n_tests):
    """chi^2 acceptance threshold: family-wise false-failure probability 1e-3 over n_tests tests."""
    return stats.chi2.ppf(1 - 1e-3 / n_tests, nb)


def stamp_power(images):
    """``|rfft2(ifftshift(o))|^2`` of stamps ``o`` (..., M, M) -> (..., M, M//2+1), counts^2."""
    return np.abs(np.fft.rfft2(np.fft.ifftshift(images, axes=(-2, -1)))) ** 2
