"""Estimator resolution and the plugin contract (shera_dask.measurement.estimators)."""

import logging

import numpy as np
import pytest

from shera_dask.errors import InputError
from shera_dask.measurement import FLAGS, Estimator, measure, measure_arrays, resolve_estimator, run_plugin

import plugins_for_tests
from extras import require

galsim = require("galsim")


def _stack(n=4, size=32):
    rng = np.random.default_rng(3)
    psf = galsim.Moffat(beta=3.0, fwhm=2.5).shear(e1=0.04, e2=-0.02)
    imgs = [galsim.Convolve(galsim.Exponential(half_light_radius=hlr, flux=1e4).shear(e1=e1, e2=e2), psf)
            .drawImage(nx=size, ny=size, scale=1.0).array
            for hlr, e1, e2 in zip(rng.uniform(1.5, 3, n), rng.uniform(-0.3, 0.3, n), rng.uniform(-0.3, 0.3, n))]
    return np.array(imgs), psf.drawImage(nx=size, ny=size, scale=1.0).array.astype(np.float64)


def test_resolve_builtins_plugins_and_errors():
    assert resolve_estimator("KSB") == Estimator("ksb", "shear")
    assert resolve_estimator({"name": "linear"}).kind == "distortion"
    e = resolve_estimator({"name": "mine", "function": "pkg.mod:fn", "kind": "shear", "options": {"a": 1}})
    assert (e.name, e.kind, e.function, e.options, e.builtin) == ("mine", "shear", "pkg.mod:fn", {"a": 1}, False)
    assert resolve_estimator("pkg.mod:fn").name == "fn"
    assert resolve_estimator(e.to_dict()) == e
    for bad, match in (("hsm", "unknown estimator"), ({"name": "ksb", "kind": "distortion"}, "shear estimator"),
                       ({"function": "nomodule"}, "module:function"), ({"function": "a:b", "kind": "size"}, "kind"),
                       ({"name": "a/b", "function": "a:b"}, "name"), ({"name": "ksb", "options": {"x": 1}}, "options"),
                       ({"name": "x", "func": "a:b"}, "unknown keys"), (3, "mapping")):
        with pytest.raises(InputError, match=match):
            resolve_estimator(bad)


def test_example_plugin_through_measure_equals_direct_call():
    from shera_dask.measurement import example_plugin

    imgs, psf = _stack()
    spec = {"name": "example", "function": "shera_dask.measurement.example_plugin:measure",
            "kind": "distortion", "options": {"sigma": 3.0}}
    ds = measure(imgs, psf, sky_variance=4.0, estimator=spec)
    direct = example_plugin.measure(imgs.astype(np.float64), np.repeat(psf[None] / psf.sum(), 4, 0), np.full(4, 4.0),
                                    sigma=3.0)
    for k in ("e1", "e2", "R2", "weight", "flux_w"):
        np.testing.assert_array_equal(ds[k].values, direct[k])
    np.testing.assert_array_equal(ds.flag.values, 0)
    assert ds.attrs["estimator"] == "example" and ds.attrs["estimator_kind"] == "distortion"
    # a sensible estimator: correlates with the galaxies' REGAUSS distortions
    rg = measure_arrays(imgs, psf, estimator="regauss")
    assert np.corrcoef(ds.e1.values, rg["e1_corr"])[0, 1] > 0.9


def test_plugin_receives_the_contract_and_its_flags_are_kept():
    imgs, psf = _stack(3)
    per_image_psf = np.stack([psf, 2 * psf, 3 * psf])
    plugins_for_tests.calls.clear()
    res = measure_arrays(imgs.astype(np.float32), per_image_psf, sky_variance=[1.0, 2.0, 3.0],
                         estimator={"function": "plugins_for_tests:records", "options": {"scale": 2.0}})
    images, psfs, sky = plugins_for_tests.calls[-1]
    assert images.dtype == psfs.dtype == sky.dtype == np.float64
    assert images.shape == (3, 32, 32) and psfs.shape == (3, 32, 32) and sky.shape == (3,)
    np.testing.assert_allclose(psfs.sum(axis=(1, 2)), 1.0, rtol=1e-12)
    np.testing.assert_allclose(psfs[1], psf / psf.sum(), rtol=1e-12)
    np.testing.assert_array_equal(sky, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(res["e1"][:2], [0.0, 2.0])
    assert np.isnan(res["e1"][2])                               # flagged by the plugin
    np.testing.assert_array_equal(res["plugin_flag"], [0, 0, 7])
    np.testing.assert_array_equal(res["flag"], [0, 0, FLAGS["ESTIMATOR_FLAGGED"]])
    np.testing.assert_array_equal(res["extra"], 2.5)


@pytest.mark.parametrize("name", ["raises", "not_a_mapping", "missing_e2", "wrong_shape"])
def test_broken_plugins_flag_every_image_and_log_once(name, caplog):
    imgs, psf = _stack(3)
    est = resolve_estimator({"name": f"t_{name}", "function": f"plugins_for_tests:{name}"})
    with caplog.at_level(logging.WARNING, logger="shera_dask.measurement"):
        for _ in range(2):
            res = run_plugin(est, imgs, np.repeat(psf[None], 3, 0), np.zeros(3))
            np.testing.assert_array_equal(res["flag"], FLAGS["ESTIMATOR_ERROR"])
            assert np.isnan(res["e1"]).all() and np.isnan(res["e2"]).all()
    assert len([r for r in caplog.records if f"t_{name}" in r.getMessage()]) == 1


def test_unflagged_nan_and_bad_extras(caplog):
    imgs, psf = _stack(3)
    est = resolve_estimator({"name": "t_nan", "function": "plugins_for_tests:nan_unflagged"})
    with caplog.at_level(logging.WARNING, logger="shera_dask.measurement"):
        res = run_plugin(est, imgs, np.repeat(psf[None], 3, 0), np.zeros(3))
    np.testing.assert_array_equal(res["flag"], [FLAGS["ESTIMATOR_ERROR"], 0, 0])
    np.testing.assert_array_equal(res["e1"][1:], 0.0)
    assert "bad_extra" not in res
    assert any("bad_extra" in r.getMessage() for r in caplog.records)


def test_unimportable_plugin_is_flagged_not_raised():
    imgs, psf = _stack(2)
    res = measure_arrays(imgs, psf, estimator="no_such_module_xyz:measure")
    np.testing.assert_array_equal(res["flag"], FLAGS["ESTIMATOR_ERROR"])
