"""Several estimators per run, `shera-dask measure` on a finished store, `fit --estimator`.

One small run (6 bundled galaxies, 2 shears x 2 rotations x (noiseless + 1 noisy), 33 px stamps)
with estimators [regauss, ksb, the example plugin] on one local worker; the other tests read it.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import xarray as xr

from shera_dask import measure, workflow
from shera_dask.cli import main as cli_main
from shera_dask.config import RunConfig
from shera_dask.errors import ConfigError
from shera_dask.measurement import example_plugin

from run_configs import noisy_run

PLUGIN = {"name": "example", "function": "shera_dask.measurement.example_plugin:measure",
          "kind": "distortion", "options": {"sigma": 3.0}}
BASE = noisy_run(galaxies=6, batch_size=4,
                 measurement={"method": "native", "estimators": ["regauss", "ksb", PLUGIN]})


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    cfg = RunConfig.from_dict({**BASE, "out": str(tmp_path_factory.mktemp("est") / "run.zarr")})
    workflow.run(cfg, progress=False)
    return cfg


def _stored(cfg):
    ds = xr.open_zarr(cfg.out)
    psf = cfg.target_psf().image(cfg.target.stamp_size)
    return ds, psf, float(ds.attrs["measurement_sky_variance"])


def test_config_estimators_are_checked_and_the_default_is_not_recorded():
    assert RunConfig.from_dict({}).estimators()[0].name == "regauss"
    assert "estimators" not in RunConfig.from_dict({"measurement": {"estimators": ["regauss"]}}).measurement
    cfg = RunConfig.from_dict(BASE)
    assert [e.name for e in cfg.estimators()] == ["regauss", "ksb", "example"]
    assert RunConfig.from_dict(cfg.to_dict()) == cfg
    for bad in (["regauss", "regauss"], [], ["hsm"], [{"function": "x"}], "ksb"):
        with pytest.raises(ConfigError, match="measurement.estimators"):
            RunConfig.from_dict({"measurement": {"estimators": bad}})


def test_run_writes_one_group_per_estimator(store):
    ds, psf, sky = _stored(store)
    groups = {name: xr.open_zarr(store.out, group=f"measurements/{name}") for name in ("regauss", "ksb", "example")}
    # every group names its variables as the top level: the estimate e1_corr, e2_corr (a shear's g1_corr,
    # g2_corr), the observed distortions e1, e2 (built-ins only)
    estimate = {"regauss": ("e1_corr", "e2_corr"), "ksb": ("g1_corr", "g2_corr"), "example": ("e1_corr", "e2_corr")}
    for name, g in groups.items():
        c1, c2 = estimate[name]
        assert g[c1].dims == ("galaxy", "shear", "rotation")
        assert g[c1 + "_noisy"].dims == ("galaxy", "shear", "rotation", "realization")
        assert {c1, c2, "flag", c1 + "_noisy", c2 + "_noisy", "flag_noisy", "completed"} <= set(g.variables)
        assert ({"e1", "e2"} <= set(g.variables)) == (name != "example") and "e1_observed" not in g.variables
        np.testing.assert_array_equal(g.galaxy.values, ds.galaxy.values)
        assert g.completed.values.all()
    assert groups["ksb"].attrs["kind"] == "shear" and groups["regauss"].attrs["kind"] == "distortion"
    # the first estimator also fills today's top-level variables
    for top, key in (("e1_corr", "e1_corr"), ("e2_corr", "e2_corr"), ("R2", "R2"), ("flag", "flag"), ("e1", "e1")):
        np.testing.assert_array_equal(ds[top].values, groups["regauss"][key].values)
        np.testing.assert_array_equal(ds[top + "_noisy"].values, groups["regauss"][key + "_noisy"].values)
    # each group holds what a direct call on the stored images gives
    img = ds.noiseless.values.astype(np.float64)
    noisy = ds.noisy.values.astype(np.float64)
    ksb = measure(img, psf, sky_variance=sky, estimator="ksb")
    np.testing.assert_array_equal(groups["ksb"].g1_corr.values, ksb.g1_corr.values)
    np.testing.assert_array_equal(groups["ksb"].flag.values, ksb.flag.values)
    shape = img.shape[:3]
    n = int(np.prod(shape))
    unit = np.repeat((psf / psf.sum())[None], n, 0)
    direct = example_plugin.measure(img.reshape(n, 33, 33), unit, np.full(n, sky), sigma=3.0)
    for key, stored in (("e1", "e1_corr"), ("e2", "e2_corr"), ("R2", "R2"), ("weight", "weight"), ("flux_w", "flux_w")):
        np.testing.assert_array_equal(groups["example"][stored].values, direct[key].reshape(shape), err_msg=key)
    direct_noisy = example_plugin.measure(noisy.reshape(n, 33, 33), unit, np.full(n, sky), sigma=3.0)
    np.testing.assert_array_equal(groups["example"].e1_corr_noisy.values[..., 0], direct_noisy["e1"].reshape(shape))
    assert np.isfinite(groups["example"].e1_corr.values).all()


def test_measure_command_adds_a_group_equal_to_measure(store, tmp_path, capsys):
    path = str(tmp_path / "copy.zarr")
    shutil.copytree(store.out, path)
    assert cli_main(["measure", path, "--estimator", "linear", "--workers", "1", "--quiet"]) == 0
    ds, psf, sky = _stored(store)
    g = xr.open_zarr(path, group="measurements/linear")
    ref = measure(ds.noiseless.values.astype(np.float64), psf, sky_variance=sky, estimator="linear")
    np.testing.assert_array_equal(g.e1_corr.values, ref.e1_corr.values)
    np.testing.assert_array_equal(g.flag.values, ref.flag.values)
    ref_noisy = measure(ds.noisy.values.astype(np.float64), psf, sky_variance=sky, estimator="linear")
    np.testing.assert_array_equal(g.e2_corr_noisy.values, ref_noisy.e2_corr.values)
    # a complete group is not replaced without --overwrite
    capsys.readouterr()
    assert cli_main(["measure", path, "--estimator", "linear", "--workers", "1", "--quiet"]) != 0
    assert "--overwrite" in capsys.readouterr().err
    # an interrupted measurement resumes: forget one batch's completion, run again
    import zarr

    done = zarr.open_group(path, path="measurements/linear", mode="r+")["completed"]
    done[:4] = False
    e1 = zarr.open_group(path, path="measurements/linear", mode="r+")["e1_corr"]
    e1[:4] = np.nan
    assert cli_main(["measure", path, "--estimator", "linear", "--workers", "1", "--quiet"]) == 0
    assert "1 batch" in capsys.readouterr().out
    np.testing.assert_array_equal(xr.open_zarr(path, group="measurements/linear").e1_corr.values, ref.e1_corr.values)


def test_a_builtin_measured_under_another_group_name_is_that_builtin(store, tmp_path, capsys):
    """`measure --estimator regauss --name rg2` writes measurements/rg2 with REGAUSS's numbers (the group
    name is not taken for the built-in's), records which built-in it is, resumes as itself and
    calibrates as REGAUSS does; a configuration entry {name, builtin} is the same estimator."""
    path = str(tmp_path / "copy.zarr")
    shutil.copytree(store.out, path)
    assert cli_main(["measure", path, "--estimator", "regauss", "--name", "rg2", "--workers", "1", "--quiet"]) == 0
    capsys.readouterr()
    run_group = xr.open_zarr(path, group="measurements/regauss")
    alias = xr.open_zarr(path, group="measurements/rg2")
    for key in ("e1_corr", "e2_corr_noisy", "R2", "sigma_e_noisy", "flag", "e1"):
        np.testing.assert_array_equal(alias[key].values, run_group[key].values)
    assert json.loads(alias.attrs["estimator"]) == {"name": "rg2", "kind": "distortion", "builtin": "regauss"}
    fits = {}
    for name in ("regauss", "rg2"):
        assert cli_main(["fit", path, "--json", "--bootstrap", "20", "--r2-min", "0.1", "--no-save",
                         "--estimator", name]) == 0
        fits[name] = json.loads(capsys.readouterr().out)
    assert fits["rg2"].pop("estimator") == "rg2" and fits["regauss"].pop("estimator") == "regauss"
    assert fits["rg2"] == fits["regauss"]
    cfg = RunConfig.from_dict({"measurement": {"estimators": ["regauss", {"name": "mc2", "builtin": "metacal",
                                                                          "options": {"step": 0.02}}]}})
    mc2 = cfg.estimators()[1]
    assert (mc2.name, mc2.builtin_name, mc2.kind, mc2.options) == ("mc2", "metacal", "metacal", {"step": 0.02})
    with pytest.raises(ConfigError, match="not both"):
        RunConfig.from_dict({"measurement": {"estimators": [{"name": "x", "builtin": "ksb", "function": "a.b:c"}]}})


def test_fit_every_estimator(store, capsys):
    out = {}
    for name in ("regauss", "ksb", "example", None):
        argv = ["fit", store.out, "--json", "--bootstrap", "20", "--r2-min", "0.1", "--no-save"]
        if name:
            argv += ["--estimator", name]
        assert cli_main(argv) == 0
        out[name] = json.loads(capsys.readouterr().out)
        for k in ("m1", "m2", "c1", "c2"):
            assert np.isfinite(out[name][k]), (name, k)
    assert out["ksb"]["estimate_kind"] == "shear" and out["ksb"]["responsivity"] == 1.0
    assert out["regauss"]["estimate_kind"] == "distortion" and out["regauss"]["responsivity"] < 1
    assert out[None] == out["regauss"]                       # the default is the run's first estimator
    assert out["ksb"]["m1"] != out["regauss"]["m1"]
    assert cli_main(["fit", store.out, "--estimator", "ksb", "--bootstrap", "20", "--r2-min", "0.1",
                     "--no-save"]) == 0
    assert "shear estimates, averaged directly" in capsys.readouterr().out
    assert cli_main(["fit", store.out, "--estimator", "nope", "--no-save"]) != 0
    assert "no estimator group" in capsys.readouterr().err


def test_plot_every_estimator(store, tmp_path, capsys):
    """`plot --estimator`: the figures of that estimator's group; the bias trends (a distortion
    solver) only for distortion estimators."""
    drawn = {}
    for name in ("regauss", "ksb"):
        out = tmp_path / name
        assert cli_main(["plot", store.out, "--estimator", name, "--out", str(out), "--bootstrap", "20"]) == 0
        drawn[name] = {p.name for p in out.glob("*.png")}
        assert all(p.stat().st_size > 2000 for p in out.glob("*.png"))
    capsys.readouterr()
    assert "stamps.png" in drawn["regauss"] and "stamps.png" in drawn["ksb"]
    assert "shear_bias_trends.png" in drawn["regauss"] and "shear_bias_trends.png" not in drawn["ksb"]
    assert cli_main(["plot", store.out, "--estimator", "nope", "--out", str(tmp_path / "x")]) != 0
    assert "no estimator group" in capsys.readouterr().err


def picky(images, psf, sky_variance, sigma=3.0):
    """A plugin that passes its start-up call (2 test images) and raises on every real call."""
    if len(images) != 2:
        raise ValueError("picky fails on real images")
    return {"e1": np.zeros(len(images)), "e2": np.zeros(len(images))}


def returns_a_list(images, psf, sky_variance):
    return [0.0] * len(images)


@pytest.fixture(scope="module")
def inproc():
    """An in-process cluster: its tasks import the plugins of this module."""
    from distributed import Client

    with Client(processes=False, n_workers=1, threads_per_worker=2, dashboard_address=None) as c:
        yield c


def _tree(path):
    from pathlib import Path

    return sorted((str(p.relative_to(path)), p.stat().st_size) for p in Path(path).rglob("*") if p.is_file())


@pytest.mark.parametrize("plugin, options, said", [
    ("shera_dask.measurement.example_plugin:measure", ["--option", "sigmaa=2"],
     "raised TypeError: measure() got an unexpected keyword argument 'sigmaa'"),
    ("test_remeasure:returns_a_list", [],
     "must return a mapping with at least 'e1' and 'e2'; returned list")], ids=["option-typo", "list"])
def test_a_plugin_failing_its_start_up_call_is_refused_before_anything_is_written(store, tmp_path, capsys,
                                                                                  plugin, options, said):
    path = str(tmp_path / "copy.zarr")
    shutil.copytree(store.out, path)
    before = _tree(path)
    capsys.readouterr()
    rc = cli_main(["measure", path, "--estimator", plugin, *options, "--workers", "1"])
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and captured.out == "", captured
    assert err[0].startswith(f"shera-dask measure: error: plugin estimator '{plugin.split(':')[1]}' ({plugin}) "
                             "failed on its start-up test images: ") and err[0].endswith(said), err
    assert _tree(path) == before                                    # no group, nothing written
    # a run with it is refused the same way, before its store exists
    out = tmp_path / "run.zarr"
    entry = {"name": "p", "function": plugin, "options": {"sigmaa": 2} if options else {}}
    with pytest.raises(ConfigError, match=r"measurement.estimators.*failed on its start-up test images"):
        workflow.run(RunConfig.from_dict({**BASE, "galaxies": 2, "out": str(out),
                                          "measurement": {"estimators": [entry]}}), progress=False)
    assert not out.exists()


def test_a_plugin_failing_on_every_image_exits_1_with_its_message_once(store, tmp_path, capsys, inproc,
                                                                        monkeypatch):
    """`measure`: the group is written (nothing computed is lost), every image flagged, the plugin's
    message said once (two batches on two threads met it), exit 1 with one error line."""
    import contextlib

    from shera_dask import remeasure
    from shera_dask.measurement import FLAGS

    # the in-process client instead of the cluster that --workers 1 asks for (where remeasure looks it up)
    monkeypatch.setattr(remeasure, "open_client", lambda *a, **k: contextlib.nullcontext(inproc))
    path = str(tmp_path / "copy.zarr")
    shutil.copytree(store.out, path)
    capsys.readouterr()
    rc = cli_main(["measure", path, "--estimator", "test_remeasure:picky", "--workers", "1", "--quiet"])
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert rc == 1 and captured.out == "", captured
    assert err == ["shera-dask measure: note: estimator picky: raised ValueError: picky fails on real images "
                   "(images flagged ESTIMATOR_ERROR)",
                   f"shera-dask measure: error: estimator 'picky' failed on every image: wrote group "
                   f"'measurements/picky' of {path} with all of them flagged ESTIMATOR_ERROR"], err
    g = xr.open_zarr(path, group="measurements/picky")
    assert g.completed.values.all()
    assert (g.flag.values & FLAGS["ESTIMATOR_ERROR"]).all() and (g.flag_noisy.values & FLAGS["ESTIMATOR_ERROR"]).all()
    # a run whose first estimator is that plugin writes its store and exits 1; the message once
    out = tmp_path / "run.zarr"
    conf = tmp_path / "run.yaml"
    import yaml

    conf.write_text(yaml.safe_dump({**BASE, "galaxies": 4, "batch_size": 2, "measurement": {
        "estimators": [{"name": "picky", "function": "test_remeasure:picky"}, "regauss"]}}))
    rc = cli_main(["run", str(conf), "--out", str(out), "--cluster", inproc.scheduler.address, "--quiet"])
    captured = capsys.readouterr()
    assert rc == 1, captured
    lines = captured.out.splitlines()
    assert sum("picky fails on real images" in line for line in lines + captured.err.splitlines()) == 1, captured
    assert "  FAILED: estimator 'picky' failed on every image (all flagged ESTIMATOR_ERROR; the store is written, " \
           "the command exits 1)" in lines, lines
    from shera_dask.store import completed_mask

    assert completed_mask(out).all()
