"""The kernel's periodic grid and its far-field wrap-around correction (shera_dask.kernel.wrap) against
larger margins and closed-form periodic truth."""

import numpy as np
import pytest

from shera_dask import kernel
from shera_dask.psf import GaussianPSF, StampPSF

from analytic import gaussian_stamp
from kernel_reference import wrapped_back


def test_big_input_does_not_wrap_into_a_small_stamp():
    """A stamp cut from a big input equals the same region of a big output: no periodic wrap-around."""
    rng = np.random.default_rng(11)
    image = gaussian_stamp(301, 0.03, 0.3**2 * np.eye(2)) + 0.002 * rng.uniform(size=(301, 301))
    psf = gaussian_stamp(41, 0.03, 0.05**2 * np.eye(2))
    psf /= psf.sum()
    target = GaussianPSF(0.8, 0.2)
    jac = kernel.jacobians([(0.03, -0.02)], [0.0])
    small = kernel.reconvolve(image, psf, target, jac, pixel_scale=0.03, size=15).images
    big = kernel.reconvolve(image, psf, target, jac, pixel_scale=0.03, size=101).images
    cut = slice(50 - 7, 50 + 8)
    assert np.abs(small - big[..., cut, cut]).max() <= 1e-9 * big.max()


def test_wrap_correction_removes_the_far_wings_that_fold_back():
    """At the 3-FWHM margin the Kolmogorov wings of the periodic copies still reach the stamp (~2e-4 of
    the peak); the second-order far-field correction leaves <1e-6, the first-order one (W times the flux
    alone) several times more (measured vs a 14-FWHM margin: 7.4e-7 and 6.2e-7 corrected, 5.4e-6 and
    2.0e-6 to first order, 2.5e-4 and 2.1e-4 without; bounds 2x)."""
    from shera_dask.catalog import open_catalog
    from shera_dask.psf import KolmogorovPSF

    target = KolmogorovPSF(0.8, 0.2)
    jac = kernel.jacobians([(0.05, 0.0), (0.0, 0.05)], [0.0, 90.0])
    cat = open_catalog("cosmos26")
    for i, bound in ((1, 1.5e-6), (3, 1.25e-6)):
        gal = cat.galaxy(i)
        kw = dict(pixel_scale=0.03, size=23)
        res = kernel.reconvolve(gal.image, gal.psf, target, jac, **kw)
        far = kernel.reconvolve(gal.image, gal.psf, target, jac, wrap_margin=14.0, **kw).images
        uncorrected = res.images + wrapped_back(res, target, 23)
        first_order = uncorrected - res.total_flux[..., None, None] * kernel.wrap_correction(target, res.grid_size, 23)
        peak = far.max()
        assert np.abs(res.images - far).max() <= bound * peak
        assert np.abs(first_order - far).max() > 1.5 * bound * peak
        assert np.abs(uncorrected - far).max() > 1e-4 * peak
    # nothing wraps for a target stamp smaller than the grid, and the correction is then exactly 0
    stamp = StampPSF(gaussian_stamp(21, 0.2, 0.4**2 * np.eye(2)), 0.2)
    np.testing.assert_allclose(kernel.wrap_correction(stamp, 41, 23), 0.0, atol=1e-15)
    # a stamp target wider than the grid folds back exactly by its own pixels
    wide = StampPSF(gaussian_stamp(61, 0.2, 1.5**2 * np.eye(2)), 0.2)
    folded = np.zeros((41, 41))
    for y in range(61):
        for x in range(61):
            folded[(y - 30 + 20) % 41, (x - 30 + 20) % 41] += wide.array[y, x]
    np.testing.assert_allclose(kernel.wrap_correction(wide, 41, 23), (folded - wide.array[10:51, 10:51])[9:32, 9:32],
                               rtol=0, atol=1e-12)


def test_wrap_correction_follows_the_galaxy_centroid_and_size():
    """The wrapped light of an off-centre elliptical galaxy, rotated by quarter and non-quarter turns and
    sheared: the centroid and second-moment terms take the error from ~4e-6 (first order) to ~2.5e-7 of
    the peak, for Kolmogorov and Moffat wings (measured vs a 14-FWHM margin: 2.6e-7 / 3.8e-6 Kolmogorov,
    2.3e-7 / 3.9e-6 Moffat; bound 2x)."""
    from shera_dask.psf import KolmogorovPSF, MoffatPSF

    image = gaussian_stamp(101, 0.03, np.array([[0.35, 0.1], [0.1, 0.2]]) ** 2, centre=(0.25, -0.15))
    psf = gaussian_stamp(41, 0.03, 0.05**2 * np.eye(2))
    psf /= psf.sum()
    jac = kernel.jacobians([(0.05, 0.0), (-0.03, 0.04)], [0.0, 90.0, 30.0])
    kw = dict(pixel_scale=0.03, size=25)
    for target in (KolmogorovPSF(0.8, 0.2), MoffatPSF(0.7, 0.2, beta=2.5)):
        res = kernel.reconvolve(image, psf, target, jac, **kw)
        far = kernel.reconvolve(image, psf, target, jac, wrap_margin=14.0, **kw).images
        first_order = (res.images + wrapped_back(res, target, 25)
                       - res.total_flux[..., None, None] * kernel.wrap_correction(target, res.grid_size, 25))
        peak = far.max()
        assert np.abs(res.images - far).max() <= 5e-7 * peak
        assert np.abs(first_order - far).max() > 2e-6 * peak
    with pytest.raises(ValueError, match="stamp side must be in 1..grid"):
        kernel.wrap_correction_terms(target, 41, 43)
    # the weights are the sheared deconvolved galaxy's moments (flux, centroid, raw second moments, output
    # pixels): analytic for a stamp wide enough that its truncation is negligible
    wide = gaussian_stamp(241, 0.03, np.array([[0.35, 0.1], [0.1, 0.2]]) ** 2, centre=(0.25, -0.15))
    res = kernel.reconvolve(wide, psf, target, jac, **kw)
    flux = res.total_flux.reshape(-1)
    coef = res.wrap_coefficients.reshape(-1, 6)
    inv = np.linalg.inv(jac.reshape(-1, 2, 2))
    centre = np.einsum("vij,j->vi", inv, [0.25, -0.15]) / 0.2
    np.testing.assert_allclose(-coef[:, 1:3] / flux[:, None], centre, rtol=0, atol=1e-9)
    cov = np.einsum("vij,jk,vlk->vil", inv, np.array([[0.35, 0.1], [0.1, 0.2]]) ** 2 - 0.05**2 * np.eye(2), inv) / 0.04
    np.testing.assert_allclose(2 * coef[:, 3] / flux - centre[:, 0] ** 2, cov[:, 0, 0], rtol=1e-9)
    np.testing.assert_allclose(coef[:, 4] / flux - centre[:, 0] * centre[:, 1], cov[:, 0, 1], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(2 * coef[:, 5] / flux - centre[:, 1] ** 2, cov[:, 1, 1], rtol=1e-9)


@pytest.mark.parametrize("size", [15, 16])
def test_wrap_margin_none_is_the_periodic_stamp(size):
    """wrap_margin=None: the stamp itself is the periodic grid (SHERA's and GalSim's convention): the
    closed-form Gaussian summed over the stamp's periods, to 3e-9 of the peak (measured 6.8e-10),
    and 5.7e-3 away from the sky's cut-out that the default margin gives."""
    p_c, p_t, sig_t = 0.03, 0.2, 0.35
    cov_f = np.diag([0.35**2, 0.2**2])
    image = gaussian_stamp((128, 140), p_c, cov_f + 0.05**2 * np.eye(2), flux=1000.0)
    psf = gaussian_stamp((65, 51), p_c, 0.05**2 * np.eye(2))
    psf /= psf.sum()
    target = StampPSF(gaussian_stamp(41, p_t, sig_t**2 * np.eye(2)), p_t)
    jac = kernel.jacobians([(0.05, 0.0), (0.03, 0.03)], [0.0, 33.0])
    periodic = kernel.reconvolve(image, psf, target, jac, pixel_scale=p_c, size=size, wrap_margin=None).images
    sky = kernel.reconvolve(image, psf, target, jac, pixel_scale=p_c, size=size).images
    period = size * p_t
    for v, a in enumerate(jac.reshape(-1, 2, 2)):
        inv = np.linalg.inv(a)
        cov = inv @ cov_f @ inv.T + sig_t**2 * np.eye(2)
        truth = sum(gaussian_stamp(size, p_t, cov, flux=1000.0, centre=(i * period, j * period))
                    for i in range(-3, 4) for j in range(-3, 4))
        got = periodic.reshape(-1, size, size)[v]
        assert np.abs(got - truth).max() <= 3e-9 * truth.max()
        assert np.abs(sky.reshape(-1, size, size)[v] - truth).max() > 1e-3 * truth.max()
