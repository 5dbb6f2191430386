"""The bias budget of fit_shear_bias: noise bias and its responsivity part, paired noise, selection bias."""

import numpy as np
import pytest

from shera_dask import calibration as cal
from shera_dask.testing import synthetic_measurements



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
