"""The metacal estimator in a run (measurement.estimators) and in `shera-dask measure --estimator metacal`.

One small run (4 bundled galaxies, 2 shears x 2 rotations x (noiseless + 1 noisy), 33 px stamps)
with estimators [regauss, metacal with options] on one local worker.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import xarray as xr

from shera_dask import workflow
from shera_dask.cli import main as cli_main
from shera_dask.config import RunConfig
from shera_dask.measurement import measure_arrays

from run_configs import noisy_run

METACAL = {"name": "metacal", "options": {"step": 0.02, "psf_kind": "gauss"}}
BASE = noisy_run(galaxies=4, batch_size=2,
                 measurement={"method": "native", "estimators": ["regauss", METACAL]})


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    cfg = RunConfig.from_dict({**BASE, "out": str(tmp_path_factory.mktemp("mc") / "run.zarr")})
    workflow.run(cfg, progress=False)
    return cfg


def _expected(cfg, options):
    """The group's values from direct calls, galaxy by galaxy, as the run documents them: one call per
    galaxy on its (shear, rotation, noiseless + noisy) stack, the run's seed, the galaxy's IDENT."""
    from shera_dask.measurement.metacal import measure_metacal

    ds = xr.open_zarr(cfg.out)
    psf = ds.target_psf.values
    sky = float(ds.attrs["measurement_sky_variance"])
    out = []
    for k, ident in enumerate(ds.galaxy.values):
        stack = np.concatenate([ds.noiseless.values[k][:, :, None], ds.noisy.values[k]], axis=2).astype(np.float64)
        flat = stack.reshape((-1,) + stack.shape[-2:])
        noiseless = (np.arange(flat.shape[0]) % stack.shape[2]) == 0
        res = measure_metacal(flat, psf[k][None], np.zeros(flat.shape[0], int), np.full(flat.shape[0], sky),
                              galaxy_id=int(ident), noiseless=noiseless, **{"seed": cfg.seed, **options})
        out.append({key: v.reshape(stack.shape[:3]) for key, v in res.items()})
    return out


def test_run_writes_the_metacal_group(store):
    g = xr.open_zarr(store.out, group="measurements/metacal")
    assert g.attrs["kind"] == "metacal"
    assert json.loads(g.attrs["estimator"]) == {"name": "metacal", "kind": "metacal", "options": METACAL["options"]}
    for key in ("e1_corr", "e2_corr", "R11", "R12", "R21", "R22", "R2", "sigma_e", "snr", "flag"):
        assert g[key].dims == ("galaxy", "shear", "rotation") and f"{key}_noisy" in g
    expected = _expected(store, METACAL["options"])
    for k in range(g.sizes["galaxy"]):
        for key, stored in (("e1_corr", "e1_corr"), ("R11", "R11"), ("R22", "R22"), ("sigma_e", "sigma_e"), ("flag", "flag")):
            np.testing.assert_array_equal(g[stored].values[k], expected[k][key][:, :, 0])
            np.testing.assert_array_equal(g[f"{stored}_noisy"].values[k, :, :, 0], expected[k][key][:, :, 1])
    assert (g.sigma_e.values == 0).all() and (g.sigma_e_noisy.values > 0).all()
    assert np.isfinite(g.R11.values).all() and (np.abs(g.R11.values) < 3).all()


def test_measure_command_gives_the_runs_numbers(store, tmp_path, capsys):
    # `shera-dask measure --estimator metacal` with the same options (--option KEY=VALUE) writes what the
    # run wrote; the default options give other numbers; a bad option is a one-line error
    path = str(tmp_path / "copy.zarr")
    shutil.copytree(store.out, path)
    keys = ("e1_corr", "e2_corr_noisy", "R12", "R22_noisy", "R2", "snr_noisy", "flag_noisy")
    run = xr.open_zarr(path, group="measurements/metacal")
    before = {k: run[k].values.copy() for k in keys}
    argv = ["measure", path, "--estimator", "metacal", "--option", "step=0.02", "--option", "psf_kind=gauss",
            "--overwrite", "--workers", "1", "--quiet"]
    assert cli_main(argv) == 0
    assert "metacal" in capsys.readouterr().out
    again = xr.open_zarr(path, group="measurements/metacal")
    for key in keys:
        np.testing.assert_array_equal(again[key].values, before[key])
    assert cli_main(["measure", path, "--estimator", "metacal", "--overwrite", "--workers", "1", "--quiet"]) == 0
    default = xr.open_zarr(path, group="measurements/metacal")
    assert json.loads(default.attrs["estimator"]) == {"name": "metacal", "kind": "metacal"}
    assert not np.array_equal(default.e1_corr.values, before["e1_corr"])
    capsys.readouterr()
    assert cli_main(["measure", path, "--estimator", "metacal", "--option", "step=2", "--overwrite",
                     "--workers", "1", "--quiet"]) == 2
    assert "step" in capsys.readouterr().err


def test_python_measure_equals_the_noiseless_group(store):
    # measure() on the stored noiseless images of one galaxy, without noise: the group's noiseless values
    ds = xr.open_zarr(store.out)
    g = xr.open_zarr(store.out, group="measurements/metacal")
    img = ds.noiseless.values[0].astype(np.float64)
    res = measure_arrays(img, ds.target_psf.values[0], estimator=METACAL)
    np.testing.assert_array_equal(res["e1_corr"], g.e1_corr.values[0])
    np.testing.assert_array_equal(res["R21"], g.R21.values[0])


def test_run_summary_includes_the_metacal_fit(store, capsys, monkeypatch):
    """A run with a metacal estimator besides its first shows metacal's own fit (g_hat = <R>^-1 <e>) in its
    summary, equal to `fit --estimator metacal`.  None of these 4 small galaxies passes R2 > 1/3 at this
    seeing: first the summary says so in metacal's own line, then with the default R2 cut dropped (for the
    summary and `fit` alike) it has the fit."""
    summary = workflow.run(store, resume=True, progress=False)     # finished: only the summary is made again
    assert "metacal shear calibration not computed: only 0 galaxies pass" in str(summary)
    from shera_dask import calibration

    monkeypatch.setattr(calibration.Cuts, "noiseless",
                        classmethod(lambda cls, **k: cls(sigma_gamma_max=None, r2_min=None, **k)))
    summary = workflow.run(store, resume=True, progress=False)
    text = str(summary)
    assert "shear calibration of metacal (noiseless, g_hat = <R>^-1 <e>;" in text, text
    capsys.readouterr()
    assert cli_main(["fit", store.out, "--estimator", "metacal", "--json", "--no-save"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["n_galaxies"] == int(summary.calibration_metacal["n_galaxies"]) == 4
    assert float(summary.calibration_metacal["m1"]) == d["m1"]
    assert summary.calibration_metacal.attrs["estimate_kind"] == "metacal"


@pytest.mark.slow
def test_real_galaxies_calibrate_metacal_to_2e3(tmp_path, capsys):
    """Acceptance: the bundled galaxies simulated without noise by `shera-dask run` (the default 0.7"
    target and 14 shears), re-measured with `shera-dask measure --estimator metacal` and calibrated with
    `fit --estimator metacal --json`: |m1|, |m2| <= 2e-3 and |c| <= 2e-4 (measured +1.94e-3, +1.66e-3 and
    c < 1e-12 with 23 galaxies at R2 > 1/3; what is left of m is the estimator's own e / R(g) = g (1 + O(g^2))
    at |g| <= 0.05, docs/estimators.md)."""
    cfg = tmp_path / "noiseless.yaml"
    cfg.write_text("noise: {kind: none}\ncluster: {kind: local, workers: 2, dashboard: false}\n")
    store = str(tmp_path / "nl.zarr")
    assert cli_main(["run", str(cfg), "--out", store]) == 0
    assert cli_main(["measure", store, "--estimator", "metacal", "--workers", "2", "--quiet"]) == 0
    capsys.readouterr()
    assert cli_main(["fit", store, "--estimator", "metacal", "--json", "--no-save"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["estimate_kind"] == "metacal" and d["n_galaxies"] >= 20
    assert abs(d["m1"]) <= 2e-3 and abs(d["m2"]) <= 2e-3, (d["m1"], d["m2"])
    assert abs(d["c1"]) <= 2e-4 and abs(d["c2"]) <= 2e-4
    assert d["m1_err"] < 5e-4 and d["m2_err"] < 5e-4
