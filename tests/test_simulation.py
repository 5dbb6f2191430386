"""simulate() against analytic truth, GalSim-rendered truth and the original IDL SHERA output."""

import warnings

import numpy as np
import pytest

import shera_dask
from shera_dask import kernel
from shera_dask.errors import BandLimitError, InputError
from shera_dask.psf import KolmogorovPSF, MoffatPSF

from analytic import gaussian_stamp, rotation
from extras import require

SHEARS = [(0.0, 0.0), (0.05, 0.0), (0.0, -0.05), (0.03, 0.03), (-0.02, 0.045)]
ROTATIONS = [0.0, 90.0, 33.0]


@pytest.mark.parametrize("pseudo_deconvolve", [True, False])
@pytest.mark.parametrize("size", [31, 30])
def test_elliptical_gaussian_matches_closed_form(pseudo_deconvolve, size):
    """Gaussian galaxy x Gaussian HST PSF -> sheared, rotated, Gaussian-convolved, sampled: <= 2e-9 of peak.

    The README claims 1e-8 of the peak; measured 4.4e-10 (every case), so the bound is ~5x the
    measured error: a 1e-7-level error anywhere in the kernel fails here.
    """
    p_c, p_t, sig_h, sig_t = 0.03, 0.2, 0.05, 0.35
    cov_f = rotation(0.4) @ np.diag([0.35**2, 0.2**2]) @ rotation(0.4).T
    centre = np.array([0.011, -0.02])
    image = gaussian_stamp((128, 140), p_c, cov_f + sig_h**2 * np.eye(2), flux=1000.0, centre=centre)
    psf = gaussian_stamp((65, 51), p_c, sig_h**2 * np.eye(2))
    target = gaussian_stamp(41, p_t, sig_t**2 * np.eye(2))
    out = shera_dask.simulate(image, psf, target, pixel_scale=p_c, target_scale=p_t, shears=SHEARS,
                              rotations=ROTATIONS, size=size, pseudo_deconvolve=pseudo_deconvolve)
    assert out.shape == (len(SHEARS), len(ROTATIONS), size, size)
    jac = kernel.jacobians(SHEARS, ROTATIONS)
    # without pseudo-deconvolution the HST PSF is part of the "galaxy" and gets sheared too
    cov_in = cov_f if pseudo_deconvolve else cov_f + sig_h**2 * np.eye(2)
    worst = 0.0
    for s in range(len(SHEARS)):
        for r in range(len(ROTATIONS)):
            inv = np.linalg.inv(jac[s, r])
            truth = gaussian_stamp(size, p_t, inv @ cov_in @ inv.T + sig_t**2 * np.eye(2), flux=1000.0,
                                   centre=inv @ centre)
            worst = max(worst, np.abs(out[s, r] - truth).max() / truth.max())
    assert worst <= 2e-9, f"max |image - closed form| = {worst:.2e} of the peak (measured 4.4e-10)"


def test_flux_normalisation_and_default_size():
    image = gaussian_stamp(61, 0.03, 0.2**2 * np.eye(2), flux=3.7)
    psf = gaussian_stamp(41, 0.03, 0.05**2 * np.eye(2))
    target = gaussian_stamp(25, 0.2, 0.4**2 * np.eye(2))
    # a 41-pixel stamp (8.2") holds all the light of this compact galaxy, up to the NUFFT tolerance
    kept = shera_dask.simulate(image, psf, target, pixel_scale=0.03, target_scale=0.2, shears=SHEARS, size=41)
    np.testing.assert_allclose(kept.sum(axis=(-2, -1)), image.sum(), rtol=1e-9)
    scaled = shera_dask.simulate(image, psf, target, pixel_scale=0.03, target_scale=0.2, shears=SHEARS, flux=1e4,
                                 size=41)
    np.testing.assert_allclose(scaled.sum(axis=(-2, -1)), 1e4, rtol=1e-9)
    kept = shera_dask.simulate(image, psf, target, pixel_scale=0.03, target_scale=0.2, shears=SHEARS)
    # default size: the paper's rule, odd; r_half of a circular Gaussian is 1.1774 sigma
    from shera_dask.stamps import stamp_size

    expected = stamp_size(1.1774 * 0.2 / 0.03, 2.3548 * 0.4, 0.03, 0.2)
    assert kept.shape[-1] == expected and expected % 2 == 1


def test_band_limit_violation_raises_with_the_wavenumber():
    image = gaussian_stamp(61, 0.03, 0.15**2 * np.eye(2))
    psf = gaussian_stamp(41, 0.03, 0.06**2 * np.eye(2))
    sharp = gaussian_stamp(31, 0.04, 0.05**2 * np.eye(2))
    with pytest.raises(BandLimitError, match=r"rad/arcsec.*broader than the HST PSF"):
        shera_dask.simulate(image, psf, sharp, pixel_scale=0.03, target_scale=0.04, size=31)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        shera_dask.simulate(image, psf, sharp, pixel_scale=0.03, target_scale=0.04, size=31, band_limit="warn")
    assert any("band limit" in str(w.message) for w in caught)


@pytest.mark.parametrize("change, message", [
    (dict(image=np.full((9, 9), np.nan)), "non-finite"),
    (dict(psf=np.zeros((9, 9))), "positive total"),
    (dict(psf=-np.ones((9, 9))), "positive total"),
    (dict(psf=np.ones((3, 3, 3))), "2-D"),
    (dict(target_scale=0.03), "larger than the input pixel scale"),
    (dict(target_scale=0.02), "larger than the input pixel scale"),
    (dict(size=0), "positive integer"),
    (dict(size=7.5), "positive integer"),
    (dict(shears=[(1.2, 0.0)]), r"\|g\| < 1"),
    (dict(rotations=[np.inf]), "finite angles"),
])
def test_bad_input_gets_a_specific_error(change, message):
    args = dict(image=gaussian_stamp(21, 0.03, 0.1**2 * np.eye(2)), psf=gaussian_stamp(21, 0.03, 0.05**2 * np.eye(2)),
                target_psf=gaussian_stamp(15, 0.2, 0.4**2 * np.eye(2)), pixel_scale=0.03, target_scale=0.2, size=15)
    args.update(change)
    with pytest.raises(InputError, match=message):
        shera_dask.simulate(args.pop("image"), args.pop("psf"), args.pop("target_psf"), **args)


def test_nan_in_target_psf_is_reported():
    with pytest.raises(InputError, match="target PSF"):
        shera_dask.simulate(np.ones((9, 9)), np.ones((9, 9)), np.array([[1.0, np.nan], [1.0, 1.0]]),
                            pixel_scale=0.03, target_scale=0.2)


# --------------------------------------------------------------------------------------------
# GalSim-rendered truth: realistic Sérsic and bulge+disk galaxies (parametric fits of the bright
# COSMOS sample) through an obscured-Airy HST PSF, against Convolve(gal.shear(g), Kolmogorov).

GALSIM_SHEARS = [(0.0, 0.0), (0.05, 0.0), (0.0, 0.05), (-0.035, 0.035)]
GALSIM_CASES = [(0.2, 0.7, 41), (0.396, 1.2, 21)]  # (target pixel scale, Kolmogorov FWHM, stamp size)


@pytest.fixture(scope="module")
def galsim_comparison():
    galsim = require("galsim")
    import galsim_truth as gt

    rows = []
    hst = gt.hst_like_psf()
    for ident, gal in gt.bright_sample_galaxies(6):
        image, psf_image = gt.observed(gal, hst)
        for scale, fwhm, size in GALSIM_CASES:
            target = KolmogorovPSF(fwhm, scale)
            out = shera_dask.simulate(image, psf_image, target, pixel_scale=gt.PIXEL_SCALE, target_scale=scale,
                                      shears=GALSIM_SHEARS, rotations=[0.0, 90.0], size=size, flux=gal.flux)
            for s, g in enumerate(GALSIM_SHEARS):
                for r, rot in enumerate((0.0, 90.0)):
                    truth_profile = galsim.Convolve(gal.rotate(rot * galsim.degrees).shear(g1=g[0], g2=g[1]),
                                                    galsim.Kolmogorov(fwhm=fwhm), galsim.Pixel(scale))
                    truth = gt.sky_truth(truth_profile, size, scale)
                    rows.append(dict(ident=ident, scale=scale, shear=s, rot=r, flux=out[s, r].sum(),
                                     truth_flux=truth.sum(), ours=gt.adaptive_moments(out[s, r]),
                                     truth=gt.adaptive_moments(truth)))
    return rows


def test_galsim_adaptive_moments_agree_per_image(galsim_comparison):
    de = np.array([np.subtract(r["ours"][:2], r["truth"][:2]) for r in galsim_comparison])
    dsigma = np.array([r["ours"][2] / r["truth"][2] - 1 for r in galsim_comparison])
    assert len(de) >= 6 * 2 * 4 * 2
    # README: |de| max 6.2e-6 per image; measured here max 6.2e-6, median 2.5e-7, |dsigma| 3.7e-6
    # (before the far-field wrap correction: 9.7e-6, 7.9e-7, 5.2e-5)
    assert np.abs(de).max() <= 8e-6, f"max |de| = {np.abs(de).max():.2e}"
    assert np.median(np.abs(de)) <= 5e-7, f"median |de| = {np.median(np.abs(de)):.2e}"
    assert np.abs(dsigma).max() <= 8e-6, f"max |dsigma/sigma| = {np.abs(dsigma).max():.2e}"


def test_galsim_flux(galsim_comparison):
    """Total flux is exact; the stamp holds the truth's stamp flux up to the wrap of far PSF wings."""
    import galsim_truth as gt

    ident, gal = gt.bright_sample_galaxies(1)[0]
    image, psf_image = gt.observed(gal, gt.hst_like_psf())
    jac = kernel.jacobians(GALSIM_SHEARS, [0.0, 90.0])
    res = kernel.reconvolve(image, psf_image / psf_image.sum(), KolmogorovPSF(0.7, 0.2), jac, pixel_scale=0.03,
                            size=41)
    # GalSim's profile has flux 1000; the rendered stamp lacks the Airy wings beyond 3.6" (0.5%)
    np.testing.assert_allclose(res.total_flux, image.sum(), rtol=1e-12)
    assert abs(image.sum() / gal.flux - 1) < 1e-2
    # in the stamp: what is left of the Kolmogorov wings folding back in after the far-field wrap
    # correction (measured 1.8e-4; 6.3e-4 without the correction)
    rel = np.array([r["flux"] / r["truth_flux"] - 1 for r in galsim_comparison])
    assert np.abs(rel).max() <= 3e-4


def test_galsim_shear_response(galsim_comparison):
    """e(g) - e(0) along the applied shear equals the truth's: <= 6e-5 per galaxy, <= 5e-6 on average.

    README: 3.8e-5 per galaxy and -2e-6 on average; measured 3.83e-5 and -2.00e-6 (bounds 1.6x and
    2.5x; 4.4e-5 and 6.4e-6 before the far-field wrap correction).
    """
    by_key = {(r["ident"], r["scale"], r["shear"], r["rot"]): r for r in galsim_comparison}
    biases = []
    for (ident, scale, s, rot), row in by_key.items():
        if s == 0:
            continue
        base = by_key[(ident, scale, 0, rot)]
        g = np.array(GALSIM_SHEARS[s])
        direction = g / np.hypot(*g)
        resp_ours = np.dot(np.subtract(row["ours"][:2], base["ours"][:2]), direction)
        resp_truth = np.dot(np.subtract(row["truth"][:2], base["truth"][:2]), direction)
        biases.append(resp_ours / resp_truth - 1)
    biases = np.array(biases)
    assert np.abs(biases).max() <= 6e-5, f"max per-galaxy |m| = {np.abs(biases).max():.2e}"
    assert abs(biases.mean()) <= 5e-6, f"mean m = {biases.mean():.2e}"


# --------------------------------------------------------------------------------------------
# The original IDL SHERA output for COSMOS 147246 (SDSS PSF, 0.396"/pixel, shear (0.02, 0)).

def test_matches_original_idl_shera_output():
    """README: e1, e2 within 4.3e-4 and 5e-6, size within 0.033%; measured 4.30e-4, 5.5e-6, 3.3e-4.

    The differences are IDL SHERA's interpolation errors (fixed); the bounds sit just above them
    (1.16x, 1.8x, 1.2x) so that a kernel drift of ~1e-4 in e or size fails.
    """
    require("galsim")  # the adaptive moments are galsim.hsm's
    import galsim_truth as gt
    from shera_dask.catalog import bundled_path, open_catalog, read_stamp

    gal = open_catalog("shera147246").galaxy(0)
    meta = gal.meta
    sdss = read_stamp(meta["sdss_psf"]) - meta["sdss_psf_bias"]
    ref = read_stamp(bundled_path("shera/147246.0_150.416558_1.998697.g1_0.02.g2_0.00.fits")) - 1000.0
    out = shera_dask.simulate(gal.image, gal.psf, sdss, pixel_scale=0.03, target_scale=0.396,
                              shears=[(0.02, 0.0)], flux=1000.0, size=ref.shape[0])[0, 0]
    # IDL normalised the stamp; here the total is 1000 (measured 5.4e-5 apart in the stamp)
    assert abs(out.sum() / ref.sum() - 1) <= 2e-4
    e1, e2, sigma = gt.adaptive_moments(out)
    r1, r2, rsigma = gt.adaptive_moments(ref)
    assert abs(e1 - r1) <= 5e-4, f"e1 - e1_IDL = {e1 - r1:.3e}"
    assert abs(e2 - r2) <= 1e-5, f"e2 - e2_IDL = {e2 - r2:.3e}"
    assert abs(sigma / rsigma - 1) <= 4e-4, f"sigma / sigma_IDL - 1 = {sigma / rsigma - 1:.3e}"


def test_anisotropic_target_psf_matches_galsim_truth():
    """A sheared Moffat target reaches every variant as it is (no turn of the PSF with the galaxy)."""
    galsim = require("galsim")
    import galsim_truth as gt

    ident, gal = gt.bright_sample_galaxies(1)[0]
    image, psf_image = gt.observed(gal, gt.hst_like_psf())
    target = MoffatPSF(0.8, 0.2, beta=3.0, g1=0.04, g2=-0.03)
    shears = [(0.0, 0.0), (0.05, 0.0), (-0.05, 0.0)]
    out = shera_dask.simulate(image, psf_image, target, pixel_scale=gt.PIXEL_SCALE, target_scale=0.2,
                              shears=shears, rotations=[0.0, 90.0], size=41, flux=gal.flux)
    psf_profile = galsim.Moffat(beta=3.0, fwhm=0.8).shear(g1=0.04, g2=-0.03)
    for s, g in enumerate(shears):
        for r, rot in enumerate((0.0, 90.0)):
            truth = gt.sky_truth(galsim.Convolve(gal.rotate(rot * galsim.degrees).shear(g1=g[0], g2=g[1]),
                                                 psf_profile, galsim.Pixel(0.2)), 41, 0.2)
            de = np.subtract(gt.adaptive_moments(out[s, r])[:2], gt.adaptive_moments(truth)[:2])
            assert np.abs(de).max() <= 1e-5, (s, r, de)


# --------------------------------------------------------------------------------------------
# The band-limit check of this kernel accepts LSST/HSC seeing and the original SHERA
# example, and those stay exact against GalSim truth made with real Tiny Tim PSF stamps.

TINY_TIM_SHEARS = [(0.0, 0.0), (0.05, 0.0), (0.0, 0.05), (-0.035, 0.035)]


def _tiny_tim_targets():
    from shera_dask.catalog import bundled_path, read_stamp
    from shera_dask.psf import MoffatPSF, StampPSF

    import galsim

    return [  # (name, our target, GalSim target or None for a stamp, output size)
        ("kolmogorov 0.6", KolmogorovPSF(0.6, 0.2), galsim.Kolmogorov(fwhm=0.6), 41),
        ("kolmogorov 0.7", KolmogorovPSF(0.7, 0.2), galsim.Kolmogorov(fwhm=0.7), 41),
        ("elliptical moffat 0.7", MoffatPSF(0.7, 0.2, beta=3.0, g1=0.03, g2=-0.02),
         galsim.Moffat(beta=3.0, fwhm=0.7).shear(g1=0.03, g2=-0.02), 41),
        ("shera example", StampPSF(read_stamp(bundled_path("shera/shera_target_PSF.fits")), 0.24), None, 35),
    ]


@pytest.fixture(scope="module")
def tiny_tim_comparison():
    import galsim

    import galsim_truth as gt

    rows = []
    jac = kernel.jacobians(TINY_TIM_SHEARS, [0.0, 90.0])
    for ident, gal, psf in gt.tiny_tim_sample(2):
        image = gt.discretely_observed(gal, psf)
        profile = gt.pixel_convolved(gal)
        for name, target, galsim_target, size in _tiny_tim_targets():
            # band_limit="raise" (the default): these targets must be accepted
            out = shera_dask.simulate(image, psf, target, pixel_scale=gt.PIXEL_SCALE, target_scale=target.scale,
                                      shears=TINY_TIM_SHEARS, rotations=[0.0, 90.0], size=size, flux=gal.flux)
            grid = kernel.internal_grid_size(image.shape, jac, pixel_scale=gt.PIXEL_SCALE, target=target, size=size)
            for s, g in enumerate(TINY_TIM_SHEARS):
                for r, rot in enumerate((0.0, 90.0)):
                    sheared = profile.rotate(rot * galsim.degrees).shear(g1=g[0], g2=g[1])
                    if galsim_target is None:
                        truth = gt.stamp_target_truth(sheared, target.array, grid, size, target.scale)
                    else:
                        truth = gt.sky_truth(galsim.Convolve(sheared, galsim_target, galsim.Pixel(target.scale)),
                                             size, target.scale)
                    rows.append(dict(ident=ident, case=name, shear=s, rot=r, ours=gt.adaptive_moments(out[s, r]),
                                     truth=gt.adaptive_moments(truth)))
    return rows


def test_tiny_tim_truth_adaptive_moments_agree_per_image(tiny_tim_comparison):
    de = np.array([np.subtract(r["ours"][:2], r["truth"][:2]) for r in tiny_tim_comparison])
    assert len(de) == 2 * 4 * len(TINY_TIM_SHEARS) * 2
    # measured 7.5e-7 (2.3e-6 before the far-field wrap correction)
    assert np.abs(de).max() <= 1.5e-6, f"max |de| = {np.abs(de).max():.2e}"


def test_tiny_tim_truth_shear_response_per_galaxy(tiny_tim_comparison):
    by_key = {(r["ident"], r["case"], r["shear"], r["rot"]): r for r in tiny_tim_comparison}
    biases = []
    for (ident, case, s, rot), row in by_key.items():
        if s == 0:
            continue
        base = by_key[(ident, case, 0, rot)]
        direction = np.array(TINY_TIM_SHEARS[s]) / np.hypot(*TINY_TIM_SHEARS[s])
        resp_ours = np.dot(np.subtract(row["ours"][:2], base["ours"][:2]), direction)
        resp_truth = np.dot(np.subtract(row["truth"][:2], base["truth"][:2]), direction)
        biases.append(resp_ours / resp_truth - 1)
    assert len(biases) == 2 * 4 * 3 * 2
    # measured 1.1e-5
    assert np.abs(biases).max() <= 3e-5, f"max per-galaxy |m| = {np.abs(biases).max():.2e}"


def test_band_limit_accepts_lsst_seeing_and_the_shera_example_on_real_galaxies():
    from shera_dask.catalog import bundled_path, open_catalog, read_stamp
    from shera_dask.psf import GaussianPSF, MoffatPSF, StampPSF

    gal = open_catalog("test100533").galaxy(0)
    shears, rotations = [(0.05, 0.0), (0.0, -0.05), (0.035, 0.035)], [0.0, 90.0]
    jac = kernel.jacobians(shears, rotations)
    shera_target = StampPSF(read_stamp(bundled_path("shera/shera_target_PSF.fits")), 0.24)
    for target in (shera_target, KolmogorovPSF(0.6, 0.2), KolmogorovPSF(0.7, 0.2),
                   MoffatPSF(0.7, 0.2, beta=3.0, g1=0.03, g2=-0.02)):
        res = kernel.reconvolve(gal.image, gal.psf, target, jac, pixel_scale=0.03, size=41)
        assert res.band_limited.all(), target.describe()
        # (Moffat wings: ~3e-9; Kolmogorov: < 1e-10)
        assert (res.band_limit_excess <= 1e-8).all() and (res.noise_gain <= 1 + 1e-9).all()
        shera_dask.simulate(gal.image, gal.psf, target, pixel_scale=0.03, target_scale=target.scale,
                            shears=shears, rotations=rotations, size=41)  # no BandLimitError
    cosmos = open_catalog("cosmos26")
    for i in (0, 17, 42):
        g = cosmos.galaxy(i)
        res = kernel.reconvolve(g.image, g.psf, KolmogorovPSF(0.6, 0.2), jac, pixel_scale=0.03, size=31)
        assert res.band_limited.all()
    # a target sharper than the HST PSF is still refused, with the reason
    with pytest.raises(BandLimitError, match=r"may be wrong by up to .* of the flux.*broader than the HST PSF"):
        shera_dask.simulate(gal.image, gal.psf, GaussianPSF(0.1, 0.04), pixel_scale=0.03, target_scale=0.04,
                            shears=shears, size=41)


def test_repeated_simulate_with_an_array_target_computes_its_moments_once(monkeypatch):
    from shera_dask import stamps

    calls = []
    original = stamps.fwhm_from_moments
    monkeypatch.setattr(stamps, "fwhm_from_moments", lambda img, *a, **k: calls.append(img.shape) or original(img, *a, **k))
    image = gaussian_stamp(31, 0.03, 0.12**2 * np.eye(2))
    psf = gaussian_stamp(21, 0.03, 0.05**2 * np.eye(2))
    target = gaussian_stamp(17, 0.3, 0.45**2 * np.eye(2)) * (1 + 1e-3 * np.arange(17))[:, None]  # a new stamp
    out = [shera_dask.simulate(image, psf, target.copy(), pixel_scale=0.03, target_scale=0.3, size=15)
           for _ in range(3)]
    assert calls.count((17, 17)) <= 1  # the target's FWHM, once
    assert np.array_equal(out[0], out[2])
