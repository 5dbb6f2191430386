"""`fit_shear_bias` for the metacal estimate kind against the formula of Sheldon & Huff (2017) written out in
tests/metacal_formula.py, on synthetic measurements with a known shear and a known response.

Each synthetic galaxy has an intrinsic metacal distortion ``e0`` and its own non-diagonal 2 x 2 response
``R_i``; the two members of its 0/90 pair have responses ``R_i +- D_i`` and estimates ``+-e0 + (R_i +- D_i)
g_true`` with ``g_true = (1 + m) g + c`` (+ ``alpha e_PSF``), so the pair mean is exactly ``R_i g_true``:
``<R>^-1 <e>`` over both members finds ``m, c`` exactly, whatever the weights.  Noisy versions add noise to
``e`` (``sigma_e``) and to every image's ``R``.
"""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr

from shera_dask.calibration import fit_shear_bias, metacal_ensemble_shear, shear_bias_dict

from metacal_formula import metacal_fit

#: 14 shears of |g| 0.05 and 0.025 on equally spaced position angles (the run's default pattern)
_PHI = 2 * np.pi * (np.arange(14) + 0.25) / 14
SHEARS = np.stack([np.where(np.arange(14) % 2 == 0, 0.05, 0.025) * f(_PHI) for f in (np.cos, np.sin)], -1)


def metacal_dataset(n_galaxies=300, *, m=(0.0, 0.0), c=(0.0, 0.0), n_realizations=0, sigma_r=0.05,
                    response_of_r2=False, constant_response=None, psf_e=None, alpha=(0.0, 0.0), seed=0):
    """A metacal measurement Dataset (store layout, estimate kind 'metacal'); see the module docstring.

    ``response_of_r2``: the diagonal of R_i grows with the galaxy's R2 (for bins in r2);
    ``constant_response`` (2, 2): every image has this R (no D, no scatter); ``psf_e`` (G, 2) with ``alpha``
    adds the leakage ``alpha * psf_e`` per component to g_true.
    """
    rng = np.random.default_rng(seed)
    G, S, R = n_galaxies, len(SHEARS), 2
    e0 = rng.normal(0.0, 0.2, (G, 2))
    r2 = rng.uniform(0.2, 0.95, G)
    if constant_response is not None:
        resp = np.broadcast_to(np.asarray(constant_response, float), (G, 2, 2)).copy()
        split = np.zeros((G, 2, 2))
    else:
        diag = (0.3 + 0.6 * r2[:, None]) if response_of_r2 else rng.uniform(0.45, 0.9, (G, 2))
        resp = np.zeros((G, 2, 2))
        resp[:, 0, 0], resp[:, 1, 1] = diag[:, 0] * np.ones(G), diag[:, -1] * np.ones(G)
        resp[:, 0, 1], resp[:, 1, 0] = rng.uniform(-0.08, 0.12, G), rng.uniform(-0.1, 0.06, G)
        split = rng.uniform(-0.05, 0.05, (G, 2, 2))
    g_true = SHEARS[None] * (1 + np.asarray(m, float)) + np.asarray(c, float)        # (1, S, 2)
    g_true = np.broadcast_to(g_true, (G, S, 2)).copy()
    if psf_e is not None:
        g_true += (np.asarray(alpha, float) * psf_e)[:, None, :]
    sign = np.array([1.0, -1.0])                                                     # 0 and 90 degrees
    r_img = resp[:, None, None] + sign[None, None, :, None, None] * split[:, None, None]   # (G, 1, R, 2, 2)
    r_img = np.broadcast_to(r_img, (G, S, R, 2, 2)).copy()
    e = sign[None, None, :, None] * e0[:, None, None, :] + np.einsum("gsrij,gsj->gsri", r_img, g_true)
    dims = ("galaxy", "shear", "rotation")
    ds = xr.Dataset(coords={"galaxy": np.arange(G), "shear": np.arange(S), "g1": ("shear", SHEARS[:, 0]),
                            "g2": ("shear", SHEARS[:, 1]), "rotation": [0.0, 90.0]})
    ds["e1_corr"], ds["e2_corr"] = (dims, e[..., 0]), (dims, e[..., 1])
    for i in range(2):
        for j in range(2):
            ds[f"R{i + 1}{j + 1}"] = (dims, r_img[..., i, j])
    ds["R2"] = (dims, np.broadcast_to(r2[:, None, None], (G, S, R)).copy())
    ds["sigma_e"] = (dims, np.zeros((G, S, R)))
    ds["flag"] = (dims, np.zeros((G, S, R), np.uint32))
    ds["weight"] = ("galaxy", rng.uniform(0.5, 1.5, G))
    ds["galaxy_flag"] = ("galaxy", np.zeros(G, np.int32))
    if psf_e is not None:
        ds["psf_e1"], ds["psf_e2"] = ("galaxy", psf_e[:, 0]), ("galaxy", psf_e[:, 1])
    if n_realizations:
        N = n_realizations
        dims4 = dims + ("realization",)
        ds = ds.assign_coords(realization=np.arange(N))
        sig = rng.uniform(0.03, 0.3, G)
        noise = rng.standard_normal((G, S, R, N, 2)) * sig[:, None, None, None, None]
        for a in range(2):
            ds[f"e{a + 1}_corr_noisy"] = (dims4, e[..., a][..., None] + noise[..., a])
        rn = r_img[:, :, :, None] + sigma_r * rng.standard_normal((G, S, R, N, 2, 2))
        for i in range(2):
            for j in range(2):
                ds[f"R{i + 1}{j + 1}_noisy"] = (dims4, rn[..., i, j])
        ds["R2_noisy"] = (dims4, np.broadcast_to(r2[:, None, None, None], (G, S, R, N)).copy())
        ds["sigma_e_noisy"] = (dims4, np.broadcast_to(sig[:, None, None, None], (G, S, R, N)).copy())
        ds["flag_noisy"] = (dims4, np.zeros((G, S, R, N), np.uint32))
    ds.attrs["estimate_kind"] = "metacal"
    return ds


M, C = (0.013, -0.021), (2e-3, -1e-3)


def test_noiseless_fit_finds_the_injected_bias_exactly_and_equals_the_formula():
    """m, c exact with a non-diagonal R varying from galaxy to galaxy (and between the members of a pair)
    and unequal catalogue weights; the JSON's responsivity and R11..R22 are the formula's mean <R>; every
    bootstrap resample recomputes <R>, and then finds the truth again (m_err ~ 0).

    Mutations that fail it: the inverse of <R> replaced by the inverse of its diagonal; <R> of the first
    rotation only; <R> without the weights; <R> kept at the point estimate's in the bootstrap."""
    ds = metacal_dataset(m=M, c=C)
    res = fit_shear_bias(ds, n_bootstrap=50, cuts=None)
    d = shear_bias_dict(res)
    ref = metacal_fit(ds, False)
    assert d["estimate_kind"] == "metacal" and d["n_galaxies"] == ref["n_galaxies"] > 150
    for a in (1, 2):
        assert d[f"m{a}"] == pytest.approx(M[a - 1], abs=1e-12)
        assert d[f"c{a}"] == pytest.approx(C[a - 1], abs=1e-12)
        assert d[f"m{a}_err"] < 1e-10 and d[f"c{a}_err"] < 1e-10
    np.testing.assert_allclose(res["gamma_hat"].values, ref["g_hat"], rtol=0, atol=1e-13)
    np.testing.assert_allclose(res["response"].values, ref["R"], rtol=0, atol=1e-13)
    for key in ("responsivity", "R11", "R12", "R21", "R22"):
        assert d[key] == pytest.approx(ref[key], abs=1e-13), key
    assert abs(d["R12"]) > 0.01 and abs(d["R21"]) > 0.01           # the off-diagonal terms matter
    assert d["e_rms"] ** 2 == pytest.approx(ref["e_rms2"], rel=1e-10)
    kept = shear_bias_dict(fit_shear_bias(ds, n_bootstrap=2, erms_shear="kept"))
    assert kept["e_rms"] ** 2 == pytest.approx(metacal_fit(ds, False, erms_shear="kept")["e_rms2"], rel=1e-10)
    # the package's pure-numpy estimator gives the same per-shear-set estimate
    e = np.stack([ds[k].transpose("galaxy", "shear", "rotation").values[..., None] for k in ("e1_corr", "e2_corr")])
    R = np.stack([ds[k].values[..., None] for k in ("R11", "R12", "R21", "R22")], -1).reshape(e.shape[1:] + (2, 2))
    sel = (ds["R2"].values[:, :1, 0] > 1 / 3)[..., None] & np.ones((1, len(SHEARS), 1), bool)
    w = np.broadcast_to(ds["weight"].values[:, None, None], sel.shape)
    g_hat, r_mean = metacal_ensemble_shear(e[0], e[1], R, w, sel)
    np.testing.assert_allclose(g_hat, ref["g_hat"], rtol=0, atol=1e-13)


def test_noisy_fit_equals_the_formula_with_the_metacal_sigma_gamma_cut():
    """Noise on e and on every image's R: the fit equals the formula (selection with sigma_gamma =
    sigma_e / ((R11 + R22)/2) < 0.21, noisy weights, E:erms-noisy), recovers the injected m within its
    bootstrap error, and reports a noise bias consistent with zero (the noise has zero mean).

    Mutation that fails it: the sigma_gamma cut sigma_e / 2 (the distortions') for metacal."""
    ds = metacal_dataset(1500, m=M, c=C, n_realizations=2, seed=3)
    res = fit_shear_bias(ds, noisy=True, n_bootstrap=100)
    d = shear_bias_dict(res)
    ref = metacal_fit(ds, True)
    loose = metacal_fit(ds, True, sigma_gamma_max=np.inf)
    assert d["n_galaxies"] == ref["n_galaxies"] < loose["n_galaxies"] - 50     # the cut bites
    for key in ("m1", "m2", "c1", "c2", "responsivity", "R12"):
        assert d[key] == pytest.approx(ref[key], abs=1e-11), key
    assert d["e_rms"] ** 2 == pytest.approx(ref["e_rms2"], rel=1e-9)
    for a in (1, 2):
        assert abs(d[f"m{a}"] - M[a - 1]) < 4 * d[f"m{a}_err"], (a, d[f"m{a}"], d[f"m{a}_err"])
        assert abs(d[f"dm{a}_noise"]) < 4 * d[f"dm{a}_noise_err"]
        assert d[f"m{a}_noiseless"] == pytest.approx(M[a - 1], abs=1e-10)
    assert 0.8 < d["sigma_e_scatter_ratio"] < 1.2


def test_bins_are_calibrated_by_their_own_response():
    """With R growing with the resolution, each r2 bin's <R>^-1 <e> finds the injected m exactly (a survey
    calibrates a bin by its own response).  Mutation that fails it: the bins use the whole fit's <R>."""
    ds = metacal_dataset(600, m=M, c=C, response_of_r2=True, seed=1)
    d = shear_bias_dict(fit_shear_bias(ds, n_bootstrap=20, by="r2:3"))
    assert len(d["bins"]) == 3
    for row in d["bins"]:
        assert row["n_galaxies"] > 50
        assert row["m1"] == pytest.approx(M[0], abs=1e-12) and row["m2"] == pytest.approx(M[1], abs=1e-12)
        assert row["c1"] == pytest.approx(C[0], abs=1e-12)


def test_psf_leakage_of_calibrated_estimates():
    """Per-galaxy PSF distortions and a leakage alpha injected in g_true: the joint fit finds alpha, m and c
    exactly through a non-diagonal R.  Mutation that fails it: the leakage regression on the raw pair sums
    of each component (no <R>^-1 mixing of the components)."""
    rng = np.random.default_rng(7)
    psf_e = rng.normal(0.0, 0.03, (400, 2))
    ds = metacal_dataset(400, m=M, c=C, constant_response=[[0.7, 0.12], [0.08, 0.6]], psf_e=psf_e,
                         alpha=(0.1, -0.05), seed=2)
    d = shear_bias_dict(fit_shear_bias(ds, n_bootstrap=20))
    assert d["alpha1"] == pytest.approx(0.1, abs=1e-10) and d["alpha2"] == pytest.approx(-0.05, abs=1e-10)
    for a in (1, 2):
        assert d[f"m{a}"] == pytest.approx(M[a - 1], abs=1e-10)
        assert d[f"c{a}"] == pytest.approx(C[a - 1], abs=1e-10)
