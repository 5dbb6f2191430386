"""`shera-dask fit` on synthetic stores: JSON, the stored group, leakage, errors."""

import json

import pytest
import xarray as xr

from shera_dask import calibration as cal
from shera_dask import store
from shera_dask.cli import main

from calibration_cases import ALPHA_TRUE, leaky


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
    ds = leaky(600, ALPHA_TRUE, 31)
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
