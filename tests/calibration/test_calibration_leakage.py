"""PSF leakage: alpha fitted with m and c, its bootstrap errors, additive bias against the PSF distortion."""

import numpy as np
import pytest

from shera_dask import calibration as cal
from shera_dask.errors import DataError

from calibration_cases import ALPHA_TRUE, C_TRUE, M_TRUE, leaky


def test_leakage_fit_recovers_alpha_m_and_c_within_bootstrap_errors():
    ds = leaky(3000, ALPHA_TRUE, 11)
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
    null = cal.shear_bias_dict(cal.fit_shear_bias(leaky(3000, (0.0, 0.0), 12), n_bootstrap=400))
    for a in ("1", "2"):
        assert abs(null[f"alpha{a}"]) < 3 * null[f"alpha{a}_err"], null
        assert abs(d[f"alpha{a}"]) > 50 * d[f"alpha{a}_err"]


def test_leakage_fit_on_noisy_shapes():
    ds = leaky(3000, ALPHA_TRUE, 21, n_realizations=2)
    d = cal.shear_bias_dict(cal.fit_shear_bias(ds, noisy=True, n_bootstrap=300))
    for a, alpha in (("1", ALPHA_TRUE[0]), ("2", ALPHA_TRUE[1])):
        assert d[f"alpha{a}_err"] < 0.02
        assert abs(d[f"alpha{a}"] - alpha) < 3 * d[f"alpha{a}_err"], d
        assert abs(d[f"m{a}"] - M_TRUE) < 3 * d[f"m{a}_err"], d
        assert abs(d[f"c{a}"] - C_TRUE) < 3 * d[f"c{a}_err"], d


def test_leakage_bootstrap_errors_match_scatter_between_samples():
    alphas, errs = [], []
    for seed in range(12):
        r = cal.fit_shear_bias(leaky(400, ALPHA_TRUE, 200 + seed, n_realizations=1), noisy=True,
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
    ds = leaky(3000, ALPHA_TRUE, 11)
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
