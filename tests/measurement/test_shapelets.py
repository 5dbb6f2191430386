"""Circular (KSB) adaptive moments and shapelet moments against analytic Gaussians."""

import numpy as np

from shera_dask.measurement.shapelets import circular_moments, shapelet_moments


def _gaussian(n, x0, y0, s, flux=1e3):
    y, x = np.mgrid[:n, :n]
    return flux * np.exp(-0.5 * ((x - x0) ** 2 + (y - y0) ** 2) / s ** 2) / (2 * np.pi * s * s)


def test_circular_weight_of_a_round_gaussian_is_the_gaussian():
    imgs = np.stack([_gaussian(48, 23.3, 24.8, 3.0), _gaussian(48, 21.0, 22.5, 4.5)])
    res = circular_moments(imgs, [23.5, 23.5], [23.5, 23.5], [5.0, 5.0])
    np.testing.assert_array_equal(res["status"], 0)
    np.testing.assert_allclose(res["x0"], [23.3, 21.0], atol=1e-5)
    np.testing.assert_allclose(res["y0"], [24.8, 22.5], atol=1e-5)
    np.testing.assert_allclose(res["sigma"], [3.0, 4.5], rtol=1e-5)
    # at the fixed point the odd and the second-order radial moments vanish
    m = res["moments"]
    assert np.all(np.abs(m[:, 1, 0] / m[:, 0, 0]) < 1e-5)
    assert np.all(np.abs((m[:, 2, 0] + m[:, 0, 2]) / m[:, 0, 0]) < 1e-5)
    # flux = sqrt(4 pi) sigma m00 for a Gaussian matched by its weight
    np.testing.assert_allclose(np.sqrt(4 * np.pi) * res["sigma"] * m[:, 0, 0], 1e3, rtol=1e-5)


def test_shapelet_moments_equal_direct_sums():
    rng = np.random.default_rng(0)
    img = rng.normal(size=(1, 20, 24))
    s, x0, y0 = 2.7, 11.2, 9.6
    m = shapelet_moments(img, [x0], [y0], [s], order=4)[0]
    from numpy.polynomial.hermite import hermval
    from math import factorial, pi, sqrt

    def h(k, u):  # orthonormal Hermite function of the weight sigma s
        c = np.zeros(k + 1)
        c[k] = 1
        return hermval(u, c) * np.exp(-0.5 * u * u) / sqrt(2.0 ** k * factorial(k) * sqrt(pi) * s)

    y, x = np.mgrid[:20, :24]
    for a in range(5):
        for b in range(5):
            direct = np.sum(img[0] * h(a, (x - x0) / s) * h(b, (y - y0) / s))
            np.testing.assert_allclose(m[a, b], direct, rtol=1e-10, atol=1e-12)
