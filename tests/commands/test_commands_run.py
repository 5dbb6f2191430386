"""`shera-dask run` (and `validate`): inputs are checked before anything is written, and an
overwritten store survives until the new run computes."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
import yaml

from shera_dask import workflow
from shera_dask.cli import main
from shera_dask.config import RunConfig
from shera_dask.store import completed_mask

from run_configs import SMALL

#: the SDSS PSF stamp is 51x51; the 29x29 target stamp samples it with the tails aliased in
PSF_ATOL = 4e-3            # measured 2.0e-3 of the peak


def _yaml(tmp_path, **changes):
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump({**SMALL, **changes}))
    return str(path)


def completion(path):
    done = completed_mask(path)
    return int(done.sum()), int(done.size)


#: clusters that cannot start: an unreachable scheduler, a SLURM cluster without `cores`
NO_CLUSTER = [{"kind": "tcp://127.0.0.1:1", "connect_timeout": 1},
              {"kind": "slurm", "options": {"memory": "1GB"}}]


@pytest.mark.parametrize("cluster", NO_CLUSTER, ids=["unreachable", "slurm-without-cores"])
def test_overwrite_keeps_the_finished_store_when_the_cluster_cannot_start(tmp_path, capsys, client, cluster):
    out = tmp_path / "keep.zarr"
    workflow.run(RunConfig.from_dict({**SMALL, "out": str(out)}), client=client, progress=False)
    assert completion(out) == (4, 4)
    rc = main(["run", _yaml(tmp_path, cluster=cluster), "--out", str(out), "--overwrite", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("shera-dask run: error:") and "Traceback" not in err, err
    assert completion(out) == (4, 4)                                  # the old store is intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.zarr", "run.yaml"]  # nothing beside it


def test_run_prints_its_stages_before_the_progress_bar(tmp_path, capsys):
    rc = main(["run", _yaml(tmp_path, cluster=NO_CLUSTER[0]), "--out", str(tmp_path / "s.zarr")])
    err = capsys.readouterr().err.splitlines()
    stages = {"shera-dask: opening the catalogue 'bundled'", "shera-dask: 4 galaxies in 2 batch(es) of 2",
              "shera-dask: connecting to the scheduler at tcp://127.0.0.1:1"}  # the cluster starts meanwhile
    assert rc == 2 and set(err[:3]) == stages and err[3].startswith("shera-dask run: error:"), err


@pytest.mark.parametrize("cluster", NO_CLUSTER, ids=["unreachable", "slurm-without-cores"])
def test_a_run_that_cannot_start_creates_nothing(tmp_path, capsys, cluster):
    out = tmp_path / "new.zarr"
    rc = main(["run", _yaml(tmp_path, cluster=cluster), "--out", str(out), "--quiet"])
    assert rc == 2 and "Traceback" not in capsys.readouterr().err
    assert not out.exists()


def test_a_bad_catalogue_creates_nothing(tmp_path, capsys):
    out = tmp_path / "new.zarr"
    assert main(["run", _yaml(tmp_path, catalog=str(tmp_path / "missing.fits")), "--out", str(out)]) == 2
    assert "Traceback" not in capsys.readouterr().err and not out.exists()
    report = tmp_path / "report"
    assert main(["validate", "--catalog", "/nonexistent", "--out", str(report)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines[-1].startswith("shera-dask validate: error: catalogue not found") and \
        sum(": error:" in line for line in lines) == 1, lines
    assert not report.exists()


def test_overwrite_replaces_the_store_when_the_run_computes(tmp_path, client):
    out = tmp_path / "s.zarr"
    workflow.run(RunConfig.from_dict({**SMALL, "out": str(out)}), client=client, progress=False)
    summary = workflow.run(RunConfig.from_dict({**SMALL, "galaxies": 2, "out": str(out)}), overwrite=True,
                           client=client, progress=False)
    assert summary.n_galaxies == 2 and completion(out) == (2, 2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.zarr"]


def test_a_batch_system_without_its_submit_command_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))  # no sbatch here
    out = tmp_path / "new.zarr"
    cluster = {"kind": "slurm", "jobs": 1, "options": {"cores": 1, "memory": "1GB"}}
    rc = main(["run", _yaml(tmp_path, cluster=cluster), "--out", str(out)])
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if "error" in line.lower()]
    assert rc == 2 and "Traceback" not in err and len(errors) == 1, err
    assert "'sbatch' was not found on PATH" in errors[0] and not out.exists()


def test_ctrl_c_is_one_line_with_the_resume_command(tmp_path):
    """SIGINT to the whole process group, as Ctrl-C in a terminal: no worker tracebacks."""
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    out = tmp_path / "c.zarr"
    config = _yaml(tmp_path, galaxies=12, batch_size=1, cluster={"kind": "local", "workers": 1, "dashboard": False})
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    proc = subprocess.Popen([sys.executable, "-m", "shera_dask", "run", config, "--out", str(out)], env=env,
                            start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.time() + 90
        while proc.poll() is None and time.time() < deadline and not (out / "completed" / "c").exists():
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    last = err.strip().splitlines()[-1]
    assert last == f"shera-dask run: interrupted; nothing computed is lost: finish it with `shera-dask run {config} " \
                   f"--out {out} --resume`"
    assert 0 < completion(out)[0] < 12


def test_resume_of_a_store_from_another_version_is_refused(tmp_path, client):
    import shutil

    from shera_dask.errors import ConfigError
    from shera_dask.store_chunks import write_region

    out = tmp_path / "old.zarr"
    config = RunConfig.from_dict({**SMALL, "out": str(out)})
    workflow.run(config, client=client, progress=False)
    write_region(out, 0, {"completed": np.zeros(2, bool)})
    shutil.rmtree(out / "edge_ratio")  # an array the older version did not have
    with pytest.raises(ConfigError, match="written by another shera-dask version .*edge_ratio.*--overwrite"):
        workflow.run(config, resume=True, client=client, progress=False)


def test_resume_of_a_store_with_other_results_is_refused(tmp_path, client):
    """A store whose code computed different images (an older results revision, or none recorded)
    is not completed with this code's images."""
    import json

    from shera_dask.errors import ConfigError
    from shera_dask.store_chunks import write_region

    out = tmp_path / "old.zarr"
    config = RunConfig.from_dict({**SMALL, "out": str(out)})
    workflow.run(config, client=client, progress=False)
    write_region(out, 0, {"completed": np.zeros(2, bool)})
    meta = json.loads((out / "zarr.json").read_text())
    assert meta["attributes"]["results_revision"] == workflow.RESULTS_REVISION
    current = workflow.RESULTS_REVISION
    for stale, old in (({"results_revision": current - 1}, current - 1), ({}, 1)):
        attrs = {k: v for k, v in meta["attributes"].items() if k != "results_revision"}
        (out / "zarr.json").write_text(json.dumps({**meta, "attributes": {**attrs, **stale}}))
        # the refusal says what changed since the store's revision (the last change, at least)
        why = workflow.RESULTS_REVISION_CHANGES[current][:40]
        with pytest.raises(ConfigError, match=rf"another shera-dask version \(results revision {old}, this one "
                                              rf"writes {current}: .*{re.escape(why)}.*\).*--overwrite"):
            workflow.run(config, resume=True, client=client, progress=False)
    (out / "zarr.json").write_text(json.dumps(meta))
    workflow.run(config, resume=True, client=client, progress=False)  # its own revision: resumed
    # a finished store of another revision has nothing to mix: resuming it is a no-op, not an error
    (out / "zarr.json").write_text(json.dumps({**meta, "attributes": {
        k: v for k, v in json.loads((out / "zarr.json").read_text())["attributes"].items() if k != "results_revision"}}))
    summary = workflow.run(config, resume=True, client=client, progress=False)
    assert summary.n_computed == 0


def test_resume_takes_the_batch_size_the_run_started_with(tmp_path, client):
    """The README's sequence: `--batch-size 8` (here 3), then `--resume` without the flag."""
    from shera_dask.store_chunks import write_region

    out = tmp_path / "b.zarr"
    started = RunConfig.from_dict({**SMALL, "galaxies": 6, "batch_size": 3, "out": str(out)})
    workflow.run(started, client=client, progress=False)
    write_region(out, 3, {"completed": np.zeros(3, bool)})
    again = RunConfig.from_dict({**SMALL, "galaxies": 6, "batch_size": None, "out": str(out)})
    summary = workflow.run(again, resume=True, client=client, progress=False)
    assert (summary.n_computed, summary.n_skipped) == (1, 1) and completion(out) == (6, 6)
    other = RunConfig.from_dict({**SMALL, "galaxies": 6, "batch_size": 2, "out": str(out)})
    write_region(out, 3, {"completed": np.zeros(3, bool)})
    with pytest.raises(Exception, match="batch_size: store 3, now 2"):
        workflow.run(other, resume=True, client=client, progress=False)


def test_seed_and_batch_size_flags_reach_the_run(tmp_path, client):
    """`run --seed 7 --batch-size 1` overrides the file's seed and batch size: stored in the config
    and attributes, one galaxy per chunk, and the noise is that of seed 7's streams."""
    from shera_dask.cli import main
    from shera_dask.streams import rng_for

    conf = _yaml(tmp_path, galaxies=2, seed=3, noise={"kind": "white", "variance": 0.5, "realizations": 1})
    out = tmp_path / "flags.zarr"
    assert main(["run", conf, "--seed", "7", "--batch-size", "1", "--cluster", client.scheduler.address,
                 "--out", str(out), "--quiet"]) == 0
    ds = xr.open_zarr(out)
    assert ds.attrs["seed"] == 7 and json.loads(ds.attrs["config"])["batch_size"] == 1
    assert ds.noisy.encoding["chunks"][0] == 1
    g, s, r = 1, 1, 1
    noise = np.sqrt(0.5) * rng_for(7, int(ds.galaxy[g]), s * 2 + r, 0).standard_normal((25, 25))
    expect = (ds.noiseless.values[g, s, r].astype(np.float64) + noise).astype(np.float32)
    np.testing.assert_array_equal(ds.noisy.values[g, s, r, 0], expect)


def test_sdss_workflow_end_to_end_on_three_galaxies(tmp_path, client):
    """`shera-dask run workflows/sdss.yaml --galaxies 3`: the store holds the SDSS i-band PSF of the
    bundled FITS stamp (bias 1000 subtracted, FWHM 1.20"), the 14 default shears x 2 rotations of
    29x29 images at the config's flux, sky noise of variance sky/gain + dark, finite measurements."""
    from astropy.io import fits

    from shera_dask.catalog import bundled_path

    out = tmp_path / "sdss.zarr"
    conf = str(Path(__file__).resolve().parents[2] / "workflows" / "sdss.yaml")
    assert main(["run", conf, "--galaxies", "3", "--cluster", client.scheduler.address,
                 "--out", str(out), "--quiet"]) == 0
    ds = xr.open_zarr(out).load()
    assert dict(ds.sizes)["galaxy"] == 3 and ds.noiseless.shape == (3, 14, 2, 29, 29)
    assert ds.attrs["seed"] == 20121 and bool(ds.completed.all()) and (ds.galaxy_flag.values == 0).all()
    # the target PSF: the FITS stamp minus its soft bias, normalised, centred on the 29x29 stamp
    raw = fits.getdata(bundled_path("shera") / "147246.0_150.416558_1.998697.sdsspsf.fits").astype(float) - 1000
    c = raw.shape[0] // 2
    crop = raw[c - 14:c + 15, c - 14:c + 15] / raw.sum()
    for k in range(3):
        np.testing.assert_allclose(ds.target_psf.values[k], crop, rtol=0, atol=PSF_ATOL * crop.max())
    assert np.allclose(ds.psf_fwhm.values, 1.20, atol=0.01), ds.psf_fwhm.values
    # sky noise: sigma^2 = 189 / 4.7 + 6 counts^2 per pixel
    resid = ds.noisy.values[:, :, :, 0].astype(np.float64) - ds.noiseless.values
    level = 189.0 / 4.7 + 6.0
    assert abs(resid.var() / level - 1) < 4 * np.sqrt(2 / resid.size), resid.var()
    assert ds.attrs["measurement_sky_variance"] == pytest.approx(level)
    # every noiseless image carries the galaxy's flux in counts; finite noiseless measurements
    flux = ds.noiseless.values.astype(np.float64).sum(axis=(-1, -2))
    np.testing.assert_allclose(flux, np.broadcast_to(ds.counts.values[:, None, None], flux.shape), rtol=5e-3)  # measured 1.5e-3
    assert np.isfinite(ds.e1.values[..., 0]).all() and np.isfinite(ds.e1_corr.values[..., 0]).all()


@pytest.mark.parametrize("rotations", [[0, 45], [0]], ids=["0-45", "one"])
def test_rotations_that_are_no_90_degree_pair_warn_the_run_and_are_refused_by_fit(tmp_path, client, capsys,
                                                                                rotations):
    """Paper section 9: the intrinsic shapes cancel only between rotations r and r + 90.  The run
    (images only) warns once and its summary says why the calibration is absent; fit refuses."""
    out = tmp_path / "r.zarr"
    with pytest.warns(UserWarning) as caught:
        summary = workflow.run(RunConfig.from_dict({**SMALL, "rotations": rotations, "out": str(out)}),
                               client=client, progress=False)
    shown = "[" + ", ".join(map(str, rotations)) + "]"
    said = [str(w.message) for w in caught if "90 degrees" in str(w.message)]
    assert len(said) == 1 and "no shear calibration" in said[0] and shown in said[0], said
    assert summary.calibration is None and completion(out) == (4, 4)
    lines = [line for line in str(summary).splitlines() if "calibration" in line]
    assert len(lines) == 1 and "not computed" in lines[0] and "90 degrees apart" in lines[0] \
        and shown in lines[0], str(summary)
    capsys.readouterr()
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    rc = main(["fit", str(out)])
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and captured.out == "", captured
    assert err[0].startswith("shera-dask fit: error: the shear calibration needs each galaxy at two rotations "
                             "90 degrees apart") and err[0].endswith(f"the rotations are {shown}"), err
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before  # nothing saved
    from shera_dask.calibration import rotation_pair_problem

    assert rotation_pair_problem([0, 90]) is None and rotation_pair_problem([45, 135]) is None
    assert rotation_pair_problem([0, 270]) is None and rotation_pair_problem([0, 45]) is not None


@pytest.mark.parametrize("case, said", [
    ("psf_planes", "per-galaxy PSF cube .* has 1 planes, but the catalogue has"),
    ("noise_column", "'noise.variance': the catalogue has no column 'NO_SUCH_COLUMN'"),
    ("not_a_catalogue", "is not a RealGalaxyCatalog"),
    ("changed_config", "with a different configuration .*seed: store 0, now 9"),
    ("read_only", "cannot resume .* is not writable"),
])
def test_input_errors_are_refused_before_the_cluster_starts(tmp_path, capsys, client, monkeypatch, case, said):
    """Each is one line, exit 2, and no cluster is ever started (its start raises here)."""
    import os

    from astropy.io import fits

    from shera_dask.store_chunks import write_region

    out = tmp_path / "s.zarr"
    changes, extra = {}, []
    if case == "psf_planes":
        fits.PrimaryHDU(np.ones((1, 25, 25))).writeto(tmp_path / "psfs.fits")
        changes["target"] = {"psf": {"kind": "per_galaxy", "path": str(tmp_path / "psfs.fits"), "scale": 0.2},
                             "stamp_size": 25}
    elif case == "noise_column":
        changes["noise"] = {"kind": "white", "variance": "NO_SUCH_COLUMN", "realizations": 1}
    elif case == "not_a_catalogue":
        fits.BinTableHDU.from_columns([fits.Column(name="A", format="D", array=np.ones(3))]).writeto(
            tmp_path / "cat.fits")
        changes["catalog"] = str(tmp_path / "cat.fits")
    else:  # an interrupted store to resume
        workflow.run(RunConfig.from_dict({**SMALL, "seed": 0, "out": str(out)}), client=client, progress=False)
        write_region(out, 2, {"completed": np.zeros(2, bool)})
        changes["seed"] = 9 if case == "changed_config" else 0
        extra = ["--resume"]
        if case == "read_only":  # what a read-only mount answers, also to root
            real = os.access
            monkeypatch.setattr(os, "access", lambda p, mode, **k: False if str(p).startswith(str(out)) and
                                mode & os.W_OK else real(p, mode, **k))
    before = sorted((str(p), p.stat().st_size) for p in tmp_path.rglob("*") if p.is_file())

    def no_cluster(*args, **kwargs):
        raise AssertionError("the cluster was started")

    monkeypatch.setattr(workflow.job, "ClusterInBackground", no_cluster)
    rc = main(["run", _yaml(tmp_path, **changes), "--out", str(out), "--quiet", *extra])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("shera-dask run: error:"), err
    assert re.search(said, err[0]) and "cluster was started" not in err[0], err
    after = sorted((str(p), p.stat().st_size) for p in tmp_path.rglob("*") if p.is_file())
    assert [f for f in after if not f[0].endswith("run.yaml")] == [f for f in before if not f[0].endswith("run.yaml")]
