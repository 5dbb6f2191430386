"""fit_shear_bias(by=...): fits in bins of a galaxy quantity (shera_dask.calibration.bins)."""

import numpy as np
import pytest

from shera_dask import calibration as cal
from shera_dask.errors import InputError
from shera_dask.testing import synthetic_measurements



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
