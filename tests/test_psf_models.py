"""The survey's own PSF models at each galaxy's position: PSFEx and Piff sources, their keys, positions,
bad inputs, and the workflow storing exactly the model's PSF at the stored position."""

from __future__ import annotations

import json
import logging
import sys
import warnings

import numpy as np
import pytest
import xarray as xr
from catalogues import catalogue_with_columns
from extras import require

from shera_dask import workflow
from shera_dask.catalog import open_catalog
from shera_dask.config import RunConfig
from shera_dask.errors import CatalogMismatch, ConfigError
from shera_dask.psf import StampPSF
from shera_dask.psfex import read_psfex
from shera_dask.streams import POSITION_STREAM

galsim = require("galsim")
import galsim.des  # noqa: E402, F811 - the submodule, on the name require() bound
import psfex_files  # noqa: E402

N = 6
STAMP = 33


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    return psfex_files.write_varying_model(tmp_path_factory.mktemp("models") / "chip.psf")


def _psfex(model, **changes):
    spec = {"kind": "psfex", "path": str(model), "x": {"uniform": [1.0, 2048.0]}, "y": {"normal": [2048.0, 900.0]},
            "scale": 0.2}
    spec.update(changes)
    return {k: v for k, v in spec.items() if v is not None}


def _config(tmp, psf, **changes):
    d = {"catalog": "bundled", "galaxies": N, "target": {"psf": psf, "stamp_size": STAMP},
         "shears": [[0.02, 0.0], [0.0, -0.02]], "rotations": [0, 90], "noise": {"kind": "none"},
         "seed": 7, "batch_size": 4, "out": str(tmp / "run.zarr")}
    for key, value in changes.items():
        if key == "wcs":
            d["target"]["wcs"] = value
        else:
            d[key] = value
    return RunConfig.from_dict(d)


# ------------------------------------------------------------------ keys and bad input

@pytest.mark.parametrize("changes, message", [
    ({"path": None}, "needs a 'path'"),
    ({"path": "/nonexistent/model.psf"}, "psfex model '/nonexistent/model.psf' not found"),
    ({"x": None}, "needs the galaxy positions x"),
    ({"y": None, "x": None}, "needs the galaxy positions x and y"),
    ({"x": {"uniform": [10, 1]}}, "'target.psf.x': uniform \\[low, high\\] needs low <= high"),
    ({"y": True}, "'target.psf.y': must be a number"),
    ({"scale": None}, "needs 'scale' \\(the image pixel scale in arcsec/pixel\\) or a target.wcs"),
    ({"scale": -0.2}, "'target.psf.scale': must be a positive number"),
    ({"postion": 3}, "'target.psf.postion': unknown key for a psfex model; allowed"),
    ({"sampling": 0.5}, "'target.psf.sampling': unknown key"),
])
def test_psfex_key_errors(model_path, changes, message):
    with pytest.raises(ConfigError, match=message):
        RunConfig.from_dict({"target": {"psf": _psfex(model_path, **changes)}})


def test_a_file_that_is_not_a_psfex_model_is_refused_before_anything_is_written(tmp_path, model_path):
    from astropy.io import fits

    fits.PrimaryHDU(np.ones((9, 9))).writeto(tmp_path / "stamp.fits")
    with fits.open(model_path) as hdul:
        hdul[1].header["POLNAXIS"] = 3
        hdul.writeto(tmp_path / "three.psf")
    for path, message in ((tmp_path / "stamp.fits", "is not a PSFEx model: HDU 1 is not a binary table"),
                          (tmp_path / "three.psf", "POLNAXIS = 3")):
        with pytest.raises(ConfigError, match=f"^config key 'target.psf.path': .*{message}"):
            workflow.run(_config(tmp_path, _psfex(path)), progress=False, client=object())
        assert not (tmp_path / "run.zarr").exists()


def test_target_wcs_replaces_the_scale(model_path):
    wcs = {"dudx": 0.2, "dudy": 0.0, "dvdx": 0.0, "dvdy": 0.2}
    with pytest.raises(ConfigError, match="'target.psf.scale': target.wcs gives the pixel geometry"):
        RunConfig.from_dict({"target": {"psf": _psfex(model_path), "wcs": wcs}})
    cfg = RunConfig.from_dict({"target": {"psf": _psfex(model_path, scale=None), "wcs": wcs}})
    assert cfg.psf_source().uses_positions


def test_positions_numbers_distributions_and_columns(tmp_path, model_path):
    """x, y: per galaxy from SeedSequence((seed, IDENT, POSITION_STREAM, 0 | 1)), or a catalogue column."""
    from shera_dask.streams import rng_for

    cat = open_catalog("bundled")
    rows = np.arange(N)
    cond = (_config(tmp_path, _psfex(model_path))).conditions()
    given = cond.for_batch(cat, rows, rows)
    xy = np.array([c.position for c in given])
    for k, ident in enumerate(cat.ids[:N]):
        assert xy[k, 0] == rng_for(7, int(ident), POSITION_STREAM, 0).uniform(1.0, 2048.0)
        assert xy[k, 1] == rng_for(7, int(ident), POSITION_STREAM, 1).normal(2048.0, 900.0)
    # a galaxy's position does not depend on its batch
    again = cond.for_batch(cat, rows[3:], rows[3:])
    np.testing.assert_array_equal([c.position for c in again], xy[3:])
    # columns, matched case-insensitively; a number
    path = catalogue_with_columns(tmp_path / "cat.fits", n=N, CHIP_X=np.linspace(10, 2000, N))
    cfg = _config(tmp_path, _psfex(model_path, x="chip_x", y=1500.0), catalog=path)
    cond = cfg.conditions()
    cat2 = open_catalog(path)
    cond.check(cat2, rows)
    given = cond.for_batch(cat2, rows, rows)
    np.testing.assert_array_equal([c.position for c in given], np.stack([np.linspace(10, 2000, N), np.full(N, 1500.0)], 1))
    model = read_psfex(model_path)
    for c in given:
        want = model.arrays_at([c.position[0]], [c.position[1]])[0]
        # the same bits whatever the other galaxies of the call (batches must not change a galaxy's PSF)
        np.testing.assert_array_equal(c.target.array, want / want.sum())
        assert c.target.scale == 0.2 and c.target.sampling == 1.0


def test_a_position_column_typo_is_refused_with_a_suggestion(tmp_path, model_path):
    path = catalogue_with_columns(tmp_path / "cat.fits", n=N, CHIP_X=np.linspace(10, 2000, N))
    cfg = _config(tmp_path, _psfex(model_path, x="CHIPX"), catalog=path)
    with pytest.raises(ConfigError, match=r"^config key 'target.psf.x': the catalogue has no column 'CHIPX'; "
                                          r"did you mean 'CHIP_X'\?"):
        workflow.run(cfg, progress=False, client=object())
    assert not (tmp_path / "run.zarr").exists()


def test_positions_outside_the_fitted_range_are_warned_about_with_the_distance(tmp_path, model_path):
    cat = open_catalog("bundled")
    cond = (_config(tmp_path, _psfex(model_path, x=2100.5, y={"uniform": [1, 4096]}))).conditions()
    with pytest.warns(UserWarning, match=r"6 of 6 galaxy positions are outside the range PSFEx fitted .*"
                                         r"\(x 1\.\.2048, y 1\.\.4096\).* by 52\.5 pixels"):
        cond.check(cat, np.arange(N))
    inside = (_config(tmp_path, _psfex(model_path))).conditions()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        inside.check(cat, np.arange(N))  # uniform over the chip: no warning


# ------------------------------------------------------------------ the workflow

def test_stored_psf_is_galsim_des_psfex_at_the_stored_position(tmp_path, model_path, client2):
    """The acceptance check: target_psf (galaxy) equals DES_PSFEx(file).getPSFArray(PositionD(x, y)), normalised,
    at the stored position_x, position_y, to <= 1e-6 of the peak (measured 3e-8: GalSim's float32)."""
    cfg = _config(tmp_path, _psfex(model_path))
    workflow.run(cfg, client=client2, progress=False)
    ds = xr.open_zarr(cfg.out)
    des = galsim.des.DES_PSFEx(model_path)
    model_size = read_psfex(model_path).shape[0]
    start = STAMP // 2 - model_size // 2
    inner = slice(start, start + model_size)
    worst = 0.0
    for k in range(N):
        theirs = des.getPSFArray(galsim.PositionD(float(ds.position_x[k]), float(ds.position_y[k]))).astype(float)
        theirs /= theirs.sum()
        stored = ds.target_psf.values[k]
        worst = max(worst, np.abs(stored[inner, inner] - theirs).max() / theirs.max())
        outside = stored.copy()
        outside[inner, inner] = 0.0
        assert np.abs(outside).max() <= 1e-15  # the model's stamp, zero-padded to the output stamp
    assert worst <= 1e-6, worst
    assert ds.position_x.dims == ("galaxy",) and len(set(ds.position_x.values)) == N
    np.testing.assert_array_equal(ds.wcs_jacobian.values, np.broadcast_to(np.diag([0.2, 0.2]), (N, 2, 2)))
    assert np.ptp(ds.psf_fwhm.values) > 0.02 and np.ptp(ds.psf_e1.values) > 0.01  # it varies across the chip
    attrs = ds.attrs
    assert json.loads(attrs["target_psf"])["kind"] == "psfex" and attrs["per_galaxy_psf"]
    assert str(POSITION_STREAM) in attrs["position_seeding"]


def test_model_and_wcs_runs_do_not_depend_on_workers_or_batches(tmp_path, model_path, client2):
    from distributed import Client

    wcs = {"dudx": 0.2, "dudy": {"normal": [0.0, 0.003]}, "dvdx": 0.001, "dvdy": {"uniform": [0.198, 0.202]}}
    a = _config(tmp_path / "a", _psfex(model_path, scale=None), wcs=wcs, noise={"kind": "white", "variance": 0.5})
    workflow.run(a, client=client2, progress=False)
    b = a.replace(batch_size=5, out=str(tmp_path / "b.zarr"))
    with Client(processes=False, n_workers=1, threads_per_worker=1, dashboard_address=None) as one:
        workflow.run(b, client=one, progress=False)
    da, db = xr.open_zarr(a.out), xr.open_zarr(b.out)
    for name in ("target_psf", "position_x", "position_y", "wcs_jacobian", "psf_e1", "noiseless", "noisy", "e1_corr",
                 "e1_noisy", "sigma_e"):
        assert np.asarray(da[name].values).tobytes() == np.asarray(db[name].values).tobytes(), name
    assert len(set(da.wcs_jacobian.values[:, 0, 1])) == N


def test_super_sampled_model_psf_on_the_pixel_grid(tmp_path):
    """PSF_SAMP = 0.5: each galaxy's PSF has the model's samples at sampling 0.5; its image on the output grid
    (what target_psf stores) is every second sample through the centre."""
    path = psfex_files.write_varying_model(tmp_path / "fine.psf", sampling=0.5, size=41)
    cond = (_config(tmp_path, _psfex(path))).conditions()
    cat = open_catalog("bundled")
    given = cond.for_batch(cat, np.arange(2), np.arange(2))
    model = read_psfex(path)
    for c in given:
        assert isinstance(c.target, StampPSF) and c.target.sampling == 0.5
        samples = model.arrays_at([c.position[0]], [c.position[1]])[0]
        want = np.zeros((STAMP, STAMP))
        want[6:27, 6:27] = samples[::2, ::2]
        np.testing.assert_allclose(c.target.image(STAMP), want / want.sum(), rtol=0, atol=1e-14)


# ------------------------------------------------------------------ Piff

def _stars(piff, wcs, profile, n, seed):
    rng = np.random.default_rng(seed)
    stars = []
    for x, y in rng.uniform(20, 1980, (n, 2)):
        star = piff.Star.makeTarget(x=x, y=y, wcs=wcs, stamp_size=25)
        image = star.image.copy()
        profile(x, y).withFlux(1e5).drawImage(image, center=galsim.PositionD(x, y))
        image.addNoise(galsim.GaussianNoise(galsim.BaseDeviate(seed * 1000 + len(stars)), sigma=1.0))
        stars.append(piff.Star(piff.StarData(image, galsim.PositionD(x, y), weight=1.0), None))
    return stars


@pytest.fixture(scope="module")
def piff_models(tmp_path_factory):
    """Piff models written by piff itself from a few stars of a known PSF (size and shape varying in x, y)."""
    piff = require("piff")
    folder = tmp_path_factory.mktemp("piff")
    wcs = galsim.JacobianWCS(0.2, 0.01, -0.005, 0.21)

    def profile(x, y):
        return galsim.Gaussian(sigma=0.33 + 0.08 * x / 2000).shear(g1=0.05 * y / 2000, g2=0.02)

    out = {}
    for name, model, n in (("gaussian", piff.Gaussian(), 20), ("pixelgrid", piff.PixelGrid(scale=0.2, size=13), 12)):
        psf = piff.SimplePSF(model, piff.Polynomial(order=1))
        psf.set_context({3: wcs})
        psf.fit(_stars(piff, wcs, profile, n, seed=len(out) + 1), logger=logging.getLogger("piff-test"))
        path = folder / f"{name}.piff"
        psf.write(str(path), logger=logging.getLogger("piff-test"))
        out[name] = str(path)
    return out


def _piff(model, **changes):
    spec = {"kind": "piff", "path": model, "x": {"uniform": [100.0, 1900.0]}, "y": {"uniform": [100.0, 1900.0]},
            "chipnum": 3}
    spec.update(changes)
    return {k: v for k, v in spec.items() if v is not None}


@pytest.mark.parametrize("name, method", [("gaussian", "auto"), ("pixelgrid", "no_pixel")])
def test_piff_psfs_are_piffs_own_drawings(tmp_path, piff_models, client2, name, method):
    """Each galaxy's PSF is piff_psf.draw(x, y, chipnum, ...) at its position: on the model's own local WCS
    (no target.wcs), centred on the stamp centre, with the method Piff gives its model."""
    piff = require("piff")
    path = piff_models[name]
    cfg = _config(tmp_path, _piff(path))
    workflow.run(cfg, client=client2, progress=False)
    ds = xr.open_zarr(cfg.out)
    psf = piff.read(path)
    assert psf.get_profile(500.0, 500.0, chipnum=3)[1] == method
    for k in range(N):
        x, y = float(ds.position_x[k]), float(ds.position_y[k])
        theirs = psf.draw(x, y, chipnum=3, stamp_size=STAMP, center=True).array
        theirs = theirs / theirs.sum()
        np.testing.assert_allclose(ds.target_psf.values[k], theirs, rtol=0, atol=1e-12 * theirs.max())
    # the pixel grid is the model's WCS: [[dudx, dudy], [dvdx, dvdy]] = [[0.2, 0.01], [-0.005, 0.21]]
    np.testing.assert_array_equal(ds.wcs_jacobian.values, np.broadcast_to([[0.2, 0.01], [-0.005, 0.21]], (N, 2, 2)))
    assert np.isfinite(ds.e1_corr.values).all()


def test_piff_key_errors(piff_models, tmp_path):
    require("piff")
    path = piff_models["gaussian"]
    for changes, message in (({"chipnum": 4}, "'target.psf.chipnum': Piff model .* has no chip 4 \\(its chips: \\[3\\]\\)"),
                             ({"chipnum": 2.5}, "'target.psf.chipnum': must be an integer or a catalogue column"),
                             ({"scale": 0.2}, "'target.psf.scale': a Piff model has its own WCS"),
                             ({"y": None}, "needs the galaxy positions y"),
                             ({"path": str(tmp_path / "none.piff")}, "piff model .* not found"),
                             ({"chip": 3}, "'target.psf.chip': unknown key for a piff model \\(did you mean 'chipnum'\\?\\)")):
        with pytest.raises(ConfigError, match=message):
            RunConfig.from_dict({"target": {"psf": _piff(path, **changes)}})
    not_piff = tmp_path / "not.piff"
    not_piff.write_bytes(b"SIMPLE  = nonsense" + b" " * 3000)
    with pytest.raises(ConfigError, match="'target.psf.path': .* is not a Piff model"):
        RunConfig.from_dict({"target": {"psf": _piff(str(not_piff))}})


def test_without_piff_the_error_names_the_extra(piff_models, monkeypatch):
    monkeypatch.setitem(sys.modules, "piff", None)  # import piff raises ImportError
    with pytest.raises(ConfigError, match=r"^config key 'target.psf': a Piff model needs the piff package .*"
                                          r"install the optional extra: pip install \"shera-dask\[piff\]\"$"):
        RunConfig.from_dict({"target": {"psf": _piff(piff_models["gaussian"])}})


# ------------------------------------------------------------------ workflows/psfex.yaml

WORKFLOWS = __import__("pathlib").Path(__file__).resolve().parents[1] / "workflows"


def test_the_workflow_model_is_what_its_script_writes(tmp_path):
    import runpy

    script = runpy.run_path(str(WORKFLOWS / "make_psfex_model.py"))
    written = read_psfex(script["main"](str(tmp_path / "again.psf")))
    committed = read_psfex(WORKFLOWS / "psfex_model.psf")
    np.testing.assert_array_equal(written.basis, committed.basis)
    assert (written.sampling, written.zero.tolist(), written.scale.tolist()) == \
        (committed.sampling, committed.zero.tolist(), committed.scale.tolist()) == (0.5, [1024.5, 2048.5], [2047.0, 4095.0])


def test_psfex_workflow_runs_and_fit_reports_m_c_and_alpha(tmp_path, client2, capsys):
    from shera_dask.cli import main
    from shera_dask.config import load_config

    cfg = load_config(WORKFLOWS / "psfex.yaml", out=str(tmp_path / "psfex.zarr"), galaxies=12, batch_size=6,
                      noise={"kind": "none"}, shears=[[0.02, 0.0], [-0.02, 0.0], [0.0, 0.02], [0.0, -0.02]])
    assert cfg.target.psf["kind"] == "psfex" and cfg.target.wcs is not None
    workflow.run(cfg, client=client2, progress=False)
    ds = xr.open_zarr(cfg.out)
    assert not (ds.galaxy_flag.values & workflow.GALAXY_FLAGS["BAND_LIMIT"]).any()  # measured <= 3.7e-8 of the flux
    np.testing.assert_array_equal(ds.wcs_jacobian.values[0], [[0.2, 0.002], [0.002, 0.2]])
    assert np.ptp(ds.psf_e1.values) > 0.03 and np.isfinite(ds.position_y.values).all()
    capsys.readouterr()
    assert main(["fit", cfg.out, "--json", "--r2-min", "0.1", "--bootstrap", "50"]) == 0
    result = json.loads(capsys.readouterr().out)
    for key in ("m1", "m2", "c1", "c2", "alpha1", "alpha2"):
        assert np.isfinite(result[key]), key


def test_piff_chip_from_a_column_and_a_bad_chip_costs_its_galaxy(tmp_path, piff_models):
    require("piff")
    path = catalogue_with_columns(tmp_path / "cat.fits", n=N, CCD=[3, 3, 4, 3, 3, 3])
    cat = open_catalog(path)
    cond = (_config(tmp_path, _piff(piff_models["gaussian"], chipnum="ccd"), catalog=path)).conditions()
    cond.check(cat, np.arange(N))
    given = cond.for_batch(cat, np.arange(N), np.arange(N))
    assert given[2].target is None and "has no chip 4" in given[2].error
    assert all(c.target is not None and c.error is None for k, c in enumerate(given) if k != 2)
    bad = _config(tmp_path, _piff(piff_models["gaussian"], chipnum="CDD"), catalog=path)
    with pytest.raises(ConfigError, match=r"^config key 'target.psf.chipnum': the catalogue has no column 'CDD'; "
                                          r"did you mean 'CCD'\?"):
        bad.check_catalog(cat, np.arange(N))
    with pytest.raises(CatalogMismatch, match=r"^the catalogue has no column 'CDD'") as raised:
        bad.conditions().check(cat, np.arange(N))  # the source's own check: the key rides along
    assert raised.value.key == "target.psf.chipnum"
