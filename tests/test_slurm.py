"""The real workflow on a real SLURM: dask-jobqueue's SLURMCluster against localhost.

Needs a running SLURM controller (``scripts/slurm-localhost.sh start`` sets up
a single-node one).  Without it the test skips with the reason -- unless
``SHERA_REQUIRE_SLURM=1`` (exported by ``.ci/services.sh`` in CI), where a
missing or unresponsive SLURM is a failure.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import threading
import time

import numpy as np
import pytest
from extras import require

pytestmark = pytest.mark.slurm

REQUIRE = os.environ.get("SHERA_REQUIRE_SLURM") == "1"


def _unavailable(reason: str):
    if REQUIRE:
        pytest.fail(f"SHERA_REQUIRE_SLURM=1 but {reason}", pytrace=False)
    pytest.skip(reason)


def _squeue(name: str) -> list[tuple[str, str]]:
    """(job id, state) of the jobs called ``name``."""
    out = subprocess.run(
        ["squeue", "-h", "-n", name, "-o", "%i %T"], capture_output=True, text=True, timeout=10, check=True
    ).stdout
    return [tuple(line.split()) for line in out.splitlines() if line.strip()]


@pytest.fixture(scope="module")
def slurm():
    """The partition's name, once ``sinfo`` shows a usable node."""
    # SHERA_REQUIRE_SLURM first: in CI a missing dask-jobqueue fails instead of skipping
    try:
        import dask_jobqueue  # noqa: F401
    except ImportError as err:
        if REQUIRE:
            _unavailable(f"dask_jobqueue cannot be imported ({err})")
        require("dask_jobqueue")
    for tool in ("scontrol", "sinfo", "squeue", "sbatch", "scancel"):
        if shutil.which(tool) is None:
            _unavailable(f"SLURM is not installed ({tool} not found; run scripts/slurm-localhost.sh start)")
    # `scontrol ping` answers at once; sinfo waits ~10 s for a controller that is down
    try:
        ping = subprocess.run(["scontrol", "ping"], capture_output=True, text=True, timeout=15)
    except subprocess.TimeoutExpired:
        _unavailable("scontrol ping did not answer within 15 s")
    if ping.returncode != 0 or "UP" not in ping.stdout:
        first = (ping.stdout.strip() or ping.stderr.strip()).splitlines()[:1]
        _unavailable(f"no SLURM controller is up ({first[0] if first else ping.returncode}; "
                     "start one with scripts/slurm-localhost.sh start)")
    try:
        out = subprocess.run(
            ["sinfo", "-h", "-o", "%P %t"], capture_output=True, text=True, timeout=15
        )
    except subprocess.TimeoutExpired:
        _unavailable("sinfo did not answer within 15 s")
    if out.returncode != 0:
        _unavailable(f"sinfo failed: {out.stderr.strip() or out.returncode}")
    usable = [line.split() for line in out.stdout.splitlines() if line.split()[-1] in ("idle", "mix")]
    if not usable:
        _unavailable(f"no idle SLURM node (sinfo: {out.stdout.strip()!r})")
    return usable[0][0].rstrip("*")


class JobWatcher(threading.Thread):
    """Polls ``squeue`` for jobs of one name; remembers every job id seen running."""

    def __init__(self, name: str, interval: float = 0.2):
        super().__init__(daemon=True)
        self.name, self.interval = name, interval
        self.running: set[str] = set()
        self.most_running = 0
        self.errors: list[str] = []
        self._halt = threading.Event()

    def run(self):
        while not self._halt.is_set():
            try:
                jobs = _squeue(self.name)
            except (subprocess.SubprocessError, OSError) as exc:
                self.errors.append(str(exc))
            else:
                now = {job for job, state in jobs if state == "RUNNING"}
                self.running |= now
                self.most_running = max(self.most_running, len(now))
            self._halt.wait(self.interval)

    def stop(self):
        self._halt.set()
        self.join()


def _run_config(out, cluster, catalog="bundled"):
    from shera_dask.config import RunConfig

    return RunConfig.from_dict(
        {
            "catalog": catalog,
            "galaxies": 3,
            "batch_size": 1,  # three tasks, so both jobs' workers get work
            "shears": [[0.02, 0.0], [0.0, 0.02], [-0.03, 0.01]],  # a few: the test is about where, not what
            "seed": 777,
            "noise": {"kind": "white", "variance": 0.52, "realizations": 1},
            "out": str(out),
            "cluster": cluster,
        }
    )


def _assert_stores_identical(a, b):
    import json

    import xarray as xr

    from shera_dask.config import RunConfig

    da, db = xr.open_zarr(a), xr.open_zarr(b)
    # the root attributes agree except where the run happened (out, cluster)
    config_a, config_b = (RunConfig.from_dict(json.loads(d.attrs["config"]), check=False) for d in (da, db))
    assert config_a.science_dict() == config_b.science_dict()
    assert config_a.cluster != config_b.cluster
    assert {k: v for k, v in da.attrs.items() if k != "config"} == {
        k: v for k, v in db.attrs.items() if k != "config"
    }
    assert set(da.variables) == set(db.variables)
    assert dict(da.sizes) == dict(db.sizes)
    for name in da.variables:
        va, vb = da[name].values, db[name].values
        assert va.dtype == vb.dtype, name
        if va.dtype.kind == "f":
            # bit for bit, NaNs included
            same = va.view(f"u{va.dtype.itemsize}") == vb.view(f"u{vb.dtype.itemsize}")
            if not same.all():
                with np.errstate(invalid="ignore"):
                    diff = np.nanmax(np.abs(va.astype(float) - vb.astype(float)))
                pytest.fail(f"{name}: {np.count_nonzero(~same)} of {same.size} values differ "
                            f"(largest |difference| {diff:.3g})")
        else:
            np.testing.assert_array_equal(va, vb, err_msg=name)


def test_workflow_through_slurm_jobs_equals_local_run(slurm, tmp_path):
    from shera_dask.workflow import run

    name = f"shera-test-{os.getpid()}"
    logs = tmp_path / "slurm-logs"
    cluster = {
        "kind": "slurm",
        "jobs": 2,
        "dashboard": False,
        "worker_timeout": 60,
        "options": {
            "cores": 1,
            "processes": 1,
            "memory": "2GB",
            "walltime": "00:10:00",
            "queue": slurm,
            "interface": "lo",  # scheduler and workers on 127.0.0.1
            "job_name": name,
            "local_directory": str(tmp_path / "dask-scratch"),
            "log_directory": str(logs),
        },
    }
    assert _squeue(name) == []

    local = run(_run_config(tmp_path / "local.zarr", {"kind": "local", "workers": 2}), progress=False)

    watcher = JobWatcher(name)
    watcher.start()
    try:
        summary = run(_run_config(tmp_path / "slurm.zarr", cluster), progress=False)
    finally:
        watcher.stop()
    assert not watcher.errors, watcher.errors
    assert watcher.most_running == 2 and len(watcher.running) == 2, (watcher.running, watcher.most_running)

    # the cluster cancels its jobs on exit; slurmctld forgets them MinJobAge seconds later
    deadline = time.monotonic() + 30
    while _squeue(name) and time.monotonic() < deadline:
        time.sleep(0.25)
    assert _squeue(name) == [], "SLURM jobs outlived the run"

    # the jobs ran Dask workers (their logs say so), and the store is the local one bit for bit
    worker_logs = sorted(logs.glob("*.err"))
    assert len(worker_logs) == 2
    for path in worker_logs:
        assert "Registered to:" in path.read_text() or "Start worker" in path.read_text(), path
    _assert_stores_identical(tmp_path / "local.zarr", tmp_path / "slurm.zarr")
    # ... and the equality is not that of two empty stores
    import xarray as xr

    ds = xr.open_zarr(tmp_path / "slurm.zarr")
    assert summary.n_galaxies == local.n_galaxies == 3 and summary.n_computed == 3
    assert summary.errors == []
    noiseless, noisy = ds["noiseless"].values, ds["noisy"].values
    assert np.isfinite(noiseless).all() and np.isfinite(noisy).all()
    assert (noiseless.sum(axis=(-1, -2)) > 0).all()
    assert not np.array_equal(noisy[:, :, :, 0], noiseless)


def _slurm_section(name, partition, **changes):
    section = {
        "kind": "slurm",
        "dashboard": False,
        "worker_timeout": 60,
        "options": {"cores": 1, "processes": 1, "memory": "1GB", "walltime": "00:05:00",
                    "queue": partition, "interface": "lo", "job_name": name},
    }
    section.update(changes)
    return section


def test_adaptive_slurm_cluster_submits_jobs_on_demand_and_releases_them(slurm):
    """Held work makes the adaptive cluster ask for its second job; released, the jobs go away.

    Event-driven, not timed: the 30 tasks wait on a distributed Event that the test sets only once
    the second job is seen running (so the first worker cannot finish the work alone before the
    second job starts), and the tasks' results are then checked.
    """
    from distributed import Event

    from shera_dask.cluster import open_client
    from shera_dask.config import ClusterConfig

    name = f"shera-adapt-{os.getpid()}"

    def held_square(x):  # local: pickled by value, the job's workers cannot import tests/
        from distributed import Event

        if not Event(name).wait(timeout=120):
            raise TimeoutError("the test never released the work")
        return x * x

    cfg = ClusterConfig.from_dict(_slurm_section(name, slurm, min_jobs=1, max_jobs=2))
    watcher = JobWatcher(name)
    watcher.start()
    try:
        with open_client(cfg, quiet=True) as client:
            futures = client.map(held_square, range(30))
            # 30 held tasks are more than the 5 s adaptive target for one worker: a second job is asked for
            deadline = time.monotonic() + 120
            while watcher.most_running < 2 and time.monotonic() < deadline:
                time.sleep(0.2)
            seen_two = watcher.most_running
            Event(name, client=client).set()
            assert sum(client.gather(futures)) == sum(x * x for x in range(30))
    finally:
        watcher.stop()
    assert seen_two == 2 and len(watcher.running) == 2, watcher.running
    deadline = time.monotonic() + 30
    while _squeue(name) and time.monotonic() < deadline:
        time.sleep(0.25)
    assert _squeue(name) == []


def test_refused_submission_is_a_config_error_at_once(slurm):
    from shera_dask.cluster import open_client
    from shera_dask.config import ClusterConfig
    from shera_dask.errors import ConfigError

    section = _slurm_section(f"shera-refused-{os.getpid()}", slurm, jobs=1)
    section["options"]["memory"] = "100TB"  # more than the node has: sbatch refuses
    start = time.monotonic()
    with pytest.raises(ConfigError, match="slurm refused the job submission: .*sbatch: error"):
        with open_client(ClusterConfig.from_dict(section), quiet=True):
            pass
    assert time.monotonic() - start < 30  # not the 60 s worker_timeout
