"""The Dask workflow end to end: store contents, determinism, resume after a kill, worker loss, errors.

Small runs (10 bundled galaxies, 3 shears x 2 rotations x (noiseless + 2 noisy), 33x33 stamps)
on real LocalClusters; the resume test kills a `shera-dask run` process, the worker-loss test
kills one worker process of a LocalCluster mid-run.
"""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
import yaml
from astropy.io import fits

from shera_dask import workflow
from shera_dask.cli import main as cli_main
from shera_dask.cluster import open_client
from shera_dask.config import ClusterConfig, RunConfig
from shera_dask.store import completed_mask
from shera_dask.testing import synthetic_measurements

REPO = Path(__file__).resolve().parents[2]
N_GALAXIES = 10
#: relative tolerance of the variance of the noise padding (COSMOS-correlated, ~4e4 pixels)
VAR_RTOL = 0.05
#: largest regression slope of (noise-padded - zero-padded) images on the zero-padded ones
SLOPE_MAX = 0.06          # measured |slope| <= 0.031 (padding noise); the padded sum as flux gave 0.09-0.32

BASE = {
    "catalog": "bundled",
    "galaxies": N_GALAXIES,
    "target": {"psf": {"kind": "kolmogorov", "fwhm": 0.8, "scale": 0.2}, "zeropoint": 30.0,
               "mag_offset": -0.03, "stamp_size": 33},
    "shears": [[0.02, 0.0], [0.0, -0.02], [-0.01, 0.01]],
    "rotations": [0, 90],
    "noise": {"kind": "white", "variance": 0.4, "realizations": 2},
    "seed": 5,
    "batch_size": 3,
    "cluster": {"kind": "local", "workers": 2, "dashboard": False},
}


def _config(tmp, name, **changes):
    d = json.loads(json.dumps(BASE))
    d.update(changes)
    d["out"] = str(Path(tmp) / name)
    return RunConfig.from_dict(d)


def _assert_identical_values(path_a, path_b):
    """Every variable and coordinate bit-identical (chunking and the config attribute may differ)."""
    a = xr.open_zarr(path_a)
    b = xr.open_zarr(path_b)
    assert set(a.variables) == set(b.variables)
    assert dict(a.sizes) == dict(b.sizes)
    for name in a.variables:
        va, vb = np.asarray(a[name].values), np.asarray(b[name].values)
        assert va.dtype == vb.dtype, name
        assert np.ascontiguousarray(va).tobytes() == np.ascontiguousarray(vb).tobytes(), name


@pytest.fixture(scope="module")
def reference(tmp_path_factory, client2):
    """The uninterrupted run everything else is compared with: 2 workers, batches of 3."""
    tmp = tmp_path_factory.mktemp("ref")
    cfg = _config(tmp, "ref.zarr")
    summary = workflow.run(cfg, client=client2, progress=False)
    return cfg, summary


def test_summary_and_store_query_like_a_user(reference):
    cfg, summary = reference
    assert summary.n_galaxies == N_GALAXIES and summary.n_batches == 4 and summary.n_computed == 4
    assert summary.n_images == 3 * 2 * 3
    text = str(summary)
    assert cfg.out in text and "xr.open_zarr" in text
    # the line pastes into a shell and runs: the path is a double-quoted Python string in single quotes
    line = next(ln for ln in text.splitlines() if ln.strip().startswith("open it:"))
    command = shlex.split(line.split("open it:", 1)[1])
    assert command[:2] == ["python", "-c"] and f'xr.open_zarr("{cfg.out}")' in command[2]

    ds = xr.open_zarr(cfg.out)  # consolidated metadata: nothing but xarray needed
    assert dict(ds.sizes) == {"galaxy": 10, "shear": 3, "rotation": 2, "realization": 2, "y": 33, "x": 33,
                              "psf_y": 33, "psf_x": 33, "wcs_i": 2, "wcs_j": 2}
    assert bool(ds.completed.all())
    # square pixels: each galaxy's local WCS is s I, and no position is recorded (no PSF model)
    scale = cfg.target.psf["scale"]
    assert ds.wcs_jacobian.dims == ("galaxy", "wcs_i", "wcs_j")
    np.testing.assert_array_equal(ds.wcs_jacobian.values, np.broadcast_to([[scale, 0.0], [0.0, scale]], (10, 2, 2)))
    assert "position_x" not in ds
    from shera_dask.catalog import open_catalog

    cat = open_catalog("bundled")
    np.testing.assert_array_equal(ds.galaxy, cat.ids[:N_GALAXIES])
    np.testing.assert_array_equal(ds.mag, cat.table["mag"][:N_GALAXIES])
    # select a shear by its components and a rotation by its angle
    s = int(ds.shear[((ds.g1 == 0.0) & (ds.g2 == -0.02)).values].item())
    sub = ds.sel(shear=s, rotation=90.0)
    assert sub.e1.dims == ("galaxy",) and sub.e1_noisy.dims == ("galaxy", "realization")
    assert sub.noiseless.shape == (10, 33, 33) and sub.noisy.sel(realization=1).shape == (10, 33, 33)
    one = ds.sel(galaxy=int(cat.ids[4]))
    assert one.e1_corr.shape == (3, 2) and np.isfinite(float(one.r_half))
    # root attributes: the configuration, versions, seed, PSF moments
    assert json.loads(ds.attrs["config"]) == cfg.to_dict()
    assert ds.attrs["seed"] == 5 and "numpy" in ds.attrs["versions"]
    assert ds.attrs["psf_sigma"] > 0 and abs(ds.attrs["psf_e1"]) < 1e-6
    # what each galaxy was given: the one global PSF, its moments, the noise level
    np.testing.assert_array_equal(ds.target_psf.values, np.broadcast_to(cfg.target_psf().image(33), (10, 33, 33)))
    np.testing.assert_array_equal(ds.psf_sigma.values, np.full(10, ds.attrs["psf_sigma"]))
    np.testing.assert_array_equal(ds.sky_variance.values, np.full(10, cfg.noise_config().pixel_variance))
    # flags are consistent with the per-image diagnostics they summarise
    flags = ds.galaxy_flag.values
    edge = (ds.edge_ratio.max(("shear", "rotation")) > 0.01).values
    np.testing.assert_array_equal((flags & workflow.GALAXY_FLAGS["EDGE"]) > 0, edge)
    too_small = ds.ideal_size.values > 33
    np.testing.assert_array_equal((flags & workflow.GALAXY_FLAGS["STAMP_TOO_SMALL"]) > 0, too_small)


def test_images_flux_noise_and_measurements(reference):
    """Values checked against independent recomputation, not against themselves."""
    from shera_dask.measurement import measure_arrays
    from shera_dask.streams import rng_for

    cfg, _ = reference
    ds = xr.open_zarr(cfg.out).load()
    ok = ds.galaxy_flag.values == 0
    assert ok.sum() >= 5  # 3 of the 10 need stamps larger than 33 px (STAMP_TOO_SMALL)
    # total counts from the catalogue magnitude (kernel conserves flux: area-preserving shear)
    expected = 10 ** (-0.4 * (ds.mag.values - 0.03 - 30.0))
    np.testing.assert_allclose(ds.counts.values[ok], expected[ok], rtol=1e-12)
    # the stored images are the kernel's, scaled so the whole (untruncated) image holds `counts`
    from shera_dask.catalog import open_catalog
    from shera_dask.kernel import jacobians, reconvolve

    g = 4
    gal = open_catalog("bundled").galaxy(g)
    rec = reconvolve(gal.image, gal.psf, cfg.target_psf(), jacobians(BASE["shears"], BASE["rotations"]),
                     pixel_scale=gal.pixel_scale, size=33)
    np.testing.assert_allclose(rec.total_flux * expected[g] / rec.input_flux, expected[g], rtol=1e-9)
    np.testing.assert_allclose(ds.noiseless.values[g], rec.images * expected[g] / rec.input_flux,
                               rtol=1e-6, atol=1e-6 * float(np.abs(ds.noiseless.values[g]).max()))
    sums = ds.noiseless.astype(float).sum(("y", "x")).values
    assert np.all(sums[ok] < expected[ok, None, None] * 1.001)      # a stamp holds at most the total
    np.testing.assert_allclose(sums[ok], expected[ok, None, None] * np.ones((1, 3, 2)), rtol=0.02)
    # noisy = noiseless + sigma * N(0,1) from SeedSequence((seed, ident, variant, realization))
    g, s, r, n = 7, 2, 1, 1
    ident = int(ds.galaxy[g])
    noise = np.sqrt(0.4) * rng_for(5, ident, s * 2 + r, n).standard_normal((33, 33))
    expect = (ds.noiseless.values[g, s, r].astype(np.float64) + noise).astype(np.float32)
    np.testing.assert_array_equal(ds.noisy.values[g, s, r, n], expect)
    resid = (ds.noisy - ds.noiseless).values[ok]
    assert abs(resid.var() / 0.4 - 1) < 0.03  # 10^5 pixels: 1-sigma is 0.45%
    # the stored measurements are those of the stored images (measured as one stack per galaxy,
    # noiseless and noisy together, like the workflow does)
    psf = cfg.target_psf().image(33)
    stack = np.concatenate([ds.noiseless.values[3][:, :, None], ds.noisy.values[3]], axis=2)
    m = measure_arrays(stack.astype(np.float64), psf, sky_variance=0.4)
    for key in ("e1", "e2", "e1_corr", "R2", "sigma_e", "flag"):
        np.testing.assert_array_equal(m[key][:, :, 0], ds[key].values[3])
        np.testing.assert_array_equal(m[key][:, :, 1:], ds[f"{key}_noisy"].values[3])
    # shear response: the orig/rot-averaged change of e1_corr between g1 = +0.02 and g1 = -0.01 equals
    # the shear-composition law applied to the galaxy's own e_corr at zero shear (kernel images at
    # g = 0, measured): within 3% for the well-resolved galaxies (R2 > 0.3; measured 0.986-1.019;
    # REGAUSS's own bias grows below)
    from shera_dask.measurement.corrections import shear_compose

    de1 = (ds.e1_corr.sel(shear=0) - ds.e1_corr.sel(shear=2)).mean("rotation").values
    resolved = np.flatnonzero(ok & (ds.R2.min(("shear", "rotation")).values > 0.3))
    assert len(resolved) >= 2      # galaxies 0 and 9
    ratios = []
    for g in resolved:
        gal = open_catalog("bundled").galaxy(int(g))
        zero = reconvolve(gal.image, gal.psf, cfg.target_psf(), jacobians([(0.0, 0.0)], BASE["rotations"]),
                          pixel_scale=gal.pixel_scale, size=33)
        m0 = measure_arrays(zero.images[0], psf)
        pred = []
        for s in (0, 2):
            gg = np.array(BASE["shears"][s])
            dist = 2 * gg / (1 + gg @ gg)             # the distortion of a shear g
            pred.append(shear_compose(m0["e1_corr"], m0["e2_corr"], dist[0], dist[1])[0])
        ratios.append(de1[g] / np.mean(pred[0] - pred[1]))
    np.testing.assert_allclose(ratios, 1.0, atol=0.03)


def test_store_attributes_and_kernel_diagnostics(reference):
    """Root attributes galaxy_flag_bits, measurement_sky_variance, target_psf and the per-image
    band_limit_excess hold what they name."""
    from shera_dask.catalog import open_catalog
    from shera_dask.kernel import jacobians, reconvolve

    cfg, _ = reference
    ds = xr.open_zarr(cfg.out)
    assert json.loads(ds.attrs["galaxy_flag_bits"]) == workflow.GALAXY_FLAGS
    assert ds.attrs["measurement_sky_variance"] == pytest.approx(0.4, rel=1e-15)  # white noise, variance 0.4
    assert json.loads(ds.attrs["target_psf"]) == json.loads(json.dumps(cfg.target_psf().describe(), default=str))
    described = json.loads(ds.attrs["target_psf"])
    assert "kolmogorov" in json.dumps(described).lower() and described.get("fwhm") == pytest.approx(0.8)
    cat = open_catalog("bundled")
    for g in (0, 4):
        gal = cat.galaxy(g)
        rec = reconvolve(gal.image, gal.psf, cfg.target_psf(), jacobians(BASE["shears"], BASE["rotations"]),
                         pixel_scale=gal.pixel_scale, size=33)
        np.testing.assert_allclose(ds.band_limit_excess.values[g], rec.band_limit_excess, rtol=1e-12, atol=0)
    # sersic_n (docs/interfaces.md): the bundled catalogue's Sersic fits cover 100533 only, so the
    # first 10 galaxies (cosmos26) are NaN; test_sersic_index_... checks the values by IDENT
    assert ds.sersic_n.dims == ("galaxy",) and np.isnan(ds.sersic_n.values).all()


def test_deterministic_for_1_worker_and_another_batch_size(reference, tmp_path):
    cfg_ref, _ = reference
    cfg = _config(tmp_path, "one.zarr", batch_size=4)
    with open_client(ClusterConfig(workers=1, dashboard=False), quiet=True) as client:
        assert len(client.scheduler_info()["workers"]) == 1
        summary = workflow.run(cfg, client=client, progress=False)
    assert summary.n_batches == 3
    ds = xr.open_zarr(cfg.out)
    assert ds.noiseless.encoding["chunks"][0] == 4
    _assert_identical_values(cfg_ref.out, cfg.out)


def test_paired_noise_is_deterministic_whatever_the_batches_and_shared_by_the_shear_sets(tmp_path, client2):
    """noise.paired (run --paired-noise): bit-identical for batches of 3 on 2 workers and of 4 on 1 worker; the
    noise added to each (galaxy, rotation, realisation) is the same in every shear set; the store says how the
    noise was seeded."""
    from shera_dask.cli import build_parser
    from shera_dask.commands.run import config_from_args

    args = build_parser().parse_args(["run", "--paired-noise", "--out", str(tmp_path / "x.zarr")])
    assert config_from_args(args).noise_config().paired is True
    assert config_from_args(build_parser().parse_args(["run"])).noise_config().paired is False
    noise = {**BASE["noise"], "paired": True}
    a = _config(tmp_path, "pa.zarr", galaxies=4, noise=noise)
    workflow.run(a, client=client2, progress=False)
    b = _config(tmp_path, "pb.zarr", galaxies=4, noise=noise, batch_size=4)
    with open_client(ClusterConfig(workers=1, dashboard=False), quiet=True) as client:
        workflow.run(b, client=client, progress=False)
    _assert_identical_values(a.out, b.out)
    ds = xr.open_zarr(a.out)
    assert "for every shear (noise.paired)" in ds.attrs["noise_seeding"]
    field = (ds.noisy.astype(np.float64) - ds.noiseless.astype(np.float64)).values
    np.testing.assert_allclose(field, np.broadcast_to(field[:, :1], field.shape), rtol=0, atol=2e-6)


def _completed(path):
    try:
        return completed_mask(path)
    except Exception:  # store still being created
        return None


def _gate_env(gate, run_first):
    """Environment under which a run computes its first ``run_first`` batches and holds the others
    until ``gate / "open"`` exists (tests/workflow/batch_gate/sitecustomize.py)."""
    gate.mkdir()
    gate_hook = REPO / "tests" / "workflow" / "batch_gate"
    path = os.pathsep.join([str(gate_hook), str(REPO), os.environ.get("PYTHONPATH", "")])
    return {"PYTHONPATH": path, "SHERA_TEST_GATE": str(gate), "SHERA_TEST_GATE_RUN": str(run_first)}


def _wait_for(predicate, what, timeout=300.0):
    """Block until ``predicate()`` (an event in the store), polling; fail with ``what`` after timeout."""
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def test_resume_after_killing_the_process(reference, tmp_path):
    """Kill a `shera-dask run` once two batches are complete (the others are held, so the kill lands
    mid-run by construction), then resume it from the store alone."""
    cfg_ref, _ = reference
    out = tmp_path / "resume.zarr"
    d = json.loads(json.dumps(BASE))
    d.update(batch_size=1, out=str(out), cluster={"kind": "local", "workers": 1, "dashboard": False})
    conf = tmp_path / "run.yaml"
    conf.write_text(yaml.safe_dump(d))
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    held = {**os.environ, **_gate_env(tmp_path / "gate", run_first=2)}
    cmd = [sys.executable, "-m", "shera_dask", "run", str(conf), "--quiet"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=held, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        def two_done():
            assert proc.poll() is None, "the run ended before its batches were held"
            done = _completed(out)
            return done is not None and done.sum() >= 2
        _wait_for(two_done, "two completed batches")
        os.killpg(proc.pid, signal.SIGKILL)  # the run and its worker processes
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    done = completed_mask(out)
    k = int(done.sum())
    assert k == 2   # the held batches never completed
    finished = [i for i in range(N_GALAXIES) if done[i]]
    chunk = {i: out / "noiseless" / "c" / str(i) / "0" / "0" / "0" / "0" for i in finished}
    mtimes = {i: p.stat().st_mtime_ns for i, p in chunk.items()}

    # no configuration file: the one recorded in the store is resumed
    again = subprocess.run([sys.executable, "-m", "shera_dask", "run", "--out", str(out), "--resume", "--quiet"],
                           cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert f"({N_GALAXIES - k} batches computed, {k} already complete)" in again.stdout
    assert {i: p.stat().st_mtime_ns for i, p in chunk.items()} == mtimes  # finished batches untouched
    _assert_identical_values(cfg_ref.out, out)


def test_worker_loss_mid_run(reference, tmp_path, monkeypatch):
    """Kill a worker once one batch is complete, while both workers hold later batches (so the loss
    lands mid-run, on a running task, by construction); the run completes bit-identically."""
    cfg_ref, _ = reference
    cfg = _config(tmp_path, "loss.zarr", batch_size=1)
    gate = tmp_path / "gate"
    for key, value in _gate_env(gate, run_first=1).items():
        monkeypatch.setenv(key, value)   # inherited by the worker processes started below
    result, killed = {}, {}

    with open_client(ClusterConfig(workers=2, dashboard=False), quiet=True) as client:
        def target():
            try:
                result["summary"] = workflow.run(cfg, client=client, progress=False)
            except BaseException as exc:  # noqa: BLE001 - re-raised below
                result["error"] = exc

        thread = threading.Thread(target=target)
        thread.start()
        try:
            def one_done():
                assert thread.is_alive(), f"the run ended before its batches were held: {result}"
                done = _completed(cfg.out)
                return done is not None and done.sum() >= 1
            _wait_for(one_done, "a completed batch")
            # both workers are now inside a held batch
            _wait_for(lambda: sum(len(v) for v in client.processing().values()) >= 2, "two running batches")
            pids = client.run(os.getpid)
            victim = sorted(pids.values())[0]
            killed["at"] = int(completed_mask(cfg.out).sum())
            os.kill(victim, signal.SIGKILL)  # one worker process of our own LocalCluster
        finally:
            (gate / "open").touch()
            thread.join(timeout=300)
    assert "error" not in result, result.get("error")
    assert killed["at"] == 1
    assert result["summary"].n_galaxies == N_GALAXIES
    assert completed_mask(cfg.out).all()
    _assert_identical_values(cfg_ref.out, cfg.out)


def _broken_catalog(tmp_path, spoil=None):
    """A 3-galaxy RealGalaxyCatalog whose second stamp has a NaN pixel (or is ``spoil(stamp)``)."""
    from astropy.io import fits

    from shera_dask.catalog import bundled_path

    src = bundled_path("cosmos")
    table = fits.getdata(src / "real_galaxy_catalog_26_extension_example.fits")[:3]
    with fits.open(src / "real_galaxy_images_extension.fits") as hdul:
        images = [np.array(hdul[i].data, dtype=np.float32) for i in range(3)]
    if spoil is None:
        images[1][images[1].shape[0] // 2, 3] = np.nan
    else:
        images[1] = spoil(images[1])
    fits.HDUList([fits.PrimaryHDU(images[0])] + [fits.ImageHDU(im) for im in images[1:]]).writeto(
        tmp_path / "real_galaxy_images_extension.fits")
    with fits.open(src / "real_galaxy_PSF_images_extension.fits") as hdul:
        psfs = [np.array(hdul[i].data) for i in range(3)]
    fits.HDUList([fits.PrimaryHDU(psfs[0])] + [fits.ImageHDU(p) for p in psfs[1:]]).writeto(
        tmp_path / "real_galaxy_PSF_images_extension.fits")
    fits.BinTableHDU(table).writeto(tmp_path / "cat.fits")
    return tmp_path / "cat.fits"


def test_bad_stamp_is_flagged_and_the_run_goes_on(client2, tmp_path):
    cat = _broken_catalog(tmp_path)
    cfg = _config(tmp_path, "bad.zarr", catalog=str(cat), galaxies=None)
    summary = workflow.run(cfg, client=client2, progress=False)
    ds = xr.open_zarr(cfg.out)
    flags = ds.galaxy_flag.values
    assert flags[1] == workflow.GALAXY_FLAGS["INPUT_ERROR"]
    assert (flags[[0, 2]] & workflow.GALAXY_FLAGS["INPUT_ERROR"]).sum() == 0
    assert np.isnan(ds.noiseless[1]).all() and (ds.flag[1] == workflow.NOT_SIMULATED).all()
    assert np.isfinite(ds.e1[[0, 2]]).all() and bool(ds.completed.all())
    assert summary.flag_counts["INPUT_ERROR"] == 1
    assert len(summary.errors) == 1
    ident, message = summary.errors[0]
    assert ident == int(ds.galaxy[1]) and "non-finite" in message


def test_stamp_without_flux_and_band_limit_violations_are_flagged(client2, tmp_path):
    """A stamp with negative total flux gets NO_FLUX (not simulated, the others are); a target PSF
    sharper than the run allows gets BAND_LIMIT on every simulated galaxy, with the excess stored."""
    cat = _broken_catalog(tmp_path, spoil=lambda im: -np.abs(im))
    cfg = _config(tmp_path, "noflux.zarr", catalog=str(cat), galaxies=None)
    workflow.run(cfg, client=client2, progress=False)
    ds = xr.open_zarr(cfg.out)
    flags = ds.galaxy_flag.values
    assert flags[1] & workflow.GALAXY_FLAGS["NO_FLUX"] and not (flags[[0, 2]] & workflow.GALAXY_FLAGS["NO_FLUX"]).any()
    assert np.isnan(ds.noiseless[1]).all() and (ds.flag[1] == workflow.NOT_SIMULATED).all()
    assert np.isfinite(ds.e1[[0, 2]]).all()
    assert not (flags & workflow.GALAXY_FLAGS["BAND_LIMIT"]).any()
    sharp = _config(tmp_path, "sharp.zarr", catalog=str(cat), galaxies=None,
                    target={**BASE["target"], "psf": {"kind": "gaussian", "fwhm": 0.12, "scale": 0.2}})
    workflow.run(sharp, client=client2, progress=False)
    ds = xr.open_zarr(sharp.out)
    flags = ds.galaxy_flag.values
    bad = (flags & workflow.GALAXY_FLAGS["BAND_LIMIT"]) > 0
    assert bad[[0, 2]].all(), flags
    assert (ds.band_limit_excess.max(("shear", "rotation")).values[[0, 2]] > 0).all()


@pytest.mark.parametrize("noise", [{"kind": "poisson", "sky": 40.0, "gain": 2.0, "dark_variance": 1.5},
                                   {"kind": "sky", "sky": 40.0, "gain": 2.0, "dark_variance": 1.5}])
def test_poisson_and_sky_noise_in_a_run(client2, tmp_path, noise):
    """The run's noisy images: Poisson (object + sky photons, gain, dark) or sky-only Gaussian noise,
    with the per-pixel variance the model gives, (I + sky)/gain + dark or sky/gain + dark."""
    cfg = _config(tmp_path, "n.zarr", galaxies=6, noise={**noise, "realizations": 2})
    workflow.run(cfg, client=client2, progress=False)
    ds = xr.open_zarr(cfg.out).load()
    ok = ds.galaxy_flag.values == 0
    assert ok.sum() >= 3
    clean = ds.noiseless.values[ok].astype(np.float64)[:, :, :, None]
    resid = ds.noisy.values[ok].astype(np.float64) - clean
    obj = np.clip(clean, 0, None) if noise["kind"] == "poisson" else 0.0
    model = (obj + noise["sky"]) / noise["gain"] + noise["dark_variance"]
    z = resid ** 2 / model                                   # mean 1, variance ~2 per pixel
    assert abs(z.mean() - 1) < 4 * np.sqrt(2 / z.size), z.mean()
    assert abs(resid.mean()) < 4 * np.sqrt(np.mean(model) / resid.size)
    # the measurement used the run's noise level for sigma_e (sky-only level, as documented)
    assert ds.attrs["measurement_sky_variance"] == pytest.approx(noise["sky"] / noise["gain"] + noise["dark_variance"])


def test_resume_with_another_configuration_is_refused(reference):
    cfg, _ = reference
    from shera_dask.errors import ConfigError

    with pytest.raises(ConfigError, match="seed"):
        workflow.run(cfg.replace(seed=6), resume=True, progress=False)


def _cli(argv, capsys):
    rc = cli_main(argv)
    captured = capsys.readouterr()
    return rc, captured.err.strip()


def test_cli_errors_are_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("batch_size: 0\n")
    rc, err = _cli(["run", str(bad), "--out", str(tmp_path / "x.zarr")], capsys)
    assert rc == 2 and len(err.splitlines()) == 1 and "batch_size" in err

    full = tmp_path / "full"
    full.mkdir()
    (full / "file").write_text("x")
    rc, err = _cli(["run", "--out", str(full), "--galaxies", "1"], capsys)
    # a folder that is not a store is never resumed or replaced: no flag is suggested that would be refused
    assert rc == 2 and len(err.splitlines()) == 1 and "choose another --out" in err and "--overwrite" not in err

    conf = tmp_path / "far.yaml"
    conf.write_text(yaml.safe_dump({"galaxies": 1, "cluster": {"kind": "tcp://127.0.0.1:9", "connect_timeout": 1}}))
    rc, err = _cli(["run", str(conf), "--out", str(tmp_path / "far.zarr"), "--quiet"], capsys)
    assert rc == 2 and len(err.splitlines()) == 1 and "cannot reach scheduler" in err


def test_run_parser_defaults():
    from shera_dask.cli import build_parser

    args = build_parser().parse_args(["run"])
    assert args.config is None and args.out is None and not args.resume and args.func is not None


def test_run_job_flags_override_the_cluster_section():
    """--jobs / --min-jobs --max-jobs replace the YAML's job settings (fixed and adaptive exclude each other)."""
    from shera_dask.cli import build_parser
    from shera_dask.commands.run import config_from_args

    parse = build_parser().parse_args
    slurm = str(REPO / "workflows" / "slurm.yaml")
    assert config_from_args(parse(["run", slurm])).cluster["jobs"] == 4
    adaptive = config_from_args(parse(["run", slurm, "--min-jobs", "1", "--max-jobs", "6"])).cluster_config()
    assert (adaptive.jobs, adaptive.min_jobs, adaptive.max_jobs) == (None, 1, 6)
    fixed = config_from_args(parse(["run", "--cluster", "pbs", "--jobs", "3"])).cluster_config()
    assert (fixed.kind, fixed.jobs, fixed.min_jobs) == ("pbs", 3, None)
    with pytest.raises(SystemExit):  # argparse: not both
        parse(["run", "--jobs", "2", "--min-jobs", "1"])


def test_whitening_below_the_propagated_noise_is_flagged(client2, tmp_path):
    # the COSMOS noise propagated to the target grid has ~1.8e-3 counts^2 per pixel for these
    # galaxies; asking for white noise of 1e-6 cannot be met: flagged, run completes
    cfg = _config(tmp_path, "white.zarr", galaxies=2, batch_size=2,
                  noise={"kind": "white", "variance": 1e-6, "whiten": True, "realizations": 1})
    summary = workflow.run(cfg, client=client2, progress=False)
    ds = xr.open_zarr(cfg.out)
    assert ((ds.galaxy_flag.values & workflow.GALAXY_FLAGS["NOISE_ERROR"]) > 0).all()
    assert np.isfinite(ds.e1.values).all() and bool(ds.completed.all())
    assert summary.flag_counts["NOISE_ERROR"] == 2


def test_propagated_cosmos_noise_is_stored_per_galaxy_and_variant(client2, tmp_path):
    """noise.propagate: the summary of the COSMOS noise carried through the kernel, per (galaxy, shear, rotation),
    equal to noise_summary(propagated_noise_power(...)) computed here for each galaxy; NaN without it."""
    from shera_dask import kernel
    from shera_dask import noise as N
    from shera_dask.catalog import open_catalog

    cfg = _config(tmp_path, "prop.zarr", galaxies=3, batch_size=2,
                  noise={"kind": "white", "variance": 0.4, "realizations": 1, "propagate": True})
    workflow.run(cfg, client=client2, progress=False)
    ds = xr.open_zarr(cfg.out)
    assert ds.propagated_noise_variance.dims == ("galaxy", "shear", "rotation")
    cat = open_catalog("bundled")
    target = cfg.target_psf()
    jac = kernel.jacobians(np.asarray(cfg.shears, float), np.asarray(cfg.rotations, float))
    for i in range(3):
        gal = cat.galaxy(int(ds.catalog_index[i]))
        scale = float(ds.counts[i]) / gal.image.sum()
        T, qx, qy, _ = kernel.transfer_function(gal.psf, target, jac, pixel_scale=gal.pixel_scale,
                                                size=cfg.target.stamp_size)
        power = N.propagated_noise_power(N.cosmos_correlation(float(gal.noise_variance)), T, qx, qy,
                                         flux_scale=scale)
        expect = N.noise_summary(power)
        np.testing.assert_allclose(ds.propagated_noise_variance[i].values, expect["noise_variance"], rtol=1e-10)
        np.testing.assert_allclose(ds.propagated_noise_power_max[i].values, expect["noise_power_max"], rtol=1e-10)
        assert (ds.propagated_noise_variance[i].values > 0).all()
    # the noisy images are unchanged by storing the summary (same seeds, white noise on top)
    plain = _config(tmp_path, "plain.zarr", galaxies=3, batch_size=2,
                    noise={"kind": "white", "variance": 0.4, "realizations": 1})
    workflow.run(plain, client=client2, progress=False)
    other = xr.open_zarr(plain.out)
    np.testing.assert_array_equal(other.noisy.values, ds.noisy.values)
    assert np.isnan(other.propagated_noise_variance.values).all()


def test_symmetrized_noise_is_stored_applied_and_flagged(client2, tmp_path):
    """noise.symmetrize: the stored symmetrized variance is that of symmetrized_power of the propagated
    power computed here; the noisy images are the noiseless ones + symmetrizing_noise from the variant's
    stream; a variance below the symmetrized noise is flagged and the run completes."""
    from shera_dask import kernel
    from shera_dask import noise as N
    from shera_dask.catalog import open_catalog
    from shera_dask.streams import rng_for, variant_index

    cfg = _config(tmp_path, "sym.zarr", galaxies=2, batch_size=2,
                  noise={"kind": "white", "variance": 0.4, "realizations": 1, "symmetrize": 4})
    workflow.run(cfg, client=client2, progress=False)
    ds = xr.open_zarr(cfg.out)
    assert (ds.galaxy_flag.values == 0).all()
    cat = open_catalog("bundled")
    target = cfg.target_psf()
    jac = kernel.jacobians(np.asarray(cfg.shears, float), np.asarray(cfg.rotations, float))
    R = len(cfg.rotations)
    for i in range(2):
        gal = cat.galaxy(int(ds.catalog_index[i]))
        T, qx, qy, _ = kernel.transfer_function(gal.psf, target, jac, pixel_scale=gal.pixel_scale,
                                                size=cfg.target.stamp_size)
        power = N.propagated_noise_power(N.cosmos_correlation(float(gal.noise_variance)), T, qx, qy,
                                         flux_scale=float(ds.counts[i]) / gal.image.sum())
        v_sym = N.noise_summary(N.symmetrized_power(power, 4))["noise_variance"]
        np.testing.assert_allclose(ds.symmetrized_noise_variance[i].values, v_sym, rtol=1e-10)
        assert (v_sym > ds.propagated_noise_variance[i].values).all()
        s, r = 1, 1
        rng = rng_for(cfg.seed, int(ds.galaxy[i]), variant_index(s, r, R), 0)
        expect = (ds.noiseless[i, s, r].values.astype(np.float64)
                  + N.symmetrizing_noise(power[s, r], 4, 0.4, rng)).astype(np.float32)
        np.testing.assert_array_equal(ds.noisy[i, s, r, 0].values, expect)
    low = _config(tmp_path, "symlow.zarr", galaxies=2, batch_size=2,
                  noise={"kind": "white", "variance": 1e-6, "realizations": 1, "symmetrize": 4,
                         "on_shortfall": "flag"})
    summary = workflow.run(low, client=client2, progress=False)
    low_ds = xr.open_zarr(low.out)
    assert ((low_ds.galaxy_flag.values & workflow.GALAXY_FLAGS["NOISE_ERROR"]) > 0).all()
    assert np.isfinite(low_ds.e1.values).all() and bool(low_ds.completed.all())
    assert summary.flag_counts["NOISE_ERROR"] == 2


def test_run_summary_shows_psf_leakage_only_with_varying_psfs():
    from shera_dask import calibration as cal

    leaky = synthetic_measurements(400, alpha=(0.08, -0.05), psf_e=0.03, seed=1)
    res = cal.fit_shear_bias(leaky, n_bootstrap=50)
    text = workflow.calibration_table(res)
    assert f"alpha1 = {float(res['alpha1']):+.3e}" in text and "m1 = " in text
    plain = workflow.calibration_table(cal.fit_shear_bias(leaky.drop_vars(["psf_e1", "psf_e2"]), n_bootstrap=50))
    assert "alpha" not in plain and "m2 = " in plain


def test_run_rows_repeat_and_limit():
    rows = workflow.run_rows(RunConfig.from_dict({"repeat": 3, "galaxies": 250}), 107)
    np.testing.assert_array_equal(rows, np.arange(250) % 107)
    with pytest.raises(workflow.TooManyGalaxies, match="ask for at most 107"):   # not quietly 107
        workflow.run_rows(RunConfig.from_dict({"galaxies": 500}), 107)
    assert len(workflow.run_rows(RunConfig(), 107)) == 107


@pytest.mark.skipif(not sys.platform.startswith("linux") or __import__("platform").libc_ver()[0] != "glibc",
                    reason="mallopt is glibc's")
def test_workers_tune_glibc_malloc():
    """Batches set glibc's trim and mmap thresholds (dask's MALLOC_TRIM_THRESHOLD_ makes every array an mmap)."""
    script = ("from shera_dask import workflow; print(workflow.tune_malloc())")
    env = dict(os.environ, MALLOC_TRIM_THRESHOLD_="65536")
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"


def _warm_state():
    import sys as _sys

    from shera_dask.workflow import batch
    return (batch.process_setup.cache_info().misses, batch.cached_catalog.cache_info().currsize,
            "shera_dask.measurement.hsm" in _sys.modules)


def test_warm_up_runs_a_galaxy_on_every_worker(client2, tmp_path):
    """warm_up leaves every worker with the run's set-up, its catalogue open and the kernels loaded."""
    cfg = _config(tmp_path, "warm.zarr", shears=[[0.01, 0.0]], seed=6)  # a set-up no other test made
    before = client2.run(_warm_state)
    workflow.warm_up(client2, cfg.to_json())
    after = client2.run(_warm_state)
    assert len(after) == 2
    for worker, (n_setup, n_catalogs, moments_loaded) in after.items():
        assert n_setup == before[worker][0] + 1 and n_catalogs >= 1 and moments_loaded


def test_summary_time_is_the_sum_of_its_phases_and_names_the_progress_bars(reference):
    """The progress bar times the batches alone; the summary's total adds planning, the cluster's start
    and warm-up, finalizing and calibrating, and says each."""
    _, summary = reference
    t = summary.timings
    assert set(t) == {"plan", "start", "compute", "finalize", "calibration"} and min(t.values()) >= 0
    assert sum(t.values()) == pytest.approx(summary.seconds, rel=1e-9)
    (line,) = [line for line in str(summary).splitlines() if line.startswith("  time: ")]
    assert f"{t['compute']:.1f} s computing the batches (the progress bar's time)" in line
    assert f"{t['start']:.1f} s starting the cluster and warming up its workers" in line


def test_a_cold_compilation_cache_is_told_and_said_when_the_workers_warm_up(tmp_path, monkeypatch, capsys, client):
    """A module with a cache=True numba function: not cached until it has run once; while the
    compiled code is not cached the cluster's start says that the workers compile it."""
    import contextlib
    import importlib

    (tmp_path / "cold_kernel_mod.py").write_text(
        "from numba import njit\n\n@njit(cache=True)\ndef twice(x):\n    return 2 * x\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    module = importlib.import_module("cold_kernel_mod")
    monkeypatch.setattr(workflow.runtime, "COMPILED_MODULES", ("cold_kernel_mod",))
    assert workflow.compiled_code_cached() is False
    # the warm-up that would compile it: the line comes first
    monkeypatch.setattr(workflow.runtime, "_open_client", lambda config, quiet: contextlib.nullcontext(client))
    monkeypatch.setattr(workflow.runtime, "warm_up", lambda client, config: None)
    cfg = _config(tmp_path, "unused.zarr")
    started = workflow.ClusterInBackground(cfg, False)
    started.client()
    started.close()
    assert capsys.readouterr().err.splitlines() == [
        "shera-dask: compiling the measurement kernels on the workers (first run after an install or update "
        "only, ~30 s)..."]
    assert module.twice(2) == 4                      # compiled and written to the cache
    assert workflow.compiled_code_cached() is True
    started = workflow.ClusterInBackground(cfg, False)
    started.client()
    started.close()
    assert capsys.readouterr().err == ""             # cached: nothing to say


@pytest.mark.parametrize("images", ["noiseless", "none"])
def test_store_images_choice_drops_only_images(reference, client2, tmp_path, images):
    """store.images: the chosen image arrays are left out; every other variable equals the full run's."""
    cfg_ref, _ = reference
    cfg = _config(tmp_path, f"{images}.zarr", store={"images": images})
    workflow.run(cfg, client=client2, progress=False)
    full, part = xr.open_zarr(cfg_ref.out), xr.open_zarr(cfg.out)
    dropped = {"noisy"} if images == "noiseless" else {"noisy", "noiseless"}
    assert set(full.variables) - set(part.variables) == dropped
    assert set(part.variables) <= set(full.variables)
    for name in part.variables:
        assert np.asarray(part[name].values).tobytes() == np.asarray(full[name].values).tobytes(), name


def _kernel_inputs(monkeypatch):
    """Record the input stamp of every kernel.reconvolve call of the batch task (patched where it looks it up)."""
    from shera_dask.workflow import batch

    seen, real = [], batch.reconvolve

    def recording(image, *args, **kwargs):
        seen.append(np.array(image, dtype=np.float64))
        return real(image, *args, **kwargs)

    monkeypatch.setattr(batch, "reconvolve", recording)
    return seen


def test_noise_padding_surrounds_the_stamp_with_its_own_noise(client, tmp_path, monkeypatch):
    """noise.padding: "noise" hands the kernel the stamp inside a field of 0.2"*33/0.03" = 220 pixels
    whose pixels outside it have mean 0 and the galaxy's NOISE_VARIANCE; "zero" hands it the bare
    stamp (the kernel's zero padding), the same images as no padding key at all."""
    from shera_dask.catalog import open_catalog

    cat = open_catalog("bundled")
    n_pad = int(np.ceil(33 * 0.2 / 0.03))
    runs = {}
    for padding in ("noise", "zero"):
        seen = _kernel_inputs(monkeypatch)
        cfg = _config(tmp_path, f"{padding}.zarr", galaxies=3, batch_size=3,
                      noise={"kind": "white", "variance": 0.4, "realizations": 1, "padding": padding})
        workflow.run(cfg, client=client, progress=False)
        runs[padding] = (xr.open_zarr(cfg.out).load(), list(seen))
    ds, seen = runs["noise"]
    # the propagated padding noise reaches the stamp's edges: EDGE (edge/peak > 0.01) only
    assert (ds.galaxy_flag.values & ~np.uint32(workflow.GALAXY_FLAGS["EDGE"]) == 0).all()
    rings = []
    for i in range(3):
        gal = cat.galaxy(int(ds.catalog_index[i]))
        ny, nx = gal.image.shape
        assert max(ny, nx) < n_pad
        (padded,) = [im for im in seen if im.shape == (n_pad, n_pad)
                     and np.array_equal(im[n_pad // 2 - ny // 2:][:ny, n_pad // 2 - nx // 2:][:, :nx], gal.image)]
        ring = padded.copy()
        ring[n_pad // 2 - ny // 2:][:ny, n_pad // 2 - nx // 2:][:, :nx] = np.nan
        ring = ring[np.isfinite(ring)]
        rings.append(ring)
        v = float(gal.noise_variance)
        # COSMOS noise is correlated: the mean/variance of ~4.6e4 pixels scatter a few times more than
        # uncorrelated ones would (0.7% / 0.005 sigma); measured max 1.5% and 0.015 sigma: bounds ~3x
        assert abs(ring.var() / v - 1) < VAR_RTOL, (i, ring.var() / v)
        assert abs(ring.mean()) < 0.05 * np.sqrt(v), (i, ring.mean() / np.sqrt(v))
    assert not np.array_equal(rings[0][:1000], rings[1][:1000])     # each galaxy its own padding stream
    zero, seen_zero = runs["zero"]
    for i in range(3):
        gal = cat.galaxy(int(zero.catalog_index[i]))
        assert any(im.shape == gal.image.shape and np.array_equal(im, gal.image) for im in seen_zero)
    assert not any(im.shape == (n_pad, n_pad) for im in seen_zero)
    assert np.abs(ds.noiseless.values - zero.noiseless.values).max() > 0   # the padding noise is propagated
    # the galaxy keeps its flux: the padded run's images are the zero-padded ones plus propagated
    # padding noise, no rescaled copy of the galaxy (the padding noise's sum must not enter the flux)
    g = zero.noiseless.values.astype(np.float64).reshape(3, -1)
    d = ds.noiseless.values.astype(np.float64).reshape(3, -1) - g
    slope = (d * g).sum(axis=1) / (g * g).sum(axis=1)
    assert np.abs(slope).max() < SLOPE_MAX, slope
    plain = _config(tmp_path, "plain.zarr", galaxies=3, batch_size=3,
                    noise={"kind": "white", "variance": 0.4, "realizations": 1})
    workflow.run(plain, client=client, progress=False)
    np.testing.assert_array_equal(xr.open_zarr(plain.out).noiseless.values, zero.noiseless.values)


def test_whitening_in_a_run_makes_the_output_noise_white(client, tmp_path):
    """noise.whiten at a level above the propagated COSMOS noise (with noise padding, so that noise
    is stationary): the added noise (noisy - noiseless, 300 realisations) has the power
    M^2 V - P(k) that tops the propagated power P up to white noise of variance V, mode by mode,
    and plain white noise of the same level would fail the same comparison."""
    from shera_dask import kernel
    from shera_dask import noise as N
    from shera_dask.catalog import open_catalog

    level, n_real = 2.6, 300      # galaxy 0: propagated power peaks at 2.02 M^2 counts^2, whitenable
    cfg = _config(tmp_path, "whiten.zarr", galaxies=1, batch_size=1,
                  noise={"kind": "white", "variance": level, "whiten": True, "padding": "noise",
                         "realizations": n_real})
    workflow.run(cfg, client=client, progress=False)
    ds = xr.open_zarr(cfg.out).load()
    assert ds.galaxy_flag.values[0] & workflow.GALAXY_FLAGS["NOISE_ERROR"] == 0
    gal = open_catalog("bundled").galaxy(int(ds.catalog_index[0]))
    jac = kernel.jacobians(np.asarray(cfg.shears, float), np.asarray(cfg.rotations, float))
    T, qx, qy, _ = kernel.transfer_function(gal.psf, cfg.target_psf(), jac, pixel_scale=gal.pixel_scale,
                                            size=cfg.target.stamp_size)
    P = N.propagated_noise_power(N.cosmos_correlation(float(gal.noise_variance)), T, qx, qy,
                                 flux_scale=float(ds.counts[0]) / gal.image.sum())       # (S, R, M, M//2+1)
    M = cfg.target.stamp_size
    white = M ** 2 * level
    assert P.max() > 0.5 * white                                   # the shaping matters at low k
    added = ds.noisy.values[0].astype(np.float64) - ds.noiseless.values[0][:, :, None].astype(np.float64)
    topup = (np.abs(np.fft.rfft2(added)) ** 2).mean(axis=2)       # (S, R, M, M//2+1)
    # per mode the power of one draw is exponential (chi^2_1 on the real modes): std/mean 1 (sqrt 2)
    real = np.zeros(P.shape[-2:], bool)
    nyquist = [0, M // 2] if M % 2 == 0 else [0]
    real[np.ix_(nyquist, nyquist)] = True
    sigma = np.where(real, np.sqrt(2), 1.0) * (white - P) / np.sqrt(n_real)
    z = (topup + P - white) / sigma
    assert np.abs(z).max() < 5.5, np.abs(z).max()                 # 3366 modes, measured max 3.3
    assert abs(z.mean()) < 4 / np.sqrt(z.size), z.mean()          # total variance = V (measured -0.9/sqrt(n))
    # control: plain white noise of the same level (total power white + P) is far outside
    z_plain = P / (np.where(real, np.sqrt(2), 1.0) * white / np.sqrt(n_real))
    assert z_plain.max() > 8, z_plain.max()                        # measured 13.5


def test_unexpected_error_in_one_galaxy_is_flagged_failed(client, tmp_path, monkeypatch):
    """An exception that is no SHERA input error (here a RuntimeError raised by the kernel for the
    second galaxy only; the in-process worker sees the monkeypatch) gives that galaxy FAILED with
    the exception and its source line in the summary's errors; the others are simulated."""
    from shera_dask.catalog import open_catalog
    from shera_dask.workflow import batch

    bad_shape = open_catalog("bundled").galaxy(1).image.shape
    assert bad_shape not in {open_catalog("bundled").galaxy(i).image.shape for i in (0, 2)}
    real = batch.reconvolve

    def broken(image, *args, **kwargs):
        if np.shape(image) == bad_shape:
            raise RuntimeError("kernel exploded")
        return real(image, *args, **kwargs)

    monkeypatch.setattr(batch, "reconvolve", broken)
    cfg = _config(tmp_path, "failed.zarr", galaxies=3, batch_size=3)
    summary = workflow.run(cfg, client=client, progress=False)
    ds = xr.open_zarr(cfg.out).load()
    assert int(ds.catalog_index[1]) == 1
    assert ds.galaxy_flag.values[1] == workflow.GALAXY_FLAGS["FAILED"]
    assert not (ds.galaxy_flag.values[[0, 2]] & workflow.GALAXY_FLAGS["FAILED"]).any()
    assert np.isnan(ds.noiseless.values[1]).all() and (ds.flag.values[1] == workflow.NOT_SIMULATED).all()
    assert np.isfinite(ds.e1.values[[0, 2]]).all() and bool(ds.completed.all())
    assert summary.flag_counts["FAILED"] == 1
    (ident, message), = summary.errors
    assert ident == int(ds.galaxy[1])
    assert message.startswith("RuntimeError: kernel exploded (test_workflow.py:"), message


def test_sersic_index_of_the_parametric_fits_is_stored_and_binned(client, tmp_path):
    """A RealGalaxyCatalog with a parametric-fits companion (GalSim's ``<name>_fits.fits``, rows in
    another order and missing one galaxy): the store's ``sersic_n`` is the companion's Sérsic index
    of the galaxy with the same IDENT, NaN where the fit is not viable or absent, and the bias
    trends (``shera-dask plot``'s Fig. 6) bin each galaxy's m by it."""
    from catalogues import catalogue_with_columns, fits_companion

    from shera_dask import calibration
    from shera_dask.catalog import bundled_path, parametric_fits
    from shera_dask.results import open_measurements

    # five cosmos26 galaxies resolved (R2 0.45-0.61) by a 0.6" Kolmogorov PSF in 33 pixels of 0.2"
    path = catalogue_with_columns(tmp_path / "cat.fits", rows=[0, 9, 18, 19, 21])
    ids = fits.getdata(path, 1)["IDENT"].astype(np.int64)
    r_half = dict(zip(*(fits.getdata(bundled_path(
        "cosmos/real_galaxy_catalog_26_extension_example_fits.fits"), 1)[k].tolist() for k in ("IDENT", "flux_radius"))))
    bright = parametric_fits("cosmos23.5")
    # companion rows: galaxies 4, 0, 3, 1 (2 has none), with the bright sample's fits 5, 0, 4, 1
    # (n = 0.67, 1.97, 4.40, 1.11: one per trend bin); galaxy 1's fit is not viable
    order, fit_rows = ids[[4, 0, 3, 1]], [5, 0, 4, 1]
    viable = np.array([1, 1, 1, 0])
    fits_companion(path, order, flux_radius=[r_half[int(i)] for i in order],
                   sersicfit=bright["sersicfit"][fit_rows], viable_sersic=viable)
    expected = {int(i): (bright["sersicfit"][r, 2] if v else np.nan) for i, r, v in zip(order, fit_rows, viable)}
    expected = np.array([expected.get(int(i), np.nan) for i in ids])
    assert np.isfinite(expected).sum() == 3 and len(np.unique(np.digitize(expected[np.isfinite(expected)],
                                                                      [0.75, 1.25, 1.75, 2.5, 3.5, 4.5]))) == 3
    target = {**BASE["target"], "psf": {"kind": "kolmogorov", "fwhm": 0.6, "scale": 0.2}}
    cfg = _config(tmp_path, "sersic.zarr", catalog=path, galaxies=5, batch_size=2, noise={"kind": "none"},
                  target=target)
    workflow.run(cfg, client=client, progress=False)
    ds = open_measurements(cfg.out)
    np.testing.assert_array_equal(ds.galaxy.values, ids)
    np.testing.assert_array_equal(ds.sersic_n.values, expected)     # by IDENT, NaN where none / not viable
    trends = calibration.shear_bias_trends(ds)
    table, binned = trends["galaxies"], trends["sersic_n"]
    np.testing.assert_array_equal(table.sersic_n.values, expected)
    selected = np.asarray(table.selected.values) & np.isfinite(expected)
    assert selected.sum() == 3                                      # every galaxy with a fit is binned
    edges = binned.sersic_n_edges.values
    which = np.digitize(expected[selected], edges) - 1
    assert binned["count"].values.sum() == 3 and (binned["count"].values[which] == 1).all()
    np.testing.assert_allclose(binned["mean"].values[which], table.m.values[selected], rtol=1e-12)
    # a catalogue without Sérsic fits (cosmos26's own companion: flux_radius only) stores no sersic_n
    plain = _config(tmp_path, "plain.zarr", galaxies=2, batch_size=2, noise={"kind": "none"},
                    catalog=str(bundled_path("cosmos/real_galaxy_catalog_26_extension_example.fits")))
    workflow.run(plain, client=client, progress=False)
    assert "sersic_n" not in xr.open_zarr(plain.out).variables
    assert "sersic_n" not in calibration.shear_bias_trends(open_measurements(plain.out))
