"""``sigma_e`` is the per-component error of the estimate beside it, for every built-in estimator.

The paper (section 9.3) has sigma_gamma = sigma_e / 2 = sqrt(4 pi n) sigma_sky / f_w: GalSim's
``corrected_shape_err`` is that sigma_gamma, a shear error.  The distortion estimators (REGAUSS,
BJ, LINEAR) store twice it, KSB (a shear estimator) stores it as it is.  Checked against what it
claims to be, the scatter of the estimate over noise realisations, and against GalSim itself.
"""

import numpy as np
import pytest

from shera_dask.measurement import measure_arrays

from extras import require

#: realisations per case: the ratio of a standard deviation from 2 x 400 values is good to ~2.5%
N_REALIZATIONS = 400


def _gaussian(n, sigma, e1=0.0, e2=0.0, flux=1.0):
    """An elliptical Gaussian of size sigma = det(M)^(1/4) and distortion (e1, e2), centred on n // 2."""
    e = np.hypot(e1, e2)
    t = 2.0 * sigma ** 2 / np.sqrt(1.0 - e * e)
    mxx, myy, mxy = 0.5 * t * (1 + e1), 0.5 * t * (1 - e1), 0.5 * t * e2
    y, x = np.mgrid[:n, :n] - n // 2
    det = mxx * myy - mxy ** 2
    img = np.exp(-0.5 * (myy * x * x + mxx * y * y - 2 * mxy * x * y) / det)
    return flux * img / img.sum()


def _cases():
    # a Gaussian galaxy (sigma 2.0 px, e = (0.1, -0.05)) through a round Gaussian PSF (sigma 1.5 px):
    # the observed image is a Gaussian of the summed covariances (exact, no pixel convolution needed)
    psf = _gaussian(31, 1.5)
    gal = _gaussian(31, np.sqrt(2.0 ** 2 + 1.5 ** 2), 0.06, -0.03)
    return psf, gal


@pytest.mark.parametrize("estimator", ["regauss", "bj", "linear", "ksb"])
def test_sigma_e_is_the_scatter_of_the_estimate_over_noise_realisations(estimator):
    """std(e_corr over realisations) / median(sigma_e) in [0.85, 1.2] at S/N ~ 25 and ~ 80 (both components
    pooled).  Before sigma_e was doubled for distortions it was ~1.9 for REGAUSS, BJ and LINEAR."""
    psf, gal = _cases()
    keys = ("g1_corr", "g2_corr") if estimator == "ksb" else ("e1_corr", "e2_corr")
    ratios = {}
    for flux, target in ((250.0, 25), (800.0, 80)):
        rng = np.random.default_rng(int(flux))
        stack = flux * gal + rng.standard_normal((N_REALIZATIONS,) + gal.shape)
        r = measure_arrays(stack, psf, sky_variance=1.0, estimator=estimator)
        ok = r["flag"] == 0
        assert ok.mean() > 0.99
        snr = float(np.median(r["snr"][ok]))
        assert 0.75 * target < snr < 1.35 * target, snr
        scatter = np.sqrt(0.5 * (np.var(r[keys[0]][ok], ddof=1) + np.var(r[keys[1]][ok], ddof=1)))
        ratios[target] = scatter / np.median(r["sigma_e"][ok])
        assert 0.85 <= ratios[target] <= 1.2, (estimator, snr, ratios)


def test_galsim_backend_sigma_e_is_twice_corrected_shape_err_for_distortions():
    """The galsim reference backend stores 2 x corrected_shape_err for REGAUSS/BJ/LINEAR and corrected_shape_err
    for KSB (GalSim called directly here), and the native backend agrees with it."""
    galsim = require("galsim")
    psf, gal = _cases()
    image = 500.0 * gal + np.random.default_rng(3).standard_normal(gal.shape)
    for estimator, factor in (("regauss", 2.0), ("bj", 2.0), ("linear", 2.0), ("ksb", 1.0)):
        res = galsim.hsm.EstimateShear(galsim.Image(image), galsim.Image(psf), sky_var=1.0,
                                       shear_est=estimator.upper(), guess_centroid=galsim.PositionD(16.0, 16.0))
        ref = measure_arrays(image, psf, sky_variance=1.0, estimator=estimator, method="galsim")
        nat = measure_arrays(image, psf, sky_variance=1.0, estimator=estimator)
        assert ref["sigma_e"] == pytest.approx(factor * res.corrected_shape_err, rel=1e-12), estimator
        assert nat["sigma_e"] == pytest.approx(ref["sigma_e"], rel=2e-6), estimator
