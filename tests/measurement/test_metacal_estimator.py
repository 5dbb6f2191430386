"""The built-in metacal estimator: its numbers on the analytic case, sigma_e, fixnoise, options, seeds.

The analytic case is that of tests/test_metacal.py: a Gaussian galaxy (covariance C) seen
through a Gaussian effective PSF (variance sp^2), whose metacal images are Gaussians of
covariance ``S C S^T + s^2 sp^2 1``.  Adaptive moments of a Gaussian are its covariance, so
every number of the estimator has a closed form, written out here.
"""

from __future__ import annotations

import numpy as np
import pytest

from analytic import gaussian_stamp
from shera_dask import measure
from shera_dask.errors import InputError
from shera_dask.measurement import KINDS, measure_arrays, resolve_estimator
from shera_dask.measurement.metacal import METACAL_KEYS, measure_metacal
from shera_dask.measurement.results import group_keys, measure_for_store

STEP = 0.01
SP = 2.0
COV = np.array([[5.0, 1.2], [1.2, 3.0]])
FLUX = 1000.0
N = 33


def shear_map(g1, g2):
    norm = 1.0 / np.sqrt(1.0 - g1 * g1 - g2 * g2)
    return norm * np.array([[1.0 + g1, g2], [g2, 1.0 - g1]])


def distortion(c):
    return np.array([c[0, 0] - c[1, 1], 2.0 * c[0, 1]]) / (c[0, 0] + c[1, 1])


def inputs(cov=COV, shear=(0.0, 0.0)):
    S = shear_map(*shear)
    image = gaussian_stamp(N, 1.0, S @ cov @ S.T + SP ** 2 * np.eye(2), FLUX)
    psf = gaussian_stamp(N, 1.0, SP ** 2 * np.eye(2))
    return image, psf / psf.sum()


def test_numbers_equal_the_closed_form():
    image, psf = inputs()
    res = measure_arrays(image[None], psf, estimator="metacal")
    assert tuple(res) == METACAL_KEYS
    s2 = (1.0 + 2.0 * STEP) ** 2 * SP ** 2

    def e_of(g1, g2):
        S = shear_map(g1, g2)
        return distortion(S @ COV @ S.T + s2 * np.eye(2))

    e0 = e_of(0, 0)
    np.testing.assert_allclose([res["e1_corr"][0], res["e2_corr"][0]], e0, atol=1e-7)
    for i in range(2):
        for j, (gp, gm) in enumerate((((STEP, 0), (-STEP, 0)), ((0, STEP), (0, -STEP)))):
            expected = (e_of(*gp)[i] - e_of(*gm)[i]) / (2 * STEP)
            assert abs(res[f"R{i + 1}{j + 1}"][0] - expected) < 1e-5
    t_img = np.trace(COV) + 2 * s2
    assert abs(res["R2"][0] - (1.0 - 2 * s2 / t_img)) < 1e-7
    assert res["flag"][0] == 0 and res["sigma_e"][0] == 0 and np.isinf(res["snr"][0])


def test_response_is_the_shear_response_of_e():
    # R from the metacal images equals the response of the same estimator to a real shear applied to
    # the galaxy (closed-form images sheared by +-0.005): metacal measures what it claims
    step = 0.005
    e = {}
    for sgn in (1, -1):
        for j in range(2):
            g = [0.0, 0.0]
            g[j] = sgn * step
            image, psf = inputs(shear=g)
            r = measure_arrays(image[None], psf, estimator="metacal")
            e[(j, sgn)] = np.array([r["e1_corr"][0], r["e2_corr"][0]])
    image, psf = inputs()
    r0 = measure_arrays(image[None], psf, estimator="metacal")
    for i in range(2):
        for j in range(2):
            true = (e[(j, 1)][i] - e[(j, -1)][i]) / (2 * step)
            assert abs(r0[f"R{i + 1}{j + 1}"][0] - true) < 2e-4   # the finite steps' O(g^2) differ


@pytest.mark.parametrize("fixnoise", [True, False])
def test_sigma_e_is_the_scatter_of_e(fixnoise):
    # 600 noise realisations at S/N ~ 20: sigma_e (from the noise's passage through the operation, and
    # the fixnoise field's) within 8% of the measured rms scatter of e1 and e2 (measured with 1500:
    # 0-4% above it, at S/N 20 and 50); snr = 2 / sigma_e
    image, psf = inputs()
    sigma = np.linalg.det(COV + SP ** 2 * np.eye(2)) ** 0.25
    var = (FLUX / (20.0 * sigma)) ** 2 / (4 * np.pi)
    rng = np.random.default_rng(11)
    stack = image + rng.standard_normal((600, N, N)) * np.sqrt(var)
    r = measure_arrays(stack, psf, sky_variance=var, estimator={"name": "metacal",
                                                               "options": {"fixnoise": fixnoise, "seed": 2}})
    assert (r["flag"] == 0).all()
    scatter = np.sqrt(0.5 * (r["e1_corr"].var() + r["e2_corr"].var()))
    assert abs(np.median(r["sigma_e"]) / scatter - 1.0) < 0.08
    np.testing.assert_allclose(r["sigma_e"] * r["snr"], 2.0, rtol=1e-12)
    # fixnoise doubles the noise: sigma_e grows by sqrt(2).  Over 100 images the ratio of medians is
    # 1.399-1.410 for fixnoise seeds 0, 2, 5, 9 (20 images: 1.379-1.396, too few for this tolerance)
    other = measure_arrays(stack[:100], psf, sky_variance=var,
                           estimator={"name": "metacal", "options": {"fixnoise": not fixnoise}})
    ratio = np.median(other["sigma_e"]) / np.median(r["sigma_e"][:100])
    assert abs(ratio - (np.sqrt(0.5) if fixnoise else np.sqrt(2.0))) < 0.02


def _noisy_responses(fixnoise, n_real, snr, dg=0.01):
    """Metacal R of noisy images and the true response of the same (noisy) estimator: e measured on
    images of the galaxy sheared by +-dg (closed form) with the same noise and fixnoise fields."""
    image, psf = inputs()
    sigma = np.linalg.det(COV + SP ** 2 * np.eye(2)) ** 0.25
    var = (FLUX / (snr * sigma)) ** 2 / (4 * np.pi)
    noise = np.random.default_rng(7).standard_normal((n_real, N, N)) * np.sqrt(var)
    est = {"name": "metacal", "options": {"fixnoise": fixnoise, "seed": 3}}
    r0 = measure_arrays(image + noise, psf, sky_variance=var, estimator=est)
    true = {}
    for j in range(2):
        e = []
        for sgn in (1, -1):
            g = [0.0, 0.0]
            g[j] = sgn * dg
            r = measure_arrays(inputs(shear=g)[0] + noise, psf, sky_variance=var, estimator=est)
            e.append(r[f"e{j + 1}_corr"])
        true[j] = (e[0] - e[1]) / (2 * dg)
    noiseless = measure_arrays(image[None], psf, estimator="metacal")
    return r0, true, noiseless


@pytest.mark.slow
def test_fixnoise_makes_the_response_unbiased():
    # S/N 20 (input noise), 500 realisations: with fixnoise, <R_ii> equals the true response of the
    # noisy estimator within 3 sigma (measured with 1000: -0.012 +- 0.015, +0.002 +- 0.015); without it R
    # is biased low by 7% (the noise sheared with the galaxy), an offset of more than 4 sigma here
    for fixnoise in (True, False):
        r0, true, _ = _noisy_responses(fixnoise, 500, 20.0)
        d = np.stack([r0["R11"] - true[0], r0["R22"] - true[1]])
        d = np.vstack([d, d.mean(axis=0)])                  # R11, R22 and their mean, per realisation
        z = d.mean(axis=1) / (d.std(axis=1) / np.sqrt(d.shape[1]))
        if fixnoise:
            assert np.abs(z).max() < 3.0
        else:
            assert z[2] < -4.0


@pytest.mark.slow
def test_noisy_response_matches_the_noiseless_one_at_snr_50():
    # the form: at S/N ~ 50 the mean R over realisations equals the noiseless galaxy's within its
    # error (400 realisations: error 0.008).  (With 3000 realisations the noisy estimator's own response
    # is measured 0.7-0.9% below the noiseless one at this S/N: the noise bias of e, which metacal's R
    # follows and calibrates.)
    r0, _, noiseless = _noisy_responses(True, 400, 50.0)
    for k in ("R11", "R22", "R12", "R21"):
        x = r0[k][r0["flag"] == 0]
        assert abs(x.mean() - noiseless[k][0]) < 3.0 * x.std() / np.sqrt(x.size)


def test_fixnoise_fields_follow_the_documented_stream():
    # image i of a stack gets rng_for(seed, galaxy_id, METACAL_NOISE_STREAM, i): two images equal in
    # pixels get different fields, the same seed gives identical numbers, noiseless images none
    from shera_dask.streams import METACAL_NOISE_STREAM, rng_for

    image, psf = inputs()
    stack = np.stack([image, image, image])
    sky = np.array([0.0, 0.05, 0.05])
    kw = dict(fixnoise=True, seed=9, galaxy_id=4)
    a = measure_metacal(stack, psf[None], np.zeros(3, int), sky, **kw)
    b = measure_metacal(stack, psf[None], np.zeros(3, int), sky, **kw)
    for k in METACAL_KEYS:
        np.testing.assert_array_equal(a[k], b[k])
    assert a["e1_corr"][1] != a["e1_corr"][2]
    assert a["sigma_e"][0] == 0 and a["sigma_e"][1] > 0
    # the field by hand, through the operation, turned back, added
    from shera_dask.measurement.hsm import adaptive_moment_arrays
    from shera_dask.metacal import metacal_operation

    op = metacal_operation(psf, STEP, "dilate")
    field = rng_for(9, 4, METACAL_NOISE_STREAM, 2).standard_normal((N, N)) * np.sqrt(0.05)
    noshear = op.images(image)[0] + np.rot90(op.images(np.rot90(field))[0], k=-1)
    m = adaptive_moment_arrays(noshear[None], np.full(1, 16.0), np.full(1, 16.0))
    assert abs(m["e1"][0] - a["e1_corr"][2]) < 1e-12
    c = measure_metacal(stack, psf[None], np.zeros(3, int), sky, fixnoise=True, seed=10, galaxy_id=4)
    assert c["e1_corr"][1] != a["e1_corr"][1]
    # a mask of noiseless images overrides their sky variance
    d = measure_metacal(stack, psf[None], np.zeros(3, int), sky, noiseless=[True, True, False], **kw)
    assert d["sigma_e"][1] == 0 and d["e1_corr"][1] == a["e1_corr"][0] and d["e1_corr"][2] == a["e1_corr"][2]


def test_options_and_kind():
    assert "metacal" in KINDS
    est = resolve_estimator({"name": "metacal", "options": {"step": 0.02, "psf_kind": "gauss",
                                                            "fixnoise": False, "seed": 4}})
    assert est.builtin and est.kind == "metacal" and est.options["step"] == 0.02
    assert resolve_estimator(est.to_dict()) == est
    assert resolve_estimator("metacal").to_dict() == {"name": "metacal", "kind": "metacal"}
    for bad, message in (({"steps": 1}, "unknown options"), ({"step": 0}, "step"), ({"psf_kind": "x"}, "psf_kind"),
                         ({"fixnoise": "yes"}, "fixnoise"), ({"seed": -1}, "seed"), ({"seed": 1.5}, "seed")):
        with pytest.raises(InputError, match=message):
            resolve_estimator("metacal", options=bad)
    with pytest.raises(InputError, match="metacal estimator, not 'shear'"):
        resolve_estimator({"name": "metacal", "kind": "shear"})
    with pytest.raises(InputError, match="built-in metacal"):
        resolve_estimator({"function": "shera_dask.measurement.example_plugin:measure", "kind": "metacal"})
    with pytest.raises(InputError, match="takes no options"):
        resolve_estimator("regauss", options={"step": 0.01})


def test_options_change_the_numbers_and_measure_names_them():
    image, psf = inputs()
    base = measure(image[None], psf, estimator="metacal")
    assert base.attrs["estimator_kind"] == "metacal" and base.attrs["method"] == "native"
    assert set(base.data_vars) == set(METACAL_KEYS)
    step = measure(image[None], psf, estimator={"name": "metacal", "options": {"step": 0.03}})
    # a larger step dilates the PSF more: a lower resolution and response
    assert step.R2.values[0] < base.R2.values[0] and step.R11.values[0] < base.R11.values[0]
    gauss = measure(image[None], psf, estimator={"name": "metacal", "options": {"psf_kind": "gauss"}})
    # for a round Gaussian PSF the narrowest acceptable Gaussian is the PSF dilated by ~(1 + step),
    # narrower than "dilate"'s 1 + 2 step: a higher resolution
    assert gauss.R2.values[0] > base.R2.values[0]


def test_bad_images_and_psfs_are_flagged():
    from shera_dask.measurement.flags import FLAGS

    image, psf = inputs()
    stack = np.stack([image, np.full_like(image, np.nan), np.zeros_like(image)])
    r = measure_arrays(stack, psf, estimator="metacal")
    assert r["flag"][0] == 0
    assert r["flag"][1] & FLAGS["NAN_INPUT"] and np.isnan(r["R11"][1])
    assert r["flag"][2] != 0 and np.isnan(r["e1_corr"][2])
    bad_psf = np.stack([psf, np.zeros_like(psf), psf])
    r = measure_arrays(np.stack([image] * 3), bad_psf, estimator="metacal")
    assert r["flag"][1] & FLAGS["BAD_PSF"] and r["flag"][0] == r["flag"][2] == 0
    # a PSF whose dilation amplifies the noise at every threshold (noise): flagged, numbers kept
    noisy_psf = psf + np.random.default_rng(1).normal(0, 3e-4, psf.shape)
    r = measure_arrays(image[None], noisy_psf, estimator="metacal")
    assert r["flag"][0] & FLAGS["METACAL_REFUSED"] and np.isfinite(r["e1_corr"][0])


def test_store_group_keys():
    est = resolve_estimator("metacal")
    keys = group_keys(est)
    assert keys[:3] == ("e1_corr", "e2_corr", "flag") and "e1" not in keys and {"R11", "R12", "R21", "R22", "R2", "sigma_e", "snr"} <= set(keys)
    image, psf = inputs()
    stack = np.stack([image, image])[None]          # (1 variant, 2 columns: noiseless, noisy)
    g = measure_for_store(est, stack, psf, 0.05, seed=3, galaxy_id=7, noiseless=[True, False])
    assert set(g) == set(keys) and g["e1_corr"].shape == (1, 2)
    assert g["sigma_e"][0, 0] == 0 and g["sigma_e"][0, 1] > 0
    # the run's seed unless the options name one
    g2 = measure_for_store(resolve_estimator("metacal", options={"seed": 3}), stack, psf, 0.05, seed=99,
                           galaxy_id=7, noiseless=[True, False])
    np.testing.assert_array_equal(g2["e1_corr"], g["e1_corr"])
