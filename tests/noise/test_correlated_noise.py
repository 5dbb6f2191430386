"""Tests of shera_dask.noise.correlated: the COSMOS correlation function, correlated fields, padding.

Statistical tests compare against analytic expectations with errors that are
either analytic (Gaussian / Poisson moments, Bartlett's formula for correlation
estimates) or measured from the realisations themselves; each has a negative
control showing that the statistic does detect a wrong model.
"""

import numpy as np
import pytest

from shera_dask import noise as N
from shera_dask.errors import InputError


def _bartlett_sigma(xi, lags, npairs):
    """Standard error of a correlation estimate at each lag (Gaussian field, known zero mean)."""
    c = xi.shape[0] // 2
    pad = np.zeros((xi.shape[0] * 2 - 1,) * 2)
    o = c
    pad[o:o + xi.shape[0], o:o + xi.shape[1]] = xi
    out = []
    for dy, dx in lags:
        plus = np.roll(pad, (-dy, -dx), (0, 1))
        minus = np.roll(pad, (dy, dx), (0, 1))
        out.append(np.sqrt((np.sum(pad ** 2) + np.sum(plus * minus)) / npairs(dy, dx)))
    return np.array(out)


def test_cosmos_correlation_scaled_and_positive():
    xi = N.cosmos_correlation(7.5e-6)
    assert xi.shape == (81, 81)
    assert xi[40, 40] == pytest.approx(7.5e-6)
    np.testing.assert_array_equal(xi, xi[::-1, ::-1])
    assert xi[40, 41] / xi[40, 40] > 0.4          # strongly correlated neighbours (drizzle)
    # positive: a correlation function's power spectrum is >= 0 (its DTFT, sampled finely)
    power = np.fft.rfft2(np.fft.ifftshift(np.pad(xi, 60))).real
    assert power.min() >= -1e-9 * power.max(), power.min() / power.max()
    # and the noise drawn with it has that correlation (test_correlated_noise_has_the_correlation_function)


def test_correlated_noise_has_the_correlation_function():
    xi = N.cosmos_correlation(1.0)
    n = 512
    field = N.correlated_noise((n, n), xi, np.random.default_rng(4), variance=2.0)
    est = N.correlation_from_pixels(field, np.ones_like(field, bool), max_lag=3)
    lags = [(dy, dx) for dy in range(-3, 4) for dx in range(-3, 4)]
    truth = np.array([2.0 * xi[40 + dy, 40 + dx] for dy, dx in lags])
    got = np.array([est[3 + dy, 3 + dx] for dy, dx in lags])
    sig = _bartlett_sigma(2.0 * xi, lags, lambda dy, dx: (n - abs(dy)) * (n - abs(dx)))
    z = (got - truth) / sig
    assert np.max(np.abs(z)) < 4.5, z
    # negative control: the white-noise hypothesis is rejected at lag (0, 1)
    assert abs(got[lags.index((0, 1))]) / sig[lags.index((0, 1))] > 50


def test_correlation_from_pixels_masks_the_galaxy():
    xi = N.cosmos_correlation(1.0)
    n = 200
    field = N.correlated_noise((n, n), xi, np.random.default_rng(8))
    y, x = np.mgrid[:n, :n] - n // 2
    stamp = field + 200.0 * np.exp(-(x ** 2 + y ** 2) / (2 * 6.0 ** 2))
    est = N.correlation_from_pixels(stamp, max_lag=2)
    npix = n * n * 0.9   # the default mask drops the galaxy (a few per cent of the stamp)
    lags = [(0, 0), (0, 1), (1, 0), (1, 1)]
    sig = _bartlett_sigma(xi, lags, lambda dy, dx: npix)
    for (dy, dx), s in zip(lags, sig):
        assert abs(est[2 + dy, 2 + dx] - xi[40 + dy, 40 + dx]) < 4.5 * s
    # negative control: using all pixels, the galaxy dominates
    allpix = N.correlation_from_pixels(stamp, np.ones_like(stamp, bool), max_lag=2)
    assert allpix[2, 2] > 5 * xi[40, 40]


def test_pad_with_noise():
    rng = np.random.default_rng(2)
    img = np.arange(21 * 14, dtype=float).reshape(21, 14) + 1000.0
    out = N.pad_with_noise(img, 64, N.cosmos_correlation(1.0), 3.0, rng)
    assert out.shape == (64, 64)
    y0, x0 = 32 - 10, 32 - 7
    np.testing.assert_array_equal(out[y0:y0 + 21, x0:x0 + 14], img)
    assert out[y0 + 10, x0 + 7] == img[10, 7]          # centre pixel lands on size//2
    outside = np.ones((64, 64), bool)
    outside[y0:y0 + 21, x0:x0 + 14] = False
    xi = 3.0 * N.cosmos_correlation(1.0)
    s = _bartlett_sigma(xi, [(0, 0)], lambda dy, dx: outside.sum())[0]
    assert abs(np.mean(out[outside] ** 2) - 3.0) < 5 * s
    with pytest.raises(InputError, match="larger than the padded size"):
        N.pad_with_noise(img, 20, None, None, rng)
    # estimated statistics: a noise stamp padded with noise of its own variance
    stamp = N.correlated_noise((60, 60), xi, np.random.default_rng(3))
    padded = N.pad_with_noise(stamp, 256, None, None, np.random.default_rng(5))
    ring = padded.copy()
    ring[98:158, 98:158] = np.nan
    assert np.nanvar(ring) == pytest.approx(np.var(stamp), rel=0.25)
