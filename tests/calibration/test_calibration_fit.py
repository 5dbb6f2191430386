"""Tests of shera_dask.calibration: exact shear algebra, estimator, fits, cuts, e_rms, trends, `fit` CLI."""

import json

import numpy as np
import pytest
import xarray as xr

from shera_dask import calibration as cal
from shera_dask import store
from shera_dask.cli import main
from shera_dask.config import default_shears
from shera_dask.errors import DataError, InputError
from shera_dask.testing import synthetic_measurements

from extras import require
from paper_calibration import moment_distortion as _moment_distortion
from paper_calibration import paper_fit as _paper_fit

M_TRUE, C_TRUE = -0.02, 3e-4


def _random_shapes(rng, n, emax=0.95):
    return np.sqrt(rng.uniform(0, emax ** 2, n)) * np.exp(1j * rng.uniform(0, 2 * np.pi, n))


@pytest.fixture(scope="module")
def exact_ds():
    return synthetic_measurements(3000, m=(M_TRUE, M_TRUE), c=(C_TRUE, C_TRUE), seed=11)


# --- exact shear algebra -----------------------------------------------------------------

def test_sheared_distortion_equals_moment_matrix_shear():
    rng = np.random.default_rng(1)
    e = _random_shapes(rng, 2000)
    g = _random_shapes(rng, 2000, emax=0.4)
    got = cal.sheared_distortion(e, g)
    assert np.abs(got - _moment_distortion(e, g)).max() < 1e-13
    # positive g1 stretches along x: a round galaxy gets e1 = 2g/(1+g^2) > 0
    assert cal.sheared_distortion(0, 0.05) == pytest.approx(2 * 0.05 / (1 + 0.05 ** 2), abs=1e-15)
    # zero shear is the identity; the inverse shear undoes a shear
    assert np.abs(cal.sheared_distortion(e, 0) - e).max() == 0
    assert np.abs(cal.sheared_distortion(got, -g) - e).max() < 1e-13
    # a 90-degree rotation flips the distortion
    assert np.abs(cal.rotated_distortion(e, 90) + e).max() < 1e-15


def test_pair_solver_recovers_exact_shears():
    rng = np.random.default_rng(2)
    n = 4000
    e_int = _random_shapes(rng, n, emax=0.9)
    g = _random_shapes(rng, n, emax=0.3)
    for rot in ((0.0, 90.0), (0.0, 45.0), (10.0, 70.0)):
        phases = np.exp(2j * np.deg2rad(rot))
        obs = _moment_distortion(e_int[:, None] * phases, g[:, None])
        g_hat, e_hat, ok = cal.solve_pair_shears(obs, rot)
        assert ok.all()
        assert np.abs(g_hat - g).max() < 1e-8, rot
        assert np.abs(e_hat - e_int).max() < 1e-8, rot


def test_pair_solver_flags_bad_input():
    obs = np.array([[0.1 + 0.1j, -0.05 - 0.1j], [np.nan, 0.2], [0.1, 0.3]])
    g, e, ok = cal.solve_pair_shears(obs, (0, 90))
    assert ok[0] and not ok[1] and np.isnan(g[1]) and np.isnan(e[1])
    with pytest.raises(InputError):
        cal.solve_pair_shears(obs, (0, 180))
    with pytest.raises(InputError):
        cal.solve_pair_shears(obs[:, :1], (0,))


def test_linear_and_quadratic_fit_are_exact():
    g = np.asarray(default_shears())[:, 0]
    m, c, q = -0.03, 2e-4, 0.7
    assert cal.linear_fit(g, g + m * g + c) == pytest.approx([m, c], abs=1e-14)
    assert cal.linear_fit(g, g + m * g + c + q * g ** 2, quadratic=True) == pytest.approx([m, c, q], abs=1e-11)
    with pytest.raises(InputError):
        cal.linear_fit(np.full(5, 0.01), np.zeros(5))


# --- ensemble estimator and fits ---------------------------------------------------------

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


# --- PSF leakage -------------------------------------------------------------------------

ALPHA_TRUE = (0.08, -0.05)
#: per-galaxy target-PSF distortions: a few per cent around a non-zero mean, so that the
#: leakage's mean (alpha <e_PSF> ~ 1e-3) is many c errors away from c
PSF_E = dict(psf_e=0.03, psf_e_mean=(0.02, -0.01))


def _leaky(n, alpha, seed, **kw):
    return synthetic_measurements(n, m=(M_TRUE, M_TRUE), c=(C_TRUE, C_TRUE), alpha=alpha, seed=seed,
                                      **PSF_E, **kw)


def test_leakage_fit_recovers_alpha_m_and_c_within_bootstrap_errors():
    ds = _leaky(3000, ALPHA_TRUE, 11)
    d = cal.shear_bias_dict(cal.fit_shear_bias(ds, n_bootstrap=400, seed=0))
    for a, alpha in (("1", ALPHA_TRUE[0]), ("2", ALPHA_TRUE[1])):
        assert d[f"alpha{a}_err"] < 1e-3 and d[f"m{a}_err"] < 4e-3 and d[f"c{a}_err"] < 2e-5
        assert abs(d[f"alpha{a}"] - alpha) < 3 * d[f"alpha{a}_err"], d
        assert abs(d[f"m{a}"] - M_TRUE) < 3 * d[f"m{a}_err"], d
        # c is the additive bias at zero PSF ellipticity
        assert abs(d[f"c{a}"] - C_TRUE) < 3 * d[f"c{a}_err"], d
    # without the PSF distortions the leakage's mean shows up in c
    plain = cal.shear_bias_dict(cal.fit_shear_bias(ds.drop_vars(["psf_e1", "psf_e2"]), n_bootstrap=100))
    assert np.isnan([plain[k] for k in cal.LEAKAGE_KEYS]).all()
    sel = ds["R2"].isel(shear=0, rotation=0).values > 1 / 3
    for a, k in ((0, "1"), (1, "2")):
        shift = ALPHA_TRUE[a] * ds[f"psf_e{k}"].values[sel].mean()   # equal weights here
        assert abs(plain[f"c{k}"] - C_TRUE - shift) < 3 * plain[f"c{k}_err"], plain
        assert abs(plain[f"c{k}"] - C_TRUE) > 20 * d[f"c{k}_err"]
    # negative control: varying PSFs without leakage give alpha consistent with 0
    null = cal.shear_bias_dict(cal.fit_shear_bias(_leaky(3000, (0.0, 0.0), 12), n_bootstrap=400))
    for a in ("1", "2"):
        assert abs(null[f"alpha{a}"]) < 3 * null[f"alpha{a}_err"], null
        assert abs(d[f"alpha{a}"]) > 50 * d[f"alpha{a}_err"]


def test_leakage_fit_on_noisy_shapes():
    ds = _leaky(3000, ALPHA_TRUE, 21, n_realizations=2)
    d = cal.shear_bias_dict(cal.fit_shear_bias(ds, noisy=True, n_bootstrap=300))
    for a, alpha in (("1", ALPHA_TRUE[0]), ("2", ALPHA_TRUE[1])):
        assert d[f"alpha{a}_err"] < 0.02
        assert abs(d[f"alpha{a}"] - alpha) < 3 * d[f"alpha{a}_err"], d
        assert abs(d[f"m{a}"] - M_TRUE) < 3 * d[f"m{a}_err"], d
        assert abs(d[f"c{a}"] - C_TRUE) < 3 * d[f"c{a}_err"], d


def test_leakage_bootstrap_errors_match_scatter_between_samples():
    alphas, errs = [], []
    for seed in range(12):
        r = cal.fit_shear_bias(_leaky(400, ALPHA_TRUE, 200 + seed, n_realizations=1), noisy=True,
                               n_bootstrap=200, seed=seed)
        alphas += [float(r["alpha1"]) - ALPHA_TRUE[0], float(r["alpha2"]) - ALPHA_TRUE[1]]
        errs += [float(r["alpha1_err"]), float(r["alpha2_err"])]
    ratio = np.std(alphas, ddof=1) / np.mean(errs)
    assert 0.6 < ratio < 1.4, ratio   # 24 values: the sample std is good to ~15%
    assert abs(np.mean(alphas)) < 3 * np.std(alphas) / np.sqrt(len(alphas))


def test_constant_psf_ellipticity_leaves_m_and_c_unchanged(exact_ds):
    plain = cal.fit_shear_bias(exact_ds, n_bootstrap=100)
    G = exact_ds.sizes["galaxy"]
    const = exact_ds.assign(psf_e1=("galaxy", np.full(G, 0.03)), psf_e2=("galaxy", np.full(G, -0.01)))
    res = cal.fit_shear_bias(const, n_bootstrap=100)
    for k in ("m1", "m2", "c1", "c2", "m1_err", "c2_err", "n_galaxies"):
        assert float(res[k]) == float(plain[k]), k
    assert np.isnan([float(res[k]) for k in cal.LEAKAGE_KEYS]).all()
    # a global PSF's moments stored as scalars are no per-galaxy PSFs either
    assert np.isnan(float(cal.fit_shear_bias(exact_ds.assign(psf_e1=0.03, psf_e2=0.01), n_bootstrap=10)["alpha1"]))
    # one varying component: its alpha is fitted (truth 0 here), the other is NaN
    rng = np.random.default_rng(0)
    one = exact_ds.assign(psf_e1=("galaxy", rng.normal(0, 0.03, G)), psf_e2=("galaxy", np.full(G, 0.02)))
    d = cal.shear_bias_dict(cal.fit_shear_bias(one, n_bootstrap=100))
    assert np.isfinite(d["alpha1"]) and abs(d["alpha1"]) < 3 * d["alpha1_err"]
    assert np.isnan(d["alpha2"]) and np.isnan(d["alpha2_err"])
    # galaxies without a PSF distortion leave the leakage fit
    holes = one.assign(psf_e1=one["psf_e1"].where(np.arange(G) % 10 != 0))
    assert int(cal.fit_shear_bias(holes, n_bootstrap=10)["n_galaxies"]) < d["n_galaxies"]


def test_additive_bias_vs_psf_follows_the_leakage_fit():
    ds = _leaky(3000, ALPHA_TRUE, 11)
    res = cal.fit_shear_bias(ds, n_bootstrap=200)
    trend = cal.additive_bias_vs_psf(ds, res)
    assert set(trend) == {"psf_e1", "psf_e2", "galaxies"}
    for k in ("1", "2"):
        t = trend[f"psf_e{k}"]
        full = t["count"].values > 30
        x = t[f"psf_e{k}_bin"].values[full]
        line = float(res[f"c{k}"]) + float(res[f"alpha{k}"]) * x
        # bins (width ~0.015) against the line at their centres: mean e_PSF in the bin differs
        # from the centre by << the width, so allow the slope times a tenth of the width
        width = np.diff(t[f"psf_e{k}_edges"].values)[0]
        tol = 4 * t["mean_err"].values[full] + abs(float(res[f"alpha{k}"])) * 0.1 * width
        assert (np.abs(t["mean"].values[full] - line) < tol).all()
        assert int(t["count"].sum()) >= 0.97 * int(res["n_galaxies"])
    with pytest.raises(DataError, match="do not vary"):
        cal.additive_bias_vs_psf(ds.drop_vars(["psf_e1", "psf_e2"]), res)


# --- selection -------------------------------------------------------------------------

def _corrupt(ds, rng, frac=0.05):
    """Give a random subset of galaxies a reason to be cut, each with garbage shapes."""
    ds = ds.copy(deep=True)
    G = ds.sizes["galaxy"]
    reasons = ["R2_rot", "flag", "edge", "galaxy_flag", "e_tot", "mag", "nan"]
    picks = rng.choice(G, size=(len(reasons), int(frac * G)), replace=False)
    for reason, idx in zip(reasons, picks):
        ds["e1_corr"][idx] = 0.5  # large coherent garbage: would ruin the fit if kept
        if reason == "R2_rot":
            ds["R2"][idx, :, 1] = 0.3
        elif reason == "flag":
            ds["flag"][idx, 3, 0] = 4
        elif reason == "edge":
            ds["edge_ratio"][idx, 5, 1] = 0.02
        elif reason == "galaxy_flag":
            ds["galaxy_flag"][idx] = 1
        elif reason == "e_tot":
            ds["e1_corr"][idx, 2, 0] = 2.5
        elif reason == "mag":
            ds["mag"][idx] = 23.0
        elif reason == "nan":
            ds["e2_corr"][idx, 7, 1] = np.nan
    return ds, np.unique(picks)


def test_cuts_remove_each_failure_and_restore_the_fit(exact_ds):
    rng = np.random.default_rng(5)
    bad, picked = _corrupt(exact_ds, rng)
    cuts = cal.Cuts.noiseless(mag_max=22.5)
    mask = cal.selection_mask(bad, cuts)
    assert mask.dims == ("galaxy", "shear")
    expected = np.asarray(exact_ds["R2"].isel(shear=0, rotation=0) > 1 / 3)
    expected[picked] = False
    assert (mask.all("shear").values == expected).all()
    res = cal.fit_shear_bias(bad, cuts=cuts, n_bootstrap=200)
    assert abs(float(res["m1"]) - M_TRUE) < 3 * float(res["m1_err"])
    assert abs(float(res["c1"]) - C_TRUE) < 3 * float(res["c1_err"])
    # the garbage galaxies matter: with only the R2 cut the e_tot outliers and flags leak in
    loose = cal.Cuts(sigma_gamma_max=None, e_tot_max=None, edge_ratio_max=None, measurement_flags=False,
                     galaxy_flags=False)
    leaky = cal.fit_shear_bias(bad.fillna(0.0), cuts=loose, n_bootstrap=50)
    assert abs(float(leaky["c1"]) - C_TRUE) > 100 * float(res["c1_err"])
    # per-shear selection keeps a galaxy in the shear sets where it passes
    per_shear = cal.selection_mask(bad, cal.Cuts.noiseless(mag_max=22.5, all_shears=False))
    assert int(per_shear.sum()) > int(mask.sum())


def test_cuts_validation_and_missing_data(exact_ds):
    with pytest.raises(InputError, match="unknown selection cut"):
        cal.Cuts.from_dict({"r2min": 0.3})
    assert cal.Cuts.from_dict(cal.Cuts.noisy().to_dict()) == cal.Cuts.noisy()
    with pytest.raises(DataError, match="lacks"):
        cal.fit_shear_bias(exact_ds.drop_vars("e1_corr"))
    with pytest.raises(DataError, match="realization"):
        cal.fit_shear_bias(exact_ds, noisy=True)
    with pytest.raises(DataError, match="two rotations"):
        cal.fit_shear_bias(exact_ds.isel(rotation=[0]))
    with pytest.raises(DataError, match="pass the selection"):
        cal.fit_shear_bias(exact_ds, cuts=cal.Cuts.noiseless(r2_min=0.99))
    with pytest.raises(InputError):
        cal.fit_shear_bias(exact_ds, n_bootstrap=1)


def test_images_are_never_read(exact_ds):
    import dask.array as da

    def boom(block):
        raise AssertionError("the calibration read image pixels")

    lazy = da.zeros((exact_ds.sizes["galaxy"], 14, 2, 8, 8), chunks=(500, 14, 2, 8, 8)).map_blocks(boom, dtype=float)
    ds = exact_ds.chunk({"galaxy": 500}).assign(noiseless=(("galaxy", "shear", "rotation", "y", "x"), lazy))
    res = cal.fit_shear_bias(ds, n_bootstrap=20)
    assert np.isfinite(float(res["m1"]))


# --- noisy shapes --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def noisy_ds():
    return synthetic_measurements(3000, m=(M_TRUE, M_TRUE), c=(C_TRUE, C_TRUE), n_realizations=2, seed=21)


def test_noise_subtracted_erms_is_unbiased(noisy_ds):
    e1, e2, sig, w_cosmos, mask, _ = cal._calibration_arrays(noisy_ds, True, cal.Cuts.noisy())
    t1 = np.broadcast_to(noisy_ds["e1_corr"].values[..., None], e1.shape)
    t2 = np.broadcast_to(noisy_ds["e2_corr"].values[..., None], e2.shape)
    w = cal.pair_weights(w_cosmos, sig, 0.3)
    truth = cal.rms_distortion(t1, t2, w, mask) ** 2
    sub = cal.rms_distortion(e1, e2, w, mask, sig) ** 2
    raw = cal.rms_distortion(e1, e2, w, mask) ** 2
    # per image: (e+n)^2 - 2 s^2 - e^2 = 2 e.n + |n|^2 - 2 s^2, variance 4|e|^2 s^2 + 4 s^4
    wi = np.where(mask, w, 0)[:, :, None, :] * np.ones(e1.shape)
    var = 4 * (t1 ** 2 + t2 ** 2) * sig ** 2 + 4 * sig ** 4
    sd = 0.5 * np.sqrt(np.sum(wi ** 2 * var)) / wi.sum()
    assert abs(sub - truth) < 3 * sd, (sub, truth, sd)
    assert raw - truth > 20 * sd  # without the subtraction the noise inflates e_rms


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


# --- per-galaxy shears and trends ------------------------------------------------------

def test_per_galaxy_shears_and_trend_in_r2():
    def m_of_r2(r2):
        return -0.06 * (r2 - 0.3) * (1.0 - r2) * 4

    ds = synthetic_measurements(1500, c=(C_TRUE, -C_TRUE), m_of_r2=m_of_r2, seed=3)
    sh = cal.per_galaxy_shears(ds)
    assert bool(sh["converged"].all())
    r2 = ds["R2"].isel(shear=0, rotation=0).values
    g_true = ds["g1"].values[None, :] * (1 + m_of_r2(r2))[:, None] + C_TRUE
    assert np.abs(sh["g1_hat"].values - g_true).max() < 1e-8
    e_int = ds["e_int1"].values + 1j * ds["e_int2"].values
    assert np.abs(sh["e1_int"].values - e_int.real[:, None]).max() < 1e-8
    bias = cal.per_galaxy_bias(sh)
    assert np.abs(bias["m1"].values - m_of_r2(r2)).max() < 1e-7
    assert np.abs(bias["c2"].values + C_TRUE).max() < 1e-8

    trends = cal.shear_bias_trends(ds)
    t = trends["R2"]
    edges = t["R2_edges"].values
    sel = r2 > 1 / 3
    for b in range(len(edges) - 1):
        inb = sel & (r2 >= edges[b]) & (r2 < edges[b + 1])
        assert int(t["count"][b]) == inb.sum()
        if inb.any():
            assert float(t["mean"][b]) == pytest.approx(m_of_r2(r2[inb]).mean(), abs=1e-8)
            assert float(t["median"][b]) == pytest.approx(np.median(m_of_r2(r2[inb])), abs=1e-8)
    # |e| trend uses the solved intrinsic shapes, Sersic n the catalogue column
    assert set(trends) == {"galaxies", "R2", "e", "sersic_n"}
    assert int(trends["e"]["count"].sum()) == sel.sum()
    # no trend in |e| was put in: every bin is consistent with the overall mean
    e_tr = trends["e"]
    full = e_tr["count"] > 20
    overall = m_of_r2(r2[sel]).mean()
    assert (np.abs(e_tr["mean"][full] - overall) < 4 * e_tr["mean_err"][full]).all()


def test_erms_vs_magnitude_matches_direct_computation(noisy_ds):
    em = cal.erms_vs_magnitude(noisy_ds, edges=[18, 19, 20, 21, 22])
    mag = noisy_ds["mag"].values
    mask = cal.selection_mask(noisy_ds, cal.Cuts.noisy(), noisy=True).values  # (G, S, N)
    kept = cal.erms_vs_magnitude(noisy_ds, edges=[18, 19, 20, 21, 22], erms_shear="kept")
    for b, (lo, hi) in enumerate([(18, 19), (19, 20), (20, 21), (21, 22)]):
        gal = (mag >= lo) & (mag < hi) & mask.any(axis=(1, 2))
        e = noisy_ds["e1_corr"].values[gal] ** 2 + noisy_ds["e2_corr"].values[gal] ** 2
        # noiseless: unit catalogue weights, sigma_e = 0 -> equal weights
        assert float(kept["e_rms_noiseless"][b]) == pytest.approx(np.sqrt(0.5 * e.mean()), rel=1e-12)
        # the applied shear removed: the intrinsic shapes' rms (but for the estimate's m g + c)
        intrinsic = noisy_ds["e_int1"].values[gal] ** 2 + noisy_ds["e_int2"].values[gal] ** 2
        assert float(em["e_rms_noiseless"][b]) == pytest.approx(np.sqrt(0.5 * intrinsic.mean()), rel=3e-5)
        assert int(em["count"][b]) == gal.sum()
    diff = em["e_rms_noisy"] - em["e_rms_noiseless"]
    assert (em["e_rms_noisy_raw"] > em["e_rms_noisy"]).all()
    assert float(np.abs(diff).max()) < 0.02  # per bin ~750 galaxies x 56 noisy images


# --- command line ------------------------------------------------------------------------

def _write_store(ds, path, results_revision=None):
    from shera_dask.workflow import RESULTS_REVISION

    ds = ds.copy()
    ds.attrs[store.STORE_MARKER] = store.LAYOUT_VERSION
    # sigma_e is the estimate's own error (a store of revision < 4 would have it doubled by `fit`)
    ds.attrs["results_revision"] = RESULTS_REVISION if results_revision is None else results_revision
    ds.to_zarr(str(path), mode="w", consolidated=False)
    store.finalize(path)
    return path


def test_fit_command_json_and_stored_group(tmp_path, capsys, noisy_ds):
    path = _write_store(noisy_ds.isel(galaxy=slice(0, 600)), tmp_path / "run.zarr")
    assert main(["fit", str(path), "--json", "--bootstrap", "100"]) == 0
    out = capsys.readouterr().out
    d = json.loads(out)  # exactly one JSON object
    assert set(cal.RESULT_KEYS) <= set(d)
    assert isinstance(d["n_galaxies"], int) and d["noisy"] is False
    direct = cal.shear_bias_dict(cal.fit_shear_bias(noisy_ds.isel(galaxy=slice(0, 600)), n_bootstrap=100))
    assert d["m1"] == pytest.approx(direct["m1"], rel=1e-12)
    saved = xr.open_zarr(str(path), group="calibration/noiseless")
    assert float(saved["m1"]) == pytest.approx(d["m1"], rel=1e-12)
    # noisy table, and the measurements are still readable
    assert main(["fit", str(path), "--noisy", "--bootstrap", "50", "--mag-max", "21.5"]) == 0
    table = capsys.readouterr().out
    assert "m1" in table and "c2" in table and "noisy" in table and "mag < 21.5" in table  # the cuts in words
    assert "e1_corr" in store.open_results(path)
    assert xr.open_zarr(str(path), group="calibration/noisy").attrs["noisy"] == 1


def test_fit_command_noiseless_flag_overrides_noisy(tmp_path, capsys, noisy_ds):
    """`--noiseless` (the default) fits the noiseless measurements, `--noisy` the noisy ones (the two
    are exclusive); the two fits differ on this store."""
    ds = noisy_ds.isel(galaxy=slice(0, 400))
    path = _write_store(ds, tmp_path / "run.zarr")
    fits = {}
    for flags in (["--noiseless"], ["--noisy"], []):
        assert main(["fit", str(path), "--json", "--bootstrap", "20", "--no-save", *flags]) == 0
        fits[" ".join(flags)] = json.loads(capsys.readouterr().out)
    for flags, noisy in (("--noiseless", False), ("--noisy", True), ("", False)):
        d = fits[flags]
        assert d["noisy"] is noisy, flags
        direct = cal.shear_bias_dict(cal.fit_shear_bias(ds, noisy=noisy, n_bootstrap=20))
        for key in ("m1", "m2", "c1", "c2", "e_rms", "n_galaxies"):
            assert d[key] == pytest.approx(direct[key], rel=1e-12), (flags, key)
    assert fits["--noisy"]["m1"] != fits["--noiseless"]["m1"]


def test_fit_command_reports_psf_leakage(tmp_path, capsys):
    ds = _leaky(600, ALPHA_TRUE, 31)
    path = _write_store(ds, tmp_path / "leaky.zarr")
    assert main(["fit", str(path), "--json", "--bootstrap", "100", "--no-save"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert set(cal.LEAKAGE_KEYS) <= set(d)
    for a, alpha in (("1", ALPHA_TRUE[0]), ("2", ALPHA_TRUE[1])):
        assert abs(d[f"alpha{a}"] - alpha) < 3 * d[f"alpha{a}_err"], d
    assert main(["fit", str(path), "--bootstrap", "50", "--no-save"]) == 0
    table = capsys.readouterr().out
    assert "alpha1" in table and "alpha2" in table
    # a store without per-galaxy PSFs: the keys are there, null, and the JSON says why
    plain = _write_store(ds.drop_vars(["psf_e1", "psf_e2"]), tmp_path / "plain.zarr")
    assert main(["fit", str(plain), "--json", "--bootstrap", "50", "--no-save"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert all(d[k] is None for k in cal.LEAKAGE_KEYS) and "one target PSF" in d["alpha_reason"]
    assert main(["fit", str(plain), "--bootstrap", "50", "--no-save"]) == 0
    assert "alpha (PSF leakage): null, the galaxies share one target PSF" in capsys.readouterr().out


def test_fit_command_errors(tmp_path, capsys):
    assert main(["fit", str(tmp_path / "missing.zarr")]) == 2
    assert "error" in capsys.readouterr().err


# --- real runs of the bundled sample -----------------------------------------------------

REAL_RUN = {
    "catalog": "bundled",
    "target": {"psf": {"kind": "kolmogorov", "fwhm": 0.8, "scale": 0.2}, "zeropoint": 30.0,
               "mag_offset": -0.03, "stamp_size": 41},
    "noise": {"kind": "none"},
    "seed": 3,
    "batch_size": 16,
}
#: R2 > 0.15 keeps ~38 of the 107 bundled galaxies for the 0.8" target (R2 > 1/3 keeps ~11)
REAL_CUTS = cal.Cuts.noiseless(r2_min=0.15)


@pytest.fixture(scope="module")
def real_runs(tmp_path_factory):
    """Noiseless runs of all 107 bundled galaxies, measured by the native and by the galsim backend."""
    require("galsim")
    from shera_dask import workflow
    from shera_dask.cluster import ClusterConfig, open_client
    from shera_dask.config import RunConfig

    tmp = tmp_path_factory.mktemp("real")
    out = {}
    with open_client(ClusterConfig(workers=2, dashboard=False), quiet=True) as client:
        for method in ("native", "galsim"):
            cfg = RunConfig.from_dict(dict(REAL_RUN, measurement={"method": method}, out=str(tmp / f"{method}.zarr")))
            workflow.run(cfg, client=client, progress=False)
            out[method] = xr.open_zarr(cfg.out).load()
    return out


def test_real_run_fit_is_the_same_with_the_galsim_backend(real_runs):
    native = cal.fit_shear_bias(real_runs["native"], cuts=REAL_CUTS, n_bootstrap=300)
    ref = cal.fit_shear_bias(real_runs["galsim"], cuts=REAL_CUTS, n_bootstrap=300)
    assert int(native["n_galaxies"]) == int(ref["n_galaxies"]) >= 30
    for a in (1, 2):
        # the backends' e_corr agree to ~1e-7 here: m to far below its statistical error
        assert abs(float(native[f"m{a}"]) - float(ref[f"m{a}"])) < 1e-3 * float(ref[f"m{a}_err"])
        assert abs(float(native[f"c{a}"]) - float(ref[f"c{a}"])) < 1e-8


def test_real_run_errors_shrink_with_galaxy_number(real_runs):
    """Random halves of the real sample: the bootstrap error grows by ~sqrt(2) (median over 60 halves).

    The sample is small and heterogeneous (a few poorly resolved galaxies dominate the scatter), so
    single halves vary by a factor ~2; the median over halves is within ~12% of sqrt(2) here.
    """
    ds = real_runs["native"]
    full = cal.fit_shear_bias(ds, cuts=REAL_CUTS, n_bootstrap=300)
    rng = np.random.default_rng(1)
    G = ds.sizes["galaxy"]
    ratios, sizes = [], []
    for _ in range(60):
        half = cal.fit_shear_bias(ds.isel(galaxy=np.sort(rng.choice(G, G // 2, replace=False))), cuts=REAL_CUTS,
                                  n_bootstrap=300)
        ratios.append([float(half[f"m{a}_err"]) / float(full[f"m{a}_err"]) for a in (1, 2)])
        sizes.append(float(full["n_galaxies"]) / float(half["n_galaxies"]))
    expected = np.sqrt(np.median(sizes))
    median = np.median(ratios, axis=0)
    assert np.all(np.abs(median / expected - 1) < 0.25), (median, expected)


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


def test_noise_bias_and_its_responsivity_part():
    """dm_noise = noisy m - noiseless m of the same galaxies; m_responsivity = the part from the noisy e_rms.
    With the noise 1.3x the stated sigma_e (as HSM on real galaxies, paper Fig. 8) e_rms^2 is overestimated by
    (1.3^2 - 1) <sigma_e^2> (weighted), the shear by S_0/S_noisy, and that is all the noise bias there is
    (additive Gaussian noise rectifies nothing); with sigma_e right there is none."""
    for scale in (1.0, 1.3):
        ds = synthetic_measurements(3000, m=(0.0, 0.0), n_realizations=2, seed=47, noise_scale=scale,
                                        sigma_e=0.15)
        d = cal.shear_bias_dict(cal.fit_shear_bias(ds, noisy=True, n_bootstrap=200))
        s0, sn = d["responsivity_noiseless"], d["responsivity"]
        # the budget adds up, and its noiseless side is the noiseless fit of those galaxies and weights
        for a in ("1", "2"):
            assert d[f"dm{a}_noise"] == pytest.approx(d[f"m{a}"] - d[f"m{a}_noiseless"], abs=1e-12)
            assert d[f"m{a}_rest"] == pytest.approx(d[f"dm{a}_noise"] - d[f"m{a}_responsivity"], abs=1e-12)
            # the responsivity part, from its definition: the shear scales as 1/S_sh
            assert d[f"m{a}_responsivity"] == pytest.approx((1 + d[f"m{a}"]) * (1 - sn / s0), rel=1e-9)
            assert abs(d[f"m{a}_rest"]) < 3 * d[f"m{a}_rest_err"] + 1e-3
        predicted = (scale ** 2 - 1) * 0.15 ** 2     # excess of the noisy e_rms^2
        assert d["e_rms"] ** 2 - d["e_rms_noiseless"] ** 2 == pytest.approx(predicted, abs=2e-3)
        if scale > 1:
            assert d["m1_responsivity"] > 5 * d["m1_responsivity_err"]
            assert d["sigma_e_scatter_ratio"] == pytest.approx(1.3, rel=0.02)
        else:
            assert d["sigma_e_scatter_ratio"] == pytest.approx(1.0, rel=0.02)


def test_paired_noise_shrinks_the_error_of_the_noise_bias_and_keeps_m():
    """The same noise in every shear set cancels in the slope: dm_noise is measured far more precisely (its
    paired-bootstrap error at least 3x smaller; what is left is the responsivity's error, which paired noise
    makes larger), and m is consistent with the truth either way; the paired-bootstrap errors match the
    scatter between independent samples (16 samples per case)."""
    out = {}
    for paired in (False, True):
        ms, dms, errs = [], [], []
        for seed in range(16):
            ds = synthetic_measurements(250, m=(-0.02, -0.02), n_realizations=2, seed=60 + seed,
                                            paired_noise=paired)
            d = cal.shear_bias_dict(cal.fit_shear_bias(ds, noisy=True, n_bootstrap=150, seed=seed))
            ms.append(d["m1"])
            dms.append(d["dm1_noise"])
            errs.append(d["dm1_noise_err"])
            if paired:  # the noise cancels in the slope: only the responsivity's part is left
                assert d["dm1_noise"] == pytest.approx(d["m1_responsivity"], abs=1e-3 * abs(d["dm1_noise"]) + 1e-9)
        out[paired] = np.array(ms), np.array(dms), np.array(errs)
        scatter = np.std(dms, ddof=1)
        assert 0.6 < scatter / np.mean(errs) < 1.5, (paired, scatter, np.mean(errs))
        assert abs(np.mean(ms) + 0.02) < 3 * np.std(ms, ddof=1) / 4
    assert np.mean(out[False][2]) > 3 * np.mean(out[True][2]), (np.mean(out[False][2]), np.mean(out[True][2]))


def test_selection_bias_per_shear_set():
    """A cut that depends on the applied shear (|e| < 0.5 on the sheared shapes): selected per shear set it
    biases m, every-shear selection does not; m_selection is the difference, measured with its error."""
    ds = synthetic_measurements(3000, m=(0.0, 0.0), seed=49)
    cuts = dict(e_tot_max=0.5)
    every = cal.shear_bias_dict(cal.fit_shear_bias(ds, cuts=cal.Cuts.noiseless(**cuts), n_bootstrap=200))
    per = cal.shear_bias_dict(cal.fit_shear_bias(ds, cuts=cal.Cuts.noiseless(all_shears=False, **cuts),
                                                 n_bootstrap=200))
    assert every["selection"] == "every-shear" and "m1_selection" not in every
    assert per["selection"] == "per-shear" and per["n_galaxies_every_shear"] == every["n_galaxies"]
    for a in ("1", "2"):
        assert per[f"m{a}_selection"] == pytest.approx(per[f"m{a}"] - every[f"m{a}"], abs=1e-12)
        assert abs(per[f"m{a}_selection"]) > 5 * per[f"m{a}_selection_err"]
        assert abs(every[f"m{a}"]) < 3 * every[f"m{a}_err"] + 3e-3
    # a cut that cannot depend on the shear selects the same galaxies either way: no selection bias
    flat = cal.shear_bias_dict(cal.fit_shear_bias(ds, cuts=cal.Cuts.noiseless(all_shears=False), n_bootstrap=50))
    assert flat["m1_selection"] == 0.0 and flat["m2_selection_err"] == 0.0


def test_fit_in_bins_of_resolution():
    """m, c per bin of R2 (equal galaxy numbers) recover a multiplicative bias that depends on R2: each bin's m is
    the mean m of its galaxies, corrected for the bin's own intrinsic e_rms against the whole fit's (the
    responsivity is the whole sample's)."""
    def m_of_r2(r2):
        return -0.08 * (r2 - 0.3)

    ds = synthetic_measurements(2000, m_of_r2=m_of_r2, seed=51)
    r2 = ds["R2"].isel(shear=0, rotation=0).values
    e2 = (ds["e_int1"] ** 2 + ds["e_int2"] ** 2).values
    sel = r2 > 1 / 3
    quartiles = cal.shear_bias_dict(cal.fit_shear_bias(ds, n_bootstrap=4, by="r2:4"))
    assert quartiles["by"] == "r2" and len(quartiles["bins"]) == 4
    assert sum(row["n_galaxies"] for row in quartiles["bins"]) == quartiles["n_galaxies"] == sel.sum()
    assert all(abs(row["n_galaxies"] - sel.sum() / 4) <= 1 for row in quartiles["bins"])   # equal numbers
    # edges half-way between galaxies (no galaxy on an edge), for the comparison with the truth
    values = np.sort(r2[sel])
    edges = [0.3] + [0.5 * (values[k] + values[k + 1]) for k in (400, 800, 1200)] + [1.0]
    d = cal.shear_bias_dict(cal.fit_shear_bias(ds, n_bootstrap=100, by=("r2", edges)))
    s_all = 1 - 0.5 * e2[sel].mean()
    for row in d["bins"]:
        inb = sel & (r2 >= row["lo"]) & (r2 < row["hi"])
        assert row["n_galaxies"] == inb.sum()
        expected = (1 + m_of_r2(r2[inb]).mean()) * (1 - 0.5 * e2[inb].mean()) / s_all - 1
        for a in ("1", "2"):
            assert 0 < row[f"m{a}_err"] < 0.01 and abs(row[f"m{a}"] - expected) < 3 * row[f"m{a}_err"], row
        assert row["n_bootstrap_dropped"] == 0
    assert d["bins"][0]["m1"] - d["bins"][-1]["m1"] > 0.02    # the trend is resolved
    with pytest.raises(InputError, match="snr, r2, mag"):
        cal.fit_shear_bias(ds, n_bootstrap=4, by="size:3")
    explicit = cal.shear_bias_dict(cal.fit_shear_bias(ds, n_bootstrap=4, by="r2:0.4,0.6,0.9"))
    assert [(r["lo"], r["hi"]) for r in explicit["bins"]] == [(0.4, 0.6), (0.6, 0.9)]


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
    inp = cal._fit_inputs(ds, noisy=False, cuts=cal.Cuts.noiseless(r2_min=0), kind="distortion")
    psf = np.stack([ds["psf_e1"].values, ds["psf_e2"].values], -1)
    model = cal._Model("distortion", inp.g, 2, varies=np.array([True, True]), x0=psf.mean(0))
    counts = np.array([[4, 0, 0, 0], [0, 0, 4, 0], [2, 2, 0, 0], [1, 1, 1, 1], [3, 0, 0, 1]], float)
    valid = cal._evaluate(cal._sums(inp, x=psf - psf.mean(0)), counts, model)["valid"]
    assert valid.tolist() == [False, False, True, True, True]
    # alpha without PSF variation: null with the reason, in strict JSON
    flat = cal.shear_bias_dict(cal.fit_shear_bias(ds.drop_vars(["psf_e1", "psf_e2"]), n_bootstrap=20,
                                                  cuts=cal.Cuts.noiseless(r2_min=0)))
    parsed = json.loads(cal.result_json(flat), parse_constant=lambda c: pytest.fail(f"bare {c} in the JSON"))
    assert parsed["alpha1"] is None and parsed["alpha2_err"] is None and "one target PSF" in parsed["alpha_reason"]
