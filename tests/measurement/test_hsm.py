"""The HSM estimators of shera_dask.measurement.hsm against galsim.hsm.EstimateShear.

Same tolerances as the REGAUSS comparison of tests/measurement/test_moments.py: the same
images flagged for the same reasons, e and centroids within 2-3e-6, sizes
2e-6 relative, the corrected estimate within 5e-5 (99% within 3e-6), R2
within 5e-7, sigma_e 2e-6 relative.
"""

import numpy as np
import pytest

from shera_dask.measurement import FLAGS, measure_arrays, result_keys

from hsm_samples import low_snr_sample, sersic_sample
from extras import require

galsim = require("galsim")


def _compare(groups, estimator, centroid=False):
    nat_all, ref_all = [], []
    for imgs, psfs, sky, centres in groups:
        guess = None
        if centroid:
            guess = (centres[:, 0] + 0.4, centres[:, 1] - 0.3)     # a guess, not the truth
        nat_all.append(measure_arrays(imgs, psfs, sky_variance=sky, estimator=estimator, centroid=guess))
        ref_all.append(measure_arrays(imgs, psfs, sky_variance=sky, estimator=estimator, centroid=guess,
                                      method="galsim"))
    keys = result_keys(estimator)
    nat = {k: np.concatenate([r[k] for r in nat_all]) for k in keys}
    ref = {k: np.concatenate([r[k] for r in ref_all]) for k in keys}
    return nat, ref


def _check(nat, ref, estimator, min_ok):
    g_ok = ref["flag"] == 0
    assert g_ok.sum() >= min_ok
    np.testing.assert_array_equal(nat["flag"], ref["flag"])
    both = g_ok
    for k, tol in (("e1", 2e-6), ("e2", 2e-6), ("x0", 3e-6), ("y0", 3e-6)):
        d = np.max(np.abs(nat[k][both] - ref[k][both]))
        assert d < tol, (k, d)
    for k in ("sigma", "flux"):
        d = np.max(np.abs(nat[k][both] / ref[k][both] - 1))
        assert d < 2e-6, (k, d)
    corr = ("g1_corr", "g2_corr") if estimator == "ksb" else ("e1_corr", "e2_corr")
    for k in corr:
        d = np.abs(nat[k][both] - ref[k][both])
        assert d.max() < 5e-5 and np.percentile(d, 99) < 3e-6, (k, np.sort(d)[-5:])
    d = np.abs(nat["R2"][both] - ref["R2"][both])
    assert d.max() < 5e-7, ("R2", d.max())
    noisy = both & (ref["sigma_e"] > 0)
    assert noisy.sum() > 0.5 * both.sum()
    d = np.abs(nat["sigma_e"][noisy] / ref["sigma_e"][noisy] - 1)
    assert d.max() < 2e-6, ("sigma_e", d.max())
    # the sample covers what it claims
    assert ref["R2"][g_ok].min() < 0.35 and ref["R2"][g_ok].max() > 0.8


@pytest.mark.parametrize("estimator", ["ksb", "bj", "linear"])
def test_estimators_match_galsim_hsm(estimator):
    groups = sersic_sample(galsim, seed=21, n_per_size=20, sizes=(24, 33, 48))
    nat, ref = _compare(groups, estimator)
    _check(nat, ref, estimator, min_ok=50)


@pytest.mark.parametrize("estimator", ["regauss", "ksb", "bj", "linear"])
def test_off_centre_galaxies_with_centroid_guess_match_galsim(estimator):
    """Galaxies 6-10 px off the stamp centre, measured from a guess near them, as GalSim's
    own HSM regression images are."""
    rng = np.random.default_rng(5)
    groups = sersic_sample(galsim, seed=22, n_per_size=14, sizes=(48, 64), offset=0.0)
    shifted = []
    for imgs, psfs, sky, centres in groups:
        # move each galaxy by whole pixels (np.roll keeps the pixels; the edges are ~0)
        out, cen = np.empty_like(imgs), centres.copy()
        for i in range(len(imgs)):
            dx, dy = rng.integers(6, 11, 2) * rng.choice([-1, 1], 2)
            out[i] = np.roll(imgs[i], (dy, dx), axis=(0, 1))
            cen[i] += (dx, dy)
        shifted.append((out, psfs, sky, cen))
    nat, ref = _compare(shifted, estimator, centroid=True)
    _check(nat, ref, estimator, min_ok=20)
    # the guess matters: from the stamp centre some of them fail or land elsewhere
    imgs, psfs, sky, cen = shifted[0]
    blind = measure_arrays(imgs, psfs, sky_variance=sky, estimator=estimator)
    guided = measure_arrays(imgs, psfs, sky_variance=sky, estimator=estimator,
                            centroid=(cen[:, 0], cen[:, 1]))
    ok = guided["flag"] == 0
    assert np.all(np.abs(guided["x0"][ok] - cen[ok, 0]) < 1.5)
    moved = (blind["flag"] != 0) | ~(np.abs(blind["x0"] - cen[:, 0]) < 1.5)
    assert moved.any()


def test_ksb_reports_shears_and_others_distortions():
    img = galsim.Gaussian(sigma=3.0).shear(g1=0.2, g2=-0.1)
    psf = galsim.Gaussian(sigma=1.5)
    image = galsim.Convolve(img, psf).drawImage(nx=48, ny=48, scale=1.0, method="no_pixel").array
    p = psf.drawImage(nx=48, ny=48, scale=1.0, method="no_pixel").array
    ksb = measure_arrays(image, p, estimator="ksb")
    assert "g1_corr" in ksb and "e1_corr" not in ksb
    for est in ("regauss", "bj", "linear"):
        res = measure_arrays(image, p, estimator=est)
        assert res["flag"] == 0
        # a Gaussian through a Gaussian PSF: every correction gives the intrinsic distortion
        e = galsim.Shear(g1=0.2, g2=-0.1)
        np.testing.assert_allclose([res["e1_corr"], res["e2_corr"]], [e.e1, e.e2], atol=2e-3)
    assert ksb["flag"] == 0 and abs(ksb["g1_corr"] - 0.2) < 0.05


def test_failures_are_flagged_per_image():
    good = galsim.Gaussian(sigma=2.5).drawImage(nx=32, ny=32, scale=1.0).array
    psf = galsim.Gaussian(sigma=1.2).drawImage(nx=32, ny=32, scale=1.0).array
    stack = np.stack([good, np.full_like(good, np.nan), np.zeros_like(good), good])
    for est in ("ksb", "bj", "linear"):
        res = measure_arrays(stack, psf, estimator=est)
        np.testing.assert_array_equal(res["flag"], [0, FLAGS["NAN_INPUT"], FLAGS["NO_FLUX"], 0])
        k = "g1_corr" if est == "ksb" else "e1_corr"
        assert np.isfinite(res[k][[0, 3]]).all() and np.isnan(res[k][[1, 2]]).all()


@pytest.mark.parametrize("estimator", ["regauss", "ksb", "bj", "linear"])
def test_non_square_masked_stamps_match_galsim(estimator):
    """Atlas-like stamps: non-square galaxy (41 x 53) and PSF (31 x 25) grids, zero background
    outside the footprint, galaxies up to 6 px off centre, measured from a guess near them."""
    rng = np.random.default_rng(7)
    imgs, psfs, cens = [], [], []
    for _ in range(12):
        psf = galsim.Moffat(beta=3, fwhm=rng.uniform(2, 3.5)).shear(e1=0.05, e2=-0.03)
        gal = galsim.Sersic(n=rng.uniform(0.8, 3), half_light_radius=rng.uniform(1.5, 4), flux=5e3).shear(
            e=rng.uniform(0, 0.5), beta=rng.uniform(0, 3) * galsim.radians)
        shift = rng.uniform(-6, 6, 2)
        im = galsim.Convolve(gal, psf).shift(*shift).drawImage(nx=53, ny=41, scale=1.0).array
        imgs.append(im * (im > 1e-3 * im.max()))
        psfs.append(psf.drawImage(nx=25, ny=31, scale=1.0).array)
        cens.append((26 + shift[0] + 0.3, 20 + shift[1] - 0.2))
    imgs, psfs, cens = np.array(imgs), np.array(psfs), np.array(cens)
    guess = (cens[:, 0], cens[:, 1])
    nat = measure_arrays(imgs, psfs, estimator=estimator, centroid=guess, sky_variance=0.1)
    ref = measure_arrays(imgs, psfs, estimator=estimator, centroid=guess, sky_variance=0.1, method="galsim")
    np.testing.assert_array_equal(nat["flag"], ref["flag"])
    assert np.all(ref["flag"] == 0)
    corr = ("g1_corr", "g2_corr") if estimator == "ksb" else ("e1_corr", "e2_corr")
    for k in corr:
        np.testing.assert_allclose(nat[k], ref[k], rtol=0, atol=3e-6, err_msg=k)
    np.testing.assert_allclose(nat["R2"], ref["R2"], rtol=0, atol=5e-7)


def test_regauss_failed_from_either_adaptive_step_like_galsim():
    """REGAUSS_FAILED where galsim.hsm reports it, from both of REGAUSS's own adaptive-moment steps:
    faint galaxies (S/N 4) through a double-peaked PSF.  On noise seeds 23, 122 and 204 the second
    pass on the galaxy converges and the re-Gaussianized image's moments fail; on seed 13 the second
    pass on the galaxy itself fails; seeds 5, 6, 12 are measured."""
    from shera_dask.measurement.adaptive import adaptive_moments

    psf_obj = (galsim.Gaussian(sigma=1.2) + galsim.Gaussian(sigma=1.2, flux=0.6).shift(4, 0)).withFlux(1.0)
    psf = psf_obj.drawImage(nx=32, ny=32, scale=1.0, method="no_pixel").array
    gal = galsim.Convolve(galsim.Gaussian(sigma=1.5), psf_obj).drawImage(nx=32, ny=32, scale=1.0,
                                                                         method="no_pixel").array
    gal *= 4.0 / np.sqrt((gal ** 2).sum())
    seeds = [5, 6, 12, 13, 23, 122, 204]
    imgs = np.array([gal + np.random.default_rng(s).normal(size=(32, 32)) for s in seeds])
    ref = measure_arrays(imgs, psf, sky_variance=1.0, method="galsim")
    nat = measure_arrays(imgs, psf, sky_variance=1.0)
    np.testing.assert_array_equal(ref["flag"], [0, 0, 0] + [FLAGS["REGAUSS_FAILED"]] * 4)
    np.testing.assert_array_equal(nat["flag"], ref["flag"])
    # failed images keep their adaptive moments, lose the correction
    assert np.isfinite(nat["e1"]).all() and np.isnan(nat["e1_corr"][3:]).all() and np.isfinite(nat["e1_corr"][:3]).all()
    # which step fails: HSM's second pass on the galaxy, from a round weight of its size
    s2 = nat["sigma"] ** 2
    second = adaptive_moments(imgs, nat["x0"], nat["y0"], s2, np.zeros(len(seeds)), s2, accelerate=False)
    np.testing.assert_array_equal(second["status"] != 0, [False, False, False, True, False, False, False])


@pytest.mark.parametrize("estimator", ["ksb", "bj", "linear"])
def test_low_snr_and_tiny_images_fail_exactly_where_galsim_does(estimator):
    """tests/measurement/test_moments.py's sample at HSM's limits (noise, unresolved, S/N 5-15), image by image
    (before the convergence-rate check and the collapsed-weight test, 15 of these 80 differed for
    each estimator; 54-55 fail in galsim.hsm)."""
    imgs, psf, labels = low_snr_sample(galsim)
    ref = measure_arrays(imgs, psf, sky_variance=1.0, estimator=estimator, method="galsim")
    nat = measure_arrays(imgs, psf, sky_variance=1.0, estimator=estimator)
    bad = [(labels[i], int(nat["flag"][i]), int(ref["flag"][i])) for i in np.flatnonzero(nat["flag"] != ref["flag"])]
    assert not bad, bad
    assert (ref["flag"] != 0).sum() >= 50 and (ref["flag"] == 0).sum() >= 20
    for k in result_keys(estimator)[:-1]:
        np.testing.assert_array_equal(np.isnan(nat[k]), np.isnan(ref[k]), err_msg=k)
