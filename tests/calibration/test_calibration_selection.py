"""shera_dask.calibration.selection: the cuts, their validation, images never read."""

import numpy as np
import pytest

from shera_dask import calibration as cal
from shera_dask.errors import DataError, InputError

from calibration_cases import C_TRUE, M_TRUE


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
