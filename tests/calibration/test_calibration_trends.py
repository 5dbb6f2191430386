"""shera_dask.calibration.trends: per-galaxy shear trends and e_rms against magnitude."""

import numpy as np
import pytest

from shera_dask import calibration as cal
from shera_dask.testing import synthetic_measurements

from calibration_cases import C_TRUE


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
