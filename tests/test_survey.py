"""Per-galaxy observing conditions: distributions, PSF sources, per-galaxy noise, and the workflow using them.

The workflow runs are small (6 bundled galaxies, 2 shears x 2 rotations, 33x33 stamps).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from astropy.io import fits
from catalogues import catalogue_with_columns

import shera_dask
from shera_dask import workflow
from shera_dask.catalog import open_catalog
from shera_dask.config import (
    RunConfig,
    distribution_from_config,
    psf_source_from_config,
)
from shera_dask.errors import ConfigError
from shera_dask.psf import KolmogorovPSF, MoffatPSF, StampPSF

N = 6
STAMP = 33
POPULATION = {"kind": "population", "profile": "moffat", "scale": 0.2, "beta": 3.0,
              "fwhm": {"uniform": [0.8, 0.95]}, "g1": {"normal": [0.0, 0.03]}, "g2": {"uniform": [-0.04, 0.04]}}
BASE = {
    "catalog": "bundled", "galaxies": N,
    "target": {"psf": POPULATION, "stamp_size": STAMP},
    "shears": [[0.02, 0.0], [0.0, -0.02]], "rotations": [0, 90],
    "noise": {"kind": "white", "variance": {"uniform": [0.3, 0.5]}, "realizations": 1},
    "seed": 11, "batch_size": 2,
}


def _config(tmp, name, **changes):
    d = json.loads(json.dumps(BASE))
    for key, value in changes.items():
        if key == "psf":
            d["target"]["psf"] = value
        else:
            d[key] = value
    d["out"] = str(Path(tmp) / name)
    return RunConfig.from_dict(d)


# ------------------------------------------------------------------ distributions and sources

@pytest.mark.parametrize("value, kind, params", [
    (0.7, "fixed", (0.7,)), (3, "fixed", (3.0,)), ({"uniform": [0.5, 0.9]}, "uniform", (0.5, 0.9)),
    ({"normal": [0.0, 0.02]}, "normal", (0.0, 0.02)),
])
def test_distributions_parse_and_round_trip(value, kind, params):
    dist = distribution_from_config("k", value)
    assert (dist.kind, dist.params) == (kind, params)
    assert distribution_from_config("k", dist.to_config()) == dist


@pytest.mark.parametrize("value, message", [
    ({"uniform": [0.9, 0.5]}, "low <= high"), ({"normal": [0, -1]}, "sigma >= 0"),
    ({"gauss": [0, 1]}, "a distribution is one of"), ({"uniform": [0, 1], "normal": [0, 1]}, "a distribution"),
    ({"uniform": [0, "a"]}, "two finite numbers"), (True, "number"), ("col", "a number or a distribution"),
    (float("nan"), "finite"),
])
def test_distribution_errors_name_the_key(value, message):
    with pytest.raises(ConfigError, match=f"config key 'target.psf.fwhm': .*{message}"):
        distribution_from_config("target.psf.fwhm", value)


def test_population_draws_are_per_galaxy_reproducible_and_within_bounds():
    source = psf_source_from_config(POPULATION)
    a, b = source.psf_for(1234, 7), source.psf_for(1234, 7)
    assert isinstance(a, MoffatPSF) and a.describe() == b.describe() and a is not b
    draws = [source.psf_for(ident, 7) for ident in range(200)]
    fwhm = np.array([p.fwhm for p in draws])
    g1 = np.array([p.g1 for p in draws])
    assert fwhm.min() >= 0.8 and fwhm.max() <= 0.95 and len(set(fwhm)) == 200
    assert abs(g1.mean()) < 3 * 0.03 / np.sqrt(200) and 0.02 < g1.std() < 0.04
    assert {p.beta for p in draws} == {3.0}
    # another seed, other draws; a parameter's draw does not depend on which others are drawn
    assert source.psf_for(1234, 8).fwhm != a.fwhm
    only_fwhm = psf_source_from_config({**POPULATION, "g1": 0.0, "g2": 0.0})
    assert only_fwhm.psf_for(1234, 7).fwhm == a.fwhm


def test_population_draws_do_not_depend_on_the_batch():
    cat = open_catalog("bundled")
    cond = _config("/tmp", "unused.zarr").conditions()
    whole = cond.for_batch(cat, np.arange(6), np.arange(6))
    parts = cond.for_batch(cat, np.arange(3, 6), np.arange(3, 6))
    assert [c.target.describe() for c in whole[3:]] == [c.target.describe() for c in parts]
    assert [c.noise for c in whole[3:]] == [c.noise for c in parts]
    variances = [c.noise.variance for c in whole]
    assert len(set(variances)) == 6 and all(0.3 <= v <= 0.5 for v in variances)


@pytest.mark.parametrize("spec, message", [
    ({**POPULATION, "profile": "airy"}, "'profile' must be one of"),
    ({**POPULATION, "fwhm": {"uniform": [-0.1, 0.9]}}, "fwhm must be a positive number"),
    ({**POPULATION, "g1": {"uniform": [0.5, 0.99]}, "g2": 0.5}, r"\|g\| < 1"),
    ({k: v for k, v in POPULATION.items() if k != "fwhm"}, "'fwhm'"),
    ({**POPULATION, "size": 3}, "unknown keys"),
    ({**POPULATION, "profile": "gaussian"}, "unknown keys"),  # beta is Moffat's only
    ({k: v for k, v in POPULATION.items() if k != "scale"}, "'scale'"),
    ({"kind": "per_galaxy", "scale": 0.2}, "'path'"),
    ({"kind": "per_galaxy", "scale": 0.2, "path": "/nonexistent.fits"}, "not found"),
])
def test_psf_source_errors(spec, message):
    with pytest.raises(ConfigError, match=message):
        RunConfig.from_dict({"target": {"psf": spec}})


def test_an_impossible_draw_costs_only_its_galaxy():
    cat = open_catalog("bundled")
    cfg = _config("/tmp", "unused.zarr", psf={**POPULATION, "fwhm": {"normal": [0.05, 0.2]}})
    given = cfg.conditions().for_batch(cat, np.arange(20), np.arange(20))
    bad = [c for c in given if c.target is None]
    assert 0 < len(bad) < 20 and all("fwhm must be a positive number" in c.error for c in bad)


def test_noise_levels_from_a_column_or_a_distribution():
    cat = open_catalog("bundled")
    cfg = _config("/tmp", "unused.zarr", noise={"kind": "sky", "sky": "noise_variance", "gain": 2.0})
    cond = cfg.conditions()
    cond.check(cat, np.arange(N))
    given = cond.for_batch(cat, np.arange(N), np.arange(N))
    np.testing.assert_array_equal([c.noise.sky for c in given], cat.table["noise_variance"][:N])
    np.testing.assert_allclose([c.noise.pixel_variance for c in given], cat.table["noise_variance"][:N] / 2.0)
    assert cfg.noise_config().kind == "sky"  # the section validates with a representative level
    with pytest.raises(ConfigError, match="^config key 'noise.sky': the catalogue has no column 'nope'"):
        cfg.replace(noise={"kind": "sky", "sky": "nope"}).check_catalog(cat, np.arange(N))
    with pytest.raises(ConfigError, match="noise.variance"):
        RunConfig.from_dict({"noise": {"kind": "white", "variance": {"uniform": [1, 0]}}})
    # a level a galaxy cannot have is its own error, not the run's
    neg = (cfg.replace(noise={"kind": "white", "variance": {"normal": [0.01, 0.1]}})).conditions()
    given = neg.for_batch(cat, np.arange(20), np.arange(20))
    assert any(c.noise is None and "per-galaxy noise level" in c.error for c in given)
    assert any(c.noise is not None for c in given)


@pytest.mark.parametrize("noise, message", [
    ({"kind": "white", "variance": "SKY_VARR"}, r"'noise.variance': the catalogue has no column 'SKY_VARR'; "
                                                r"did you mean 'SKY_VAR'\?"),
    ({"kind": "sky", "sky": "label"}, "'noise.sky': catalogue column 'LABEL' of .* is not a numeric column"),
])
def test_a_bad_noise_column_is_refused_before_anything_is_written(tmp_path, noise, message):
    path = catalogue_with_columns(tmp_path / "cat.fits", SKY_VAR=np.full(N, 0.4), LABEL=np.array(list("abcdef")))
    cfg = _config(tmp_path, "run.zarr", catalog=path, noise={**noise, "realizations": 1})
    with pytest.raises(ConfigError, match=f"^config key {message}"):
        workflow.run(cfg, progress=False, client=object())  # never reaches the client
    assert not (tmp_path / "run.zarr").exists()


def test_sky_level_from_a_users_column(tmp_path):
    depth = np.array([2.0, 0.5, 1.0, 3.0, 1.5, 4.0])
    path = catalogue_with_columns(tmp_path / "cat.fits", my_depth=depth)
    cfg = _config(tmp_path, "unused.zarr", catalog=path, noise={"kind": "sky", "sky": "MY_DEPTH", "gain": 2.0})
    cond = cfg.conditions()
    cat = open_catalog(path)
    cond.check(cat, np.arange(N))
    given = cond.for_batch(cat, np.arange(N), np.arange(N))
    np.testing.assert_array_equal([c.noise.sky for c in given], depth)
    np.testing.assert_array_equal([c.noise.pixel_variance for c in given], depth / 2.0)


# ------------------------------------------------------------------ per-galaxy PSF files

def _psf_images(n, g1s, fwhm=0.85):
    return np.array([KolmogorovPSF(fwhm, 0.2, g1=g, g2=0.0).image(STAMP) for g in g1s[:n]])


def _write_ident_file(path, idents, images):
    hdus = [fits.PrimaryHDU()]
    for ident, img in zip(idents, images):
        hdu = fits.ImageHDU(img)
        hdu.header["IDENT"] = int(ident)
        hdus.append(hdu)
    fits.HDUList(hdus).writeto(path, overwrite=True)


@pytest.mark.parametrize("layout, message", [
    ("cube_short", "has 5 planes, but the catalogue has"),
    ("missing_ident", "no HDU with IDENT"),
    ("stray_ident", "which is not in the catalogue"),
    ("duplicate_ident", "appears in HDUs"),
    ("no_ident", "has no IDENT keyword"),
])
def test_per_galaxy_file_errors_come_before_any_work(tmp_path, layout, message):
    ids = open_catalog("bundled").ids[:N]
    images = _psf_images(N, [0.0] * N)
    path = tmp_path / "psfs.fits"
    if layout == "cube_short":
        fits.PrimaryHDU(images[:5]).writeto(path)
    elif layout == "missing_ident":
        _write_ident_file(path, ids[:5], images[:5])
    elif layout == "stray_ident":
        _write_ident_file(path, [*ids, 999999999], [*images, images[0]])
    elif layout == "duplicate_ident":
        _write_ident_file(path, [*ids, ids[0]], [*images, images[0]])
    else:
        fits.HDUList([fits.PrimaryHDU(), fits.ImageHDU(images[0])]).writeto(path)
    with pytest.raises(ConfigError, match=message):
        cfg = _config(tmp_path, "run.zarr", psf={"kind": "per_galaxy", "path": str(path), "scale": 0.2})
        workflow.run(cfg, progress=False, client=object())  # never reaches the client
    assert not (tmp_path / "run.zarr").exists()


# ------------------------------------------------------------------ the workflow

@pytest.fixture(scope="module")
def population_run(tmp_path_factory, client2):
    tmp = tmp_path_factory.mktemp("population")
    cfg = _config(tmp, "pop.zarr")
    workflow.run(cfg, client=client2, progress=False)
    return cfg


def test_noise_level_from_a_users_catalogue_column_reaches_each_galaxy(tmp_path, client2):
    # one invalid level (NaN, negative) costs only its galaxy; the others get their column's level
    sky_var = np.array([0.3, 0.9, np.nan, 2.0, -0.1, 0.6])
    path = catalogue_with_columns(tmp_path / "cat.fits", SKY_VAR=sky_var)
    cfg = _config(tmp_path, "col.zarr", catalog=path, psf={"kind": "kolmogorov", "fwhm": 0.8, "scale": 0.2},
                  noise={"kind": "white", "variance": "sky_var", "realizations": 2})
    summary = workflow.run(cfg, client=client2, progress=False)
    ds = xr.open_zarr(cfg.out)
    flags = ds.galaxy_flag.values
    bad = ~(sky_var >= 0)
    assert ((flags[bad] & workflow.GALAXY_FLAGS["NOISE_ERROR"]) != 0).all()
    assert {i for i, _ in summary.errors} >= set(ds.galaxy.values[bad].tolist())
    assert all("per-galaxy noise level" in m for i, m in summary.errors if i in ds.galaxy.values[bad])
    assert ds.attrs["per_galaxy_noise"] == ["variance"]
    sv = ds.sky_variance.values
    np.testing.assert_array_equal(sv[~bad], sky_var[~bad])
    assert np.isnan(sv[bad]).all() and np.isfinite(ds.noiseless.values[bad]).all()
    # the noise in the noisy images has each galaxy's level (n = shears x rotations x realizations x pixels)
    diff = ds.noisy.values - ds.noiseless.values[..., None, :, :]
    for k in np.flatnonzero(~bad):
        d = diff[k].ravel()
        var, err = d.var(), sky_var[k] * np.sqrt(2.0 / d.size)
        assert abs(var - sky_var[k]) < 4 * err, (k, var, sky_var[k], err)
        assert abs(d.mean()) < 4 * np.sqrt(sky_var[k] / d.size)


def test_store_records_each_galaxys_psf_and_noise(population_run):
    cfg = population_run
    ds = xr.open_zarr(cfg.out)
    cat = open_catalog("bundled")
    source = psf_source_from_config(POPULATION)
    for k in range(N):
        psf = source.psf_for(int(cat.ids[k]), cfg.seed)
        np.testing.assert_array_equal(ds.target_psf.values[k], psf.image(STAMP))
    m = shera_dask.measure(ds.target_psf.values, ds.target_psf.values)  # each PSF measured with itself
    np.testing.assert_array_equal(ds.psf_e1.values, m.e1.values)
    np.testing.assert_array_equal(ds.psf_e2.values, m.e2.values)
    np.testing.assert_array_equal(ds.psf_sigma.values, m.sigma.values)
    np.testing.assert_allclose(ds.psf_fwhm.values, 2.3548200450309493 * m.sigma.values * 0.2, rtol=1e-12)
    assert len(set(ds.psf_e1.values.round(6))) == N
    given = cfg.conditions().for_batch(cat, np.arange(N), np.arange(N))
    np.testing.assert_array_equal(ds.sky_variance.values, [c.noise.variance for c in given])
    assert ds.attrs["per_galaxy_psf"] and ds.attrs["per_galaxy_noise"] == ["variance"]
    assert "psf_sigma" not in ds.attrs and json.loads(ds.attrs["target_psf"])["kind"] == "population"


def test_population_runs_do_not_depend_on_workers_or_batches(population_run, tmp_path):
    from distributed import Client

    cfg = population_run.replace(batch_size=5, out=str(tmp_path / "one.zarr"))
    with Client(processes=False, n_workers=1, threads_per_worker=1, dashboard_address=None) as one:
        workflow.run(cfg, client=one, progress=False)
    a, b = xr.open_zarr(population_run.out), xr.open_zarr(cfg.out)
    for name in ("target_psf", "psf_e1", "psf_e2", "psf_fwhm", "sky_variance", "noiseless", "noisy", "e1_corr",
                 "e1_noisy"):
        assert np.asarray(a[name].values).tobytes() == np.asarray(b[name].values).tobytes(), name


def test_each_galaxy_is_simulated_and_measured_with_its_own_psf(tmp_path, client2):
    """PSF stamps with g1 = +-0.12 per galaxy: the raw shapes follow them, re-Gaussianization removes most of it."""
    cat = open_catalog("bundled")
    g1s = np.array([0.12, -0.12] * (N // 2))
    images = _psf_images(N, g1s)
    path = tmp_path / "psfs.fits"
    _write_ident_file(path, cat.ids[:N][::-1], images[::-1])  # HDU order differs from the catalogue's
    cfg = _config(tmp_path, "stamps.zarr", psf={"kind": "per_galaxy", "path": str(path), "scale": 0.2},
                  shears=[[0.0, 0.0]], noise={"kind": "none"})
    workflow.run(cfg, client=client2, progress=False)
    ds = xr.open_zarr(cfg.out)
    np.testing.assert_array_equal(ds.target_psf.values, images / images.sum(axis=(1, 2), keepdims=True))
    assert np.all(np.sign(ds.psf_e1.values) == np.sign(g1s))
    for k in (0, 1):  # the stored images are those of simulate() with that galaxy's own PSF
        gal = cat.galaxy(k)
        own = shera_dask.simulate(gal.image, gal.psf, StampPSF(images[k], 0.2), pixel_scale=gal.pixel_scale,
                                  target_scale=0.2, rotations=[0.0, 90.0], size=STAMP)
        stored = ds.noiseless.values[k, 0]
        np.testing.assert_allclose(stored / stored.sum(axis=(1, 2), keepdims=True),
                                   own[0] / own[0].sum(axis=(1, 2), keepdims=True), rtol=0, atol=1e-6 * own.max()
                                   / own[0].sum(axis=(1, 2)).min())
    # the 0/90 pair cancels the intrinsic shape to first order: what is left is the PSF's
    ok = (ds.flag.values[:, 0] == 0).all(axis=1) & (ds.galaxy_flag.values == 0)
    raw = ds.e1.values[:, 0].mean(axis=1)[ok]
    corrected = ds.e1_corr.values[:, 0].mean(axis=1)[ok]
    sign = np.sign(g1s[ok])
    assert ok.sum() >= 4
    assert np.all(raw * sign > 0.03)  # the PSF anisotropy shows in every raw shape
    # re-Gaussianization removes most of it (measured: 3-15% left, the most on the least resolved galaxy)
    assert np.all(np.abs(corrected) < 0.25 * np.abs(raw)) and np.abs(corrected).mean() < 0.15 * np.abs(raw).mean()


def test_psf_moments_are_measure_arrays_moments_bit_for_bit():
    # psf_moments skips the PSF correction measure_arrays would also compute; the moments must not change
    from shera_dask.measurement import measure_arrays

    images = [KolmogorovPSF(f, 0.2, g1=g, g2=-g / 2).image(n) for f, g, n in
              ((0.55, 0.03, 41), (0.9, -0.05, 33), (0.7, 0.0, 25), (1.6, 0.2, 15))]
    images += [MoffatPSF(0.8, 0.2, beta=2.5, g1=0.1, g2=0.04).image(STAMP), np.pad(np.ones((3, 5)), ((7, 8), (3, 4)))]
    for image in images:
        m = measure_arrays(image[None], image, sky_variance=0.0)
        got = workflow.psf_moments(image, 0.2)
        want = {"psf_sigma": m["sigma"][0], "psf_e1": m["e1"][0], "psf_e2": m["e2"][0],
                "psf_fwhm": m["sigma"][0] * 2.0 * np.sqrt(2.0 * np.log(2.0)) * 0.2}
        assert np.array([got[k] for k in want]).tobytes() == np.array(list(want.values())).tobytes()
    # failed moments are NaN in both: no flux, and moments that do not converge
    for bad in (np.zeros((9, 9)), np.diag([1.0, -1.0] * 4 + [1.0])):
        assert np.isnan(measure_arrays(bad[None], images[0])["sigma"][0])
        assert all(np.isnan(v) for v in workflow.psf_moments(bad, 0.2).values())


def test_a_global_psf_is_one_object_and_one_image_per_process():
    cfg = RunConfig.from_dict({"target": {"psf": {"kind": "moffat", "fwhm": 0.9, "beta": 3, "g1": 0.02, "scale": 0.2}}})
    config, conditions, jac, shared = workflow.process_setup(cfg)
    target, image, moments = shared
    cat = open_catalog("bundled")
    given = conditions.for_batch(cat, np.arange(4), np.arange(4))
    assert all(c.target is target for c in given) and conditions.shared
    assert moments["psf_e1"] > 0.03 and abs(moments["psf_e2"]) < 1e-6
    assert workflow.process_setup(cfg)[3] is shared


def test_bundled_survey_workflow_draws_lsst_hsc_like_conditions():
    from shera_dask.config import load_config

    cfg = load_config(Path(__file__).resolve().parents[1] / "workflows" / "survey.yaml")
    cat = open_catalog(cfg.catalog)
    rows = np.arange(len(cat))
    cond = cfg.conditions()
    cond.check(cat, rows)
    given = cond.for_batch(cat, rows, rows)
    fwhm = np.array([c.target.fwhm for c in given])
    assert fwhm.min() >= 0.55 and fwhm.max() <= 0.9 and fwhm.std() > 0.07
    e1 = np.array([m for m in shera_dask.measure(np.array([c.target.image(41) for c in given[:40]]),
                                                 KolmogorovPSF(0.7, 0.2).image(41)).e1.values])
    assert 0.01 < e1.std() < 0.04  # PSF distortions of a few per cent
    var = np.array([c.noise.variance for c in given])
    assert var.min() >= 0.4 and var.max() <= 0.65 and cond.noise.kind == "white"


def test_per_galaxy_cube_planes_follow_catalogue_rows_and_a_bad_plane_costs_its_galaxy(tmp_path):
    cat = open_catalog("bundled")
    g1s = np.linspace(-0.1, 0.1, len(cat))
    cube = _psf_images(len(cat), g1s)
    cube[4, 0, 0] = np.nan
    path = tmp_path / "cube.fits"
    fits.PrimaryHDU(cube).writeto(path)
    cond = (_config(tmp_path, "unused.zarr",
                                                 psf={"kind": "per_galaxy", "path": str(path), "scale": 0.2})).conditions()
    rows = np.array([2, 4, 50, 106])
    cond.check(cat, rows)
    given = cond.for_batch(cat, rows, np.arange(4))
    for row, c in zip(rows, given):
        if row == 4:
            assert c.target is None and "non-finite" in c.error
        else:
            np.testing.assert_array_equal(c.target.array, cube[row] / cube[row].sum())
    # a cube with exactly the run's galaxies (the first N rows) is read in run order too
    fits.PrimaryHDU(cube[:N]).writeto(tmp_path / "short.fits")
    short = (_config(tmp_path, "unused.zarr", psf={
        "kind": "per_galaxy", "path": str(tmp_path / "short.fits"), "scale": 0.2})).conditions()
    short.check(cat, np.arange(N))
    np.testing.assert_array_equal(short.for_batch(cat, [5], [5])[0].target.array, cube[5] / cube[5].sum())
