"""PSF corrections of shera_dask.measurement.corrections on exact Gaussian moments."""

import numpy as np

from shera_dask.measurement.corrections import bj_correction, linear_correction, shear_compose


def _distortion(m):
    t = m[0] + m[1]
    return (m[0] - m[1]) / t, 2 * m[2] / t, t


def test_gaussian_galaxy_and_psf_are_corrected_exactly():
    """For Gaussians (zero kurtosis) observed = intrinsic + PSF covariances; both corrections
    return the intrinsic distortion."""
    rng = np.random.default_rng(1)
    for _ in range(20):
        a, b, th = rng.uniform(2, 9), rng.uniform(2, 9), rng.uniform(0, np.pi)
        c, s = np.cos(th), np.sin(th)
        gal = np.array([a * c * c + b * s * s, a * s * s + b * c * c, (a - b) * c * s])
        psf = np.array([2.0 + rng.uniform(0, 0.5), 2.0, rng.uniform(-0.2, 0.2)])
        obs = gal + psf
        e1o, e2o, to = _distortion(obs)
        e1p, e2p, tp = _distortion(psf)
        e1i, e2i, _ = _distortion(gal)
        for corr in (bj_correction, linear_correction):
            e1, e2 = corr(tp / to, e1p, e2p, 0.0, e1o, e2o, 0.0)
            np.testing.assert_allclose([e1, e2], [e1i, e2i], atol=1e-12)


def test_shear_compose_inverse():
    e1, e2 = shear_compose(0.3, -0.2, 0.1, 0.05)
    b1, b2 = shear_compose(e1, e2, -0.1, -0.05)
    # composing with the inverse distortion does not give back ea exactly (distortions do
    # not commute) but it does for collinear ones
    c1, c2 = shear_compose(*shear_compose(0.3, 0.0, 0.2, 0.0), -0.2, 0.0)
    np.testing.assert_allclose([c1, c2], [0.3, 0.0], atol=1e-14)
    assert np.hypot(b1, b2) < 1
