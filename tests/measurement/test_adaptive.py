"""Elliptical (HSM) adaptive moments: the convergence-rate bound of the accelerated iteration."""

import numpy as np


def _weights(img, p):
    from shera_dask.measurement.adaptive import MAX_MOMENT_NSIG2

    y, x = np.mgrid[:img.shape[0], :img.shape[1]]
    dx, dy = x - p[0], y - p[1]
    det = p[2] * p[4] - p[3] ** 2
    rho2 = (p[4] * dx * dx - 2 * p[3] * dx * dy + p[2] * dy * dy) / det
    return img * np.where(rho2 < MAX_MOMENT_NSIG2, np.exp(-0.5 * rho2), 0.0), dx, dy


def _direct_moments4(img, p):
    w, dx, dy = _weights(img, p)
    return np.array([[(w * dx ** a * dy ** b).sum() if a + b <= 4 else 0.0 for b in range(5)] for a in range(5)])


def _hsm_update(img, p):
    """HSM's unbounded update of the weight ``p = (x0, y0, Mxx, Mxy, Myy)``, by direct sums."""
    w, dx, dy = _weights(img, p)
    a = w.sum()
    return np.array([p[0] + 2 * (w * dx).sum() / a, p[1] + 2 * (w * dy).sum() / a,
                     4 * (w * dx * dx).sum() / a - p[2], 4 * (w * dx * dy).sum() / a - p[3],
                     4 * (w * dy * dy).sum() / a - p[4]])


def test_hsm_rate_bounds_the_spectral_radius_of_hsms_update():
    """_hsm_rate >= the spectral radius of the finite-difference Jacobian of HSM's update (in units
    of the weight's size) and close to it; ~0 for an elliptical Gaussian, where the update is exact.
    The fourth-order weighted moments it is computed from equal direct sums."""
    from shera_dask.measurement.adaptive import adaptive_moments
    from shera_dask.measurement.adaptive_kernels import _hsm_rate, _weighted_moments4

    rng = np.random.default_rng(3)
    y, x = np.mgrid[:32, :32]
    gauss = 1e3 * np.exp(-0.5 * ((x - 15.2) ** 2 / 6.0 + (y - 16.1) ** 2 / 3.0))
    expo = 1e3 * np.exp(-np.hypot((x - 15.7) / 1.3, (y - 15.1) / 2.0))
    cases = {"gaussian": gauss, "exponential": expo, "noisy": expo + rng.normal(0, 5.0, expo.shape),
             "noise": np.random.default_rng(7).normal(size=(8, 32, 32))[6]}   # converges slowly (127 it.)
    rates = {}
    for name, img in cases.items():
        r = adaptive_moments(img[None], [15.5], [15.5], [25.0], [0.0], [25.0], accelerate=False)
        assert r["status"][0] == 0, name
        p = np.array([r[k][0] for k in ("x0", "y0", "Mxx", "Mxy", "Myy")])
        sb2 = 0.5 * (p[2] + p[4] - np.hypot(p[2] - p[4], 2 * p[3]))
        scale = np.array([np.sqrt(sb2)] * 2 + [sb2] * 3)
        jac = np.empty((5, 5))
        for k in range(5):
            h = np.zeros(5)
            h[k] = 1e-5 * scale[k]
            jac[:, k] = (_hsm_update(img, p + h) - _hsm_update(img, p - h)) / (2 * h[k]) * scale[k] / scale
        radius = np.abs(np.linalg.eigvals(jac)).max()
        m = np.zeros((5, 5))
        _weighted_moments4(img, *p, m, np.empty((3, 32), dtype=np.int64), np.empty((3, 32)))
        np.testing.assert_allclose(m, _direct_moments4(img, p), rtol=1e-11, atol=1e-11 * np.abs(m).max())
        rates[name] = _hsm_rate(m, p, np.empty((5, 5)), np.empty((5, 5)))
        assert radius - 1e-6 <= rates[name] <= 1.5 * radius + 1e-6, (name, radius, rates[name])
    assert rates["gaussian"] < 1e-4
    assert 0.1 < rates["exponential"] < 0.6      # a cusp without PSF: 0.36
    assert rates["noise"] > 0.5
    # a weight narrow enough for the pixel-by-pixel branch (1/Mxx beyond the recurrence's range)
    p = np.array([15.1, 15.9, 0.01, 0.002, 0.012])
    m = np.zeros((5, 5))
    _weighted_moments4(cases["noise"], *p, m, np.empty((3, 32), dtype=np.int64), np.empty((3, 32)))
    assert m[0, 0] != 0
    np.testing.assert_allclose(m, _direct_moments4(cases["noise"], p), rtol=1e-12, atol=1e-14)
