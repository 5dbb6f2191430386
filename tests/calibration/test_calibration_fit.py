"""shera_dask.calibration.fit: fit_shear_bias against the truth and the estimator written out from section 9."""

import json

import numpy as np
import pytest
import xarray as xr

from shera_dask import calibration as cal
from shera_dask.calibration import estimator, weighting
from shera_dask.config import default_shears
from shera_dask.testing import synthetic_measurements

from calibration_cases import C_TRUE, M_TRUE
from paper_calibration import moment_distortion as _moment_distortion
from paper_calibration import paper_fit as _paper_fit


def test_fit_recovers_m_and_c_within_bootstrap_errors(exact_ds):
    res = cal.fit_shear_bias(exact_ds, n_bootstrap=400, seed=0)
    d = cal.shear_bias_dict(res)
    for a in ("1", "2"):
        # errors small enough for the test to mean something ...
        assert d[f"m{a}_err"] < 4e-3 and d[f"c{a}_err"] < 1e-5
        # ... and the truth within 3 sigma
        assert abs(d[f"m{a}"] - M_TRUE) < 3 * d[f"m{a}_err"], d
        assert abs(d[f"c{a}"] - C_TRUE) < 3 * d[f"c{a}_err"], d
    assert d["n_galaxies"] == int((exact_ds["R2"].isel(shear=0, rotation=0) > 1 / 3).sum())
    # same seed, same numbers; different seed, different bootstrap
    again = cal.fit_shear_bias(exact_ds, n_bootstrap=400, seed=0)
    assert float(again["m1_err"]) == float(res["m1_err"])
    assert float(cal.fit_shear_bias(exact_ds, n_bootstrap=400, seed=1)["m1_err"]) != float(res["m1_err"])


def _direct_fit(ds, weights, quadratic, erms_shear="removed"):
    """The paper's estimator written out from the formulas (E:erms-nonoise, S_sh = 1 - e_rms^2,
    E:shearest, least squares), for noiseless data with sigma_e = 0 (pair weights ~ w_COSMOS).
    e_rms is measured on the images sheared back by -g (the moment matrix sheared back) unless
    ``erms_shear="kept"``."""
    e = ds["e1_corr"].values + 1j * ds["e2_corr"].values               # (G, S, R)
    keep = (ds["R2"].isel(shear=0, rotation=0).values > 1 / 3)        # the default noiseless cut
    e, w = e[keep], weights[keep]
    g = ds["g1"].values + 1j * ds["g2"].values
    r = e if erms_shear == "kept" else _moment_distortion(e, -g[None, :, None])
    e_rms2 = 0.5 * np.sum(w[:, None, None] * np.abs(r) ** 2) / (w.sum() * e.shape[1] * e.shape[2])
    s_sh = 1 - e_rms2
    g_hat = np.einsum("g,gsr->s", w, e) / (2 * e.shape[2] * s_sh * w.sum())
    out = {"e_rms": np.sqrt(e_rms2), "responsivity": s_sh, "gamma_hat": np.stack([g_hat.real, g_hat.imag], -1)}
    for a, (gt, gh) in enumerate(((g.real, g_hat.real), (g.imag, g_hat.imag)), start=1):
        coef = np.polyfit(gt, gh - gt, 2 if quadratic else 1)
        out[f"m{a}"], out[f"c{a}"] = coef[-2], coef[-1]
        if quadratic:
            out[f"q{a}"] = coef[0]
    return out


@pytest.mark.parametrize("erms_shear", ["removed", "kept"])
@pytest.mark.parametrize("quadratic", [False, True])
@pytest.mark.parametrize("weighted", [True, False])
def test_fit_outputs_equal_the_formulas(quadratic, weighted, erms_shear):
    """m, c (and q), e_rms, responsivity and gamma_hat of fit_shear_bias, weighted or not, e_rms with
    the applied shear removed or kept, against the estimator written out directly; a quadratic shear
    response is recovered by quadratic=True."""
    ds = synthetic_measurements(400, m=(0.03, -0.02), c=(2e-4, -1e-4), seed=5)
    rng = np.random.default_rng(6)
    w_cosmos = rng.uniform(0.2, 3.0, ds.sizes["galaxy"])
    ds["weight"] = ("galaxy", w_cosmos)
    if quadratic:   # a q g^2 term in the response: shift every image's shape by q g_a^2 per component
        q = (4.0, -3.0)
        g = ds["g1"].values, ds["g2"].values
        for a in (0, 1):
            ds[f"e{a + 1}_corr"] = ds[f"e{a + 1}_corr"] + xr.DataArray(2 * 0.9 * q[a] * g[a] ** 2, dims="shear")
    res = cal.fit_shear_bias(ds, n_bootstrap=4, quadratic=quadratic, weighted=weighted, erms_shear=erms_shear)
    direct = _direct_fit(ds, w_cosmos if weighted else np.ones_like(w_cosmos), quadratic, erms_shear)
    np.testing.assert_allclose(res["gamma_hat"].values, direct["gamma_hat"], rtol=1e-10, atol=1e-14)
    for key in ("e_rms", "responsivity", "m1", "m2", "c1", "c2") + (("q1", "q2") if quadratic else ()):
        np.testing.assert_allclose(float(res[key]), direct[key], rtol=1e-9, atol=1e-12, err_msg=key)
    if quadratic:
        assert abs(float(res["q1"]) - 4.0 * 0.9 / direct["responsivity"]) < 0.5
        assert abs(float(res["q2"]) + 3.0 * 0.9 / direct["responsivity"]) < 0.5
    # the weights matter on this sample: the other choice gives another gamma_hat
    other = _direct_fit(ds, np.ones_like(w_cosmos) if weighted else w_cosmos, quadratic, erms_shear)
    assert np.abs(other["gamma_hat"] - direct["gamma_hat"]).max() > 1e-6
    # so does the applied shear in e_rms (~2e-3 more e_rms^2 when kept)
    flip = _direct_fit(ds, w_cosmos if weighted else np.ones_like(w_cosmos), quadratic,
                       "kept" if erms_shear == "removed" else "removed")
    shift = (flip["e_rms"] ** 2 - direct["e_rms"] ** 2) * (1 if erms_shear == "removed" else -1)
    assert shift > 1e-3, shift


@pytest.mark.parametrize("erms_shear", ["removed", "kept"])
def test_estimator_bias_without_shape_noise_is_the_predicted_second_order_term(erms_shear):
    # Every galaxy in 4 orientations (x 2 rotations): <e1^2> = <e2^2> exactly, so only the
    # estimator's own second-order error is left.  Expanding E:shearest with the exact
    # response for |e_int| = E: the pair sum gives g (1 + a_num |g|^2) with
    # a_num = -1 + 4 <E^2 (1/2 - 3 E^2/8)> / s, s = 1 - <E^2>/2, and e_rms^2 measured on the
    # sheared images is larger by 2 <|g|^2> <1 - 5 E^2/2 + 3 E^4/2>, which lowers S_sh
    # (erms_shear="kept"); with the shear removed (the default) e_rms^2 is the intrinsic one.
    parts = [synthetic_measurements(500, m=(M_TRUE, M_TRUE), c=(C_TRUE, C_TRUE), seed=4,
                                        rotations=(th, th + 90.0)).assign_coords(rotation=[0.0, 90.0])
             for th in (0.0, 45.0)]
    ring = xr.concat(parts, "galaxy").assign_coords(galaxy=np.arange(1000))
    res = cal.fit_shear_bias(ring, n_bootstrap=50, erms_shear=erms_shear)
    sel = ring["R2"].isel(shear=0, rotation=0).values > 1 / 3
    e2 = (ring["e_int1"] ** 2 + ring["e_int2"] ** 2).values[sel]
    s = 1 - e2.mean() / 2
    g = np.asarray(default_shears()) * (1 + M_TRUE)
    g_sq = (g ** 2).sum(1)
    a_num = -1 + 4 * np.mean(e2 * (0.5 - 3 * e2 / 8)) / s
    shift = 2 * g_sq.mean() * np.mean(1 - 2.5 * e2 + 1.5 * e2 ** 2) / s if erms_shear == "kept" else 0.0
    if erms_shear == "removed":   # the intrinsic rms, but for the estimate's own (m g + c) left in it
        assert float(res["e_rms"]) ** 2 == pytest.approx(e2.mean() / 2, rel=3e-5)
    else:                         # larger by the predicted amount
        assert float(res["e_rms"]) ** 2 - e2.mean() / 2 == pytest.approx(shift * s, rel=0.05)
    for a, comp in (("1", 0), ("2", 1)):
        cubic = a_num * np.sum(g[:, comp] ** 2 * g_sq) / np.sum(g[:, comp] ** 2)
        predicted = M_TRUE + (1 + M_TRUE) * (cubic + shift)
        assert abs(predicted - M_TRUE) > 3e-4  # the effect is there ...
        assert abs(float(res[f"m{a}"]) - predicted) < 0.15 * abs(predicted - M_TRUE)  # ... as predicted
        assert abs(float(res[f"c{a}"]) - C_TRUE) < 1e-5
    # with a single orientation the finite-sample <e1^2> != <e2^2> dominates instead
    single = cal.fit_shear_bias(parts[0], n_bootstrap=50)
    assert abs(float(single["m1"]) - float(single["m2"])) > 10 * abs(float(res["m1"]) - float(res["m2"]))


def test_bootstrap_errors_match_scatter_between_samples():
    ms, errs = [], []
    for seed in range(16):
        ds = synthetic_measurements(400, m=(M_TRUE, M_TRUE), c=(C_TRUE, C_TRUE), seed=100 + seed)
        r = cal.fit_shear_bias(ds, n_bootstrap=200, seed=seed)
        ms += [float(r["m1"]), float(r["m2"])]
        errs += [float(r["m1_err"]), float(r["m2_err"])]
    ratio = np.std(ms, ddof=1) / np.mean(errs)
    # 32 values: the sample std is good to ~13 %; allow 3 sigma either way
    assert 0.6 < ratio < 1.4, ratio
    assert abs(np.mean(ms) - M_TRUE) < 3 * np.std(ms) / np.sqrt(len(ms))


def test_errors_shrink_as_one_over_sqrt_n():
    small = cal.fit_shear_bias(synthetic_measurements(750, m=(M_TRUE,) * 2, seed=7), n_bootstrap=300)
    big = cal.fit_shear_bias(synthetic_measurements(3000, m=(M_TRUE,) * 2, seed=8), n_bootstrap=300)
    ratio = (float(big["m1_err"]) + float(big["m2_err"])) / (float(small["m1_err"]) + float(small["m2_err"]))
    assert abs(ratio - 0.5) < 0.1, ratio


def test_noisy_fit_recovers_m_and_c(noisy_ds):
    res = cal.fit_shear_bias(noisy_ds, noisy=True, n_bootstrap=300)
    quiet = cal.fit_shear_bias(noisy_ds, noisy=False, n_bootstrap=300)
    assert res.attrs["noisy"] == 1 and json.loads(res.attrs["cuts"])["sigma_gamma_max"] == 0.21
    for a in ("1", "2"):
        err = float(res[f"m{a}_err"])
        assert float(quiet[f"m{a}_err"]) < err < 0.02
        assert abs(float(res[f"m{a}"]) - M_TRUE) < 3 * err
        assert abs(float(res[f"c{a}"]) - C_TRUE) < 3 * float(res[f"c{a}_err"])
    # the sigma_gamma cut acts on the noisy sigma_e
    strict = cal.selection_mask(noisy_ds, cal.Cuts.noisy(sigma_gamma_max=0.1), noisy=True)
    sig = noisy_ds["sigma_e_noisy"].isel(shear=0, rotation=0, realization=0).values
    r2 = noisy_ds["R2"].isel(shear=0, rotation=0).values
    assert (strict.isel(shear=0, realization=0).values == ((sig / 2 < 0.1) & (r2 > 1 / 3))).all()


# --- the paper's estimator (tests/paper_calibration.py, written from section 9) ------------------

@pytest.mark.parametrize("kind", ["distortion", "shear"])
@pytest.mark.parametrize("noisy", [False, True])
@pytest.mark.parametrize("erms_shear", ["removed", "kept"])
def test_fit_equals_the_paper_formulas_for_distortions_and_shears(kind, noisy, erms_shear):
    """fit_shear_bias against the formulas of section 9 written out above, for a distortion and a shear
    estimator, noiseless (weights w_COSMOS / e_rms^2) and noisy (w_COSMOS / (sigma_e^2 + e_rms^2), 2 sigma_e^2
    subtracted, sigma_gamma cut in the estimate's units): m, c, e_rms, responsivity and counts to 1e-9."""
    ds = synthetic_measurements(500, m=(0.01, -0.02), c=(2e-4, -1e-4), n_realizations=2, seed=41, kind=kind)
    ds["weight"] = ("galaxy", np.random.default_rng(2).uniform(0.3, 3.0, ds.sizes["galaxy"]))
    res = cal.shear_bias_dict(cal.fit_shear_bias(ds, noisy=noisy, n_bootstrap=4, erms_shear=erms_shear))
    ref = _paper_fit(ds, noisy, kind, erms_shear=erms_shear)
    assert res["estimate_kind"] == kind and res["n_galaxies"] == ref["n_galaxies"]
    for key in ("m1", "m2", "c1", "c2", "responsivity"):
        assert res[key] == pytest.approx(ref[key], rel=1e-9, abs=1e-13), key
    assert res["e_rms"] ** 2 == pytest.approx(ref["e_rms2"], rel=1e-9)
    # the sigma_gamma cut acts in the estimate's units: sigma_e in [0.05, 0.3] all pass as distortions
    # (sigma_gamma = sigma_e/2 < 0.21) but not as shears (sigma_g = sigma_e < 0.21)
    if noisy:
        everyone = _paper_fit(ds, False, kind)["n_galaxies"]
        assert (ref["n_galaxies"] == everyone) == (kind == "distortion")
    # the estimator recovers the truth (m within 3 sigma; a shear estimate needs no responsivity)
    for a, m in (("1", 0.01), ("2", -0.02)):
        assert abs(res[f"m{a}"] - m) < 3 * res[f"m{a}_err"] + (3e-3 if erms_shear == "kept" else 0), res


def test_noiseless_fit_weights_paper_and_noisy():
    """--weights paper: w_COSMOS / e_rms^2 whatever sigma_e the noiseless images were measured with; --weights
    noisy: the noisy fit's weights, the same as the noisy fit (its e_rms and sigma_e), averaged over realisations."""
    ds = synthetic_measurements(400, m=(0.01, 0.01), n_realizations=2, seed=43)
    ds["weight"] = ("galaxy", np.random.default_rng(3).uniform(0.3, 3.0, ds.sizes["galaxy"]))
    ds["sigma_e"] = ds["sigma_e_noisy"].isel(realization=0)   # as a run stores them: measured with the sky noise
    paper = cal.fit_shear_bias(ds, n_bootstrap=4)
    ref = _paper_fit(ds, False, "distortion")
    assert float(paper["m1"]) == pytest.approx(ref["m1"], rel=1e-9) and paper.attrs["weights"] == "paper"
    noisy_w = cal.fit_shear_bias(ds, n_bootstrap=4, weights="noisy")
    assert noisy_w.attrs["weights"] == "noisy"
    noisy_fit = cal.fit_shear_bias(ds, noisy=True, n_bootstrap=4)
    assert float(noisy_w["weights_e_rms"]) == pytest.approx(float(noisy_fit["e_rms"]), rel=1e-12)
    # written out: pair weights w_COSMOS / (mean_r sigma_e_noisy^2 + e_rms_noisy^2), averaged over realisations
    sig = ds["sigma_e_noisy"].transpose("galaxy", "shear", "rotation", "realization").values
    w = (ds["weight"].values[:, None, None] / ((sig ** 2).mean(axis=2) + float(noisy_fit["e_rms"]) ** 2)).mean(axis=2)
    sel = ds["R2"].isel(shear=0, rotation=0).values > 1 / 3
    e = (ds["e1_corr"] + 1j * ds["e2_corr"]).transpose("galaxy", "shear", "rotation").values[sel]
    w = w[sel]
    g = ds["g1"].values + 1j * ds["g2"].values
    r = _moment_distortion(e, -g[None, :, None])
    rms2 = 0.5 * np.sum(w[:, :, None] * np.abs(r) ** 2) / (2 * w.sum())
    g_hat = np.einsum("gs,gsr->s", w, e) / (4 * (1 - rms2) * w.sum(axis=0))
    m1 = np.polyfit(g.real, g_hat.real - g.real, 1)[0]
    assert float(noisy_w["e_rms"]) ** 2 == pytest.approx(rms2, rel=1e-10)
    assert float(noisy_w["m1"]) == pytest.approx(m1, rel=1e-9)
    assert abs(float(noisy_w["m1"]) - float(paper["m1"])) > 1e-6    # the choice matters here


def test_erms_of_a_sheared_noisy_population_is_its_intrinsic_rms():
    """A population of known intrinsic rms, sheared by the run's 14 default shears and noised: the noisy e_rms
    (E:erms-noisy, the applied shear removed) is the intrinsic sample rms within its error; kept, the shear adds
    ~2 <|g|^2> S_sh^2 to e_rms^2.  On the noiseless shapes that bias shows in m (it is there, and it is gone)."""
    shears = np.asarray(default_shears())
    ds = synthetic_measurements(3000, shears=shears, m=(0.0, 0.0), n_realizations=2, seed=45)
    sel = ds["R2"].isel(shear=0, rotation=0).values > 1 / 3
    truth2 = 0.5 * np.mean((ds["e_int1"] ** 2 + ds["e_int2"] ** 2).values[sel])
    noisy = cal.fit_shear_bias(ds, noisy=True, n_bootstrap=50)
    noisy_kept = cal.fit_shear_bias(ds, noisy=True, n_bootstrap=50, erms_shear="kept")
    # error of the noise-subtracted e_rms^2: per image (e+n)^2 - 2 s^2 has variance ~ 4|e|^2 s^2 + 4 s^4, over
    # 14 x 2 x 2 images per galaxy; the sample's own e_rms is the truth, so only the noise counts
    s2 = (ds["sigma_e_noisy"].isel(shear=0, rotation=0, realization=0).values[sel]) ** 2
    sd = 0.5 * np.sqrt(np.sum(4 * 2 * truth2 * s2 + 4 * s2 ** 2) / 56) / sel.sum()
    assert abs(float(noisy["e_rms"]) ** 2 - truth2) < 4 * sd, (float(noisy["e_rms"]) ** 2, truth2, sd)
    # kept: larger by 2 <|g|^2> <1 - 5 E^2/2 + 3 E^4/2> (E = |e_int|; the expansion of
    # test_estimator_bias_without_shape_noise_is_the_predicted_second_order_term)
    g2 = np.mean((shears ** 2).sum(1))
    e2 = (ds["e_int1"] ** 2 + ds["e_int2"] ** 2).values[sel]
    excess = float(noisy_kept["e_rms"]) ** 2 - float(noisy["e_rms"]) ** 2
    assert excess == pytest.approx(2 * g2 * np.mean(1 - 2.5 * e2 + 1.5 * e2 ** 2), rel=0.1)
    assert excess > 5 * sd   # resolved by these 3000 noisy galaxies
    # noiseless m: kept, the shear's part of e_rms lowers S_sh and raises m by ~excess / S_sh, more than the
    # statistical error of these 3000 galaxies; removed, m is the truth (0) within it
    clean = cal.fit_shear_bias(ds, n_bootstrap=100)
    clean_kept = cal.fit_shear_bias(ds, n_bootstrap=100, erms_shear="kept")
    for a in ("1", "2"):
        assert abs(float(clean[f"m{a}"])) < 2 * float(clean[f"m{a}_err"])
        shift = float(clean_kept[f"m{a}"]) - float(clean[f"m{a}"])
        assert shift == pytest.approx(excess / (1 - truth2), rel=0.15)
        assert shift > float(clean[f"m{a}_err"])


def test_small_samples_give_finite_errors_without_warnings():
    """Four galaxies with per-galaxy PSFs: resamples that draw one galaxy only cannot constrain alpha; they are
    dropped and counted instead of making every error NaN (as before), and no numpy warning escapes."""
    import warnings

    ds = synthetic_measurements(4, alpha=(0.05, 0.05), psf_e=0.03, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = cal.fit_shear_bias(ds, n_bootstrap=500, cuts=cal.Cuts.noiseless(r2_min=0))
    d = cal.shear_bias_dict(res)
    assert all(np.isfinite(d[k]) for k in ("m1_err", "m2_err", "c1_err", "c2_err", "alpha1_err", "alpha2_err"))
    assert 0 < d["n_bootstrap_dropped"] < 50 and d["n_bootstrap_used"] + d["n_bootstrap_dropped"] == 500
    # which resamples: those that draw one galaxy only (no PSF variation left within the shear sets: alpha
    # would be a ratio of rounding errors); two distinct galaxies constrain it
    inp = weighting.fit_inputs(ds, noisy=False, cuts=cal.Cuts.noiseless(r2_min=0), kind="distortion")
    psf = np.stack([ds["psf_e1"].values, ds["psf_e2"].values], -1)
    model = estimator.FitModel("distortion", inp.g, 2, varies=np.array([True, True]), x0=psf.mean(0))
    counts = np.array([[4, 0, 0, 0], [0, 0, 4, 0], [2, 2, 0, 0], [1, 1, 1, 1], [3, 0, 0, 1]], float)
    valid = estimator.evaluate_sums(estimator.galaxy_sums(inp, x=psf - psf.mean(0)), counts, model)["valid"]
    assert valid.tolist() == [False, False, True, True, True]
    # alpha without PSF variation: null with the reason, in strict JSON
    flat = cal.shear_bias_dict(cal.fit_shear_bias(ds.drop_vars(["psf_e1", "psf_e2"]), n_bootstrap=20,
                                                  cuts=cal.Cuts.noiseless(r2_min=0)))
    parsed = json.loads(cal.result_json(flat), parse_constant=lambda c: pytest.fail(f"bare {c} in the JSON"))
    assert parsed["alpha1"] is None and parsed["alpha2_err"] is None and "one target PSF" in parsed["alpha_reason"]
