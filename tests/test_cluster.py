"""Tests of shera_dask.cluster: local and address clients, job scripts (the section's checks: tests/config/).

The job-script tests render real dask-jobqueue scripts (no batch system is
needed to render one) and check that every configured option reaches the
script in the batch system's own syntax.  The SLURM end-to-end run is in
test_slurm.py.
"""

from __future__ import annotations

import os
import re

import dask
import dask.config
import pytest
from distributed import Client, LocalCluster

from shera_dask.cli import main
from shera_dask.cluster import dashboard_link, describe, job_script, open_client
from shera_dask.config.cluster import (
    JOBQUEUE_KINDS,
    NO_WORKER_PROFILER,
    ClusterConfig,
)
from shera_dask.errors import ConfigError

from extras import require  # noqa: E402

require("dask_jobqueue")


# ------------------------------------------------------------- job scripts
def _bytes(text: str) -> float:
    """Bytes in a size as batch systems write it: 7630MB, 8G, 954M, 8000000 (LSF: KB)."""
    number, unit = re.fullmatch(r"([\d.]+)\s*([KMGT]?i?B?)", text).groups()
    power = {"": 0, "K": 1, "M": 2, "G": 3, "T": 4}[unit[:1]]
    return float(number) * 1024.0**power


MEMORY = 8e9  # "8GB"
COMMON = {
    "cores": 4,
    "memory": "8GB",
    "processes": 2,
    "walltime": "01:30:00",
    "queue": "short",
    "account": "astro42",
    "job_script_prologue": ["module load python/3.11", "source $HOME/venv/bin/activate"],
    "interface": "ib0",
    "local_directory": "$TMPDIR",
}

#: per batch system: its own extra options, an extra directive, and the lines the
#: configured queue / account / walltime / cores / extra directive must produce
SCRIPTS = {
    "slurm": ({}, ["--exclusive"], {
        "queue": "#SBATCH -p short", "account": "#SBATCH -A astro42", "walltime": "#SBATCH -t 01:30:00",
        "cores": "#SBATCH --cpus-per-task=4", "extra": "#SBATCH --exclusive",
        "memory": r"#SBATCH --mem=(\S+)"}),
    "pbs": ({}, ["-l place=excl"], {
        "queue": "#PBS -q short", "account": "#PBS -A astro42", "walltime": "#PBS -l walltime=01:30:00",
        "cores": "ncpus=4", "extra": "#PBS -l place=excl", "memory": r"#PBS -l select=1:ncpus=4:mem=(\S+)"}),
    "moab": ({}, ["-l naccesspolicy=singlejob"], {
        "queue": "#PBS -q short", "account": "#PBS -A astro42", "walltime": "#PBS -l walltime=01:30:00",
        "cores": "ncpus=4", "extra": "#PBS -l naccesspolicy=singlejob",
        "memory": r"#PBS -l select=1:ncpus=4:mem=(\S+)"}),
    # SGE takes cores and memory only through resource_spec and a parallel environment
    "sge": ({"resource_spec": "h_vmem=8G,mem_req=8G"}, ["-pe smp 4"], {
        "queue": "#$ -q short", "account": "#$ -P astro42", "walltime": "#$ -l h_rt=01:30:00",
        "cores": "#$ -pe smp 4", "extra": "#$ -l h_vmem=8G,mem_req=8G", "memory": None}),
    "lsf": ({}, ['-R "select[avx2]"'], {
        "queue": "#BSUB -q short", "account": '#BSUB -P "astro42"', "walltime": "#BSUB -W 01:30",
        "cores": "#BSUB -n 4", "extra": '#BSUB -R "select[avx2]"', "memory": r"#BSUB -M (\d+)"}),
    "oar": ({"memory_per_core_property_name": "memcore"}, ["-t besteffort"], {
        "queue": "#OAR -q short", "account": "#OAR --project astro42", "walltime": "walltime=01:30:00",
        "cores": "core=4", "extra": "#OAR -t besteffort", "memory": None}),
}


@pytest.mark.parametrize("kind", sorted(SCRIPTS))
def test_job_scripts_render_the_configured_options(kind):
    extra_options, directives, expected = SCRIPTS[kind]
    options = {**COMMON, **extra_options, "job_extra_directives": directives}
    script = job_script(ClusterConfig.from_dict({"kind": kind, "options": options, "dashboard": False}))
    lines = script.splitlines()
    for what in ("queue", "account", "walltime", "cores", "extra"):
        assert any(expected[what] in line for line in lines), (what, script)
    if expected["memory"]:
        match = re.search(expected["memory"], script)
        assert match, script
        # LSF's -M is a plain number in its LSF_UNIT_FOR_LIMITS (dask-jobqueue default: kB of 1000 bytes)
        found = float(match.group(1)) * 1000 if kind == "lsf" else _bytes(match.group(1))
        # the job asks for at least the configured memory, rounded up by less than one unit
        assert MEMORY <= found < 1.08 * MEMORY, (match.group(1), script)
    # the prologue runs before the worker, which gets processes, threads, interface and directory
    worker = next(i for i, line in enumerate(lines) if "distributed.cli.dask_worker" in line)
    for line in COMMON["job_script_prologue"] + [NO_WORKER_PROFILER]:
        assert lines.index(line) < worker
    command = lines[worker]
    assert "--nworkers 2" in command and "--nthreads 2" in command  # 4 cores / 2 processes
    assert "--interface ib0" in command and "--local-directory $TMPDIR" in command
    # memory per worker process is half the job's
    limit = re.search(r"--memory-limit (\S+)", command).group(1)
    assert _bytes(limit) == pytest.approx(MEMORY / 2, rel=0.01)


def test_htcondor_job_script_has_disk_memory_cores_and_prologue():
    options = {
        "cores": 4, "memory": "8GB", "disk": "2GB", "processes": 2,
        "job_script_prologue": ["module load python/3.11"],
        "job_extra_directives": {"+AccountingGroup": '"group_astro.user"', "requirements": "HasAVX2"},
    }
    script = job_script({"kind": "htcondor", "options": options, "dashboard": False})
    assert "MY.DaskWorkerCores = 4" in script
    assert "MY.DaskWorkerMemory = 8000000000" in script
    assert "MY.DaskWorkerDisk = 2000000000" in script
    assert '+AccountingGroup = "group_astro.user"' in script and "requirements = HasAVX2" in script
    assert re.search(r"module load python/3\.11; " + re.escape(NO_WORKER_PROFILER) + r"; \S+ -m distributed\.cli\.dask_worker",
                     script)


def test_options_override_the_dask_configuration_which_fills_the_rest():
    cfg = ClusterConfig.from_dict({"kind": "slurm", "options": {"queue": "fromrun"}, "dashboard": False})
    settings = {
        "jobqueue.slurm.queue": "fromdask",
        "jobqueue.slurm.cores": 3,
        "jobqueue.slurm.memory": "6GB",
        "jobqueue.slurm.walltime": "04:00:00",
        "jobqueue.slurm.job-extra-directives": ["--constraint=haswell"],
    }
    with dask.config.set(settings):
        script = job_script(cfg)
    assert "#SBATCH -p fromrun" in script and "fromdask" not in script
    assert "#SBATCH --cpus-per-task=3" in script and "#SBATCH -t 04:00:00" in script
    assert "#SBATCH --constraint=haswell" in script


def test_workers_profile_only_where_a_dashboard_runs():
    options = {"cores": 2, "memory": "4GB"}
    with_dashboard = job_script({"kind": "slurm", "options": options, "dashboard": True})
    assert NO_WORKER_PROFILER not in with_dashboard
    # without a dashboard the line is added, after a prologue from the Dask configuration
    with dask.config.set({"jobqueue.slurm.job-script-prologue": ["module load python"]}):
        lines = job_script({"kind": "slurm", "options": options, "dashboard": False}).splitlines()
    assert lines.index("module load python") < lines.index(NO_WORKER_PROFILER)
    assert lines.index(NO_WORKER_PROFILER) < next(
        i for i, line in enumerate(lines) if "distributed.cli.dask_worker" in line)
    # the variable is what Dask reads for distributed.worker.profile.enabled
    name, value = NO_WORKER_PROFILER.split()[1].split("=")
    assert dask.config.collect(paths=[], env={name: value})["distributed"]["worker"]["profile"]["enabled"] is False


def test_dask_jobqueue_environment_variables_are_read(monkeypatch):
    cfg = ClusterConfig.from_dict({"kind": "pbs", "options": {"memory": "2GB"}, "dashboard": False})
    monkeypatch.setenv("DASK_JOBQUEUE__PBS__CORES", "6")
    monkeypatch.setenv("DASK_JOBQUEUE__PBS__WALLTIME", "'07:00:00'")
    monkeypatch.setenv("DASK_JOBQUEUE__PBS__ACCOUNT", "fromenv")
    dask.config.refresh()
    try:
        script = job_script(cfg)
    finally:
        for name in ("CORES", "WALLTIME", "ACCOUNT"):
            monkeypatch.delenv(f"DASK_JOBQUEUE__PBS__{name}")
        dask.config.refresh()
    assert "ncpus=6" in script and "#PBS -l walltime=07:00:00" in script and "#PBS -A fromenv" in script
    assert dask.config.get("jobqueue.pbs.account") is None  # the environment is restored


def test_rendering_a_script_leaves_no_log_directory_behind(tmp_path):
    logs = tmp_path / "job-logs"
    script = job_script({"kind": "slurm", "options": {"cores": 1, "memory": "1GB", "log_directory": str(logs)}})
    assert f"#SBATCH -o {logs}/dask-worker-%J.out" in script
    assert not logs.exists()
    logs.mkdir()
    (logs / "old.out").write_text("kept")
    job_script({"kind": "slurm", "options": {"cores": 1, "memory": "1GB", "log_directory": str(logs)}})
    assert (logs / "old.out").read_text() == "kept"


def test_jobqueue_kinds_all_render():
    # every advertised kind renders a script from the same minimal options
    for kind in JOBQUEUE_KINDS:
        options = {"cores": 1, "memory": "1GB"}
        options.update({"htcondor": {"disk": "1GB"}, "oar": {"memory_per_core_property_name": "m"}}.get(kind, {}))
        script = job_script({"kind": kind, "options": options, "dashboard": False})
        assert "distributed.cli.dask_worker" in script, kind


def test_cluster_script_command_prints_the_script(capsys, tmp_path):
    run_config = tmp_path / "run.yaml"
    run_config.write_text(
        "cluster:\n  kind: slurm\n  jobs: 3\n  options: {cores: 2, memory: 4GB, queue: fromfile, walltime: '00:10:00'}\n"
    )
    rc = main([
        "cluster-script", "--config", str(run_config), "--cores", "8", "--memory", "16GB",
        "--walltime", "02:00:00", "--account", "acc", "--option", "job_extra_directives=[--exclusive]",
        "--option", "job_script_prologue=module load python",
    ])
    out, err = capsys.readouterr()
    assert rc == 0
    assert out.startswith("#!/usr/bin/env bash")
    for line in ("#SBATCH -p fromfile", "#SBATCH -A acc", "#SBATCH --cpus-per-task=8", "#SBATCH -t 02:00:00",
                 "#SBATCH --exclusive", "module load python"):
        assert line in out.splitlines(), line
    assert "3 job(s)" in err
    rc = main(["cluster-script", "--cluster", "pbs", "--cores", "1", "--memory", "1GB", "--option", "env_extra=[x]"])
    assert rc == 2
    assert "use 'job_script_prologue'" in capsys.readouterr().err


@pytest.mark.parametrize("name, kind", [("slurm", "slurm"), ("pbs", "pbs")])
def test_bundled_hpc_workflows_load_and_render(name, kind, capsys):
    from pathlib import Path

    from shera_dask.config import load_config

    path = Path(__file__).resolve().parents[1] / "workflows" / f"{name}.yaml"
    cluster = load_config(path).cluster_config()
    assert cluster.kind == kind
    assert main(["cluster-script", str(path)]) == 0
    script = capsys.readouterr().out
    for line in cluster.options["job_script_prologue"]:
        assert line in script.splitlines()
    assert f"--nworkers {cluster.options['processes']}" in script


# ------------------------------------------------------------ live clients
def _square(x):
    return x * x


def _profiler_enabled():
    import dask

    return bool(dask.config.get("distributed.worker.profile.enabled"))


def test_local_client_has_the_configured_workers_and_closes():
    cfg = ClusterConfig.from_dict({"workers": 2, "threads_per_worker": 1, "dashboard": False})
    with open_client(cfg, quiet=True) as client:
        info = client.scheduler_info(n_workers=-1)["workers"]
        assert sorted(w["nthreads"] for w in info.values()) == [1, 1]
        pids = set(client.run(os.getpid).values())
        assert len(pids) == 2 and os.getpid() not in pids  # separate processes
        assert sum(client.gather(client.map(_square, range(10)))) == 285
        assert dashboard_link(client) is None
        assert describe(client) == "LocalCluster: 2 workers, 2 threads, dashboard off"
        # no dashboard, no statistical profiler in the workers (it costs them 3-7% of their CPU time)
        assert set(client.run(_profiler_enabled).values()) == {False}
        cluster = client.cluster
    assert client.status == "closed"
    assert cluster.status.name == "closed"


def test_local_dashboard_link_follows_bokeh():
    import importlib.util

    with open_client({"workers": 1, "dashboard": True}, quiet=True) as client:
        link = dashboard_link(client)
        if importlib.util.find_spec("bokeh") is None:
            assert link is None
        else:
            assert re.fullmatch(r"http://[\w.\-]+:\d+/status", link)


def test_address_client_uses_an_existing_scheduler(capsys):
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=":0") as cluster:
        cfg = ClusterConfig.from_dict({"kind": cluster.scheduler_address})
        with open_client(cfg) as client:
            assert client.cluster is None
            assert client.submit(_square, 7).result() == 49
            assert describe(client).startswith(f"scheduler at {cluster.scheduler_address}: 1 worker, 1 thread")
        assert "shera-dask: scheduler at" in capsys.readouterr().err
        # the scheduler someone else started survives our client
        with Client(cluster) as other:
            assert other.submit(_square, 3).result() == 9


def test_unreachable_scheduler_is_a_config_error():
    cfg = ClusterConfig.from_dict({"kind": "tcp://127.0.0.1:1", "connect_timeout": 0.5})
    with pytest.raises(ConfigError, match=r"cannot reach scheduler at tcp://127\.0\.0\.1:1: "):
        with open_client(cfg, quiet=True):
            pass


def test_scheduler_without_workers_times_out_clearly():
    with LocalCluster(n_workers=0, processes=False, dashboard_address=":0") as cluster:
        cfg = ClusterConfig.from_dict({"kind": cluster.scheduler_address, "worker_timeout": 0.5})
        with pytest.raises(ConfigError, match="no Dask worker joined the scheduler at .* within 0.5 s"):
            with open_client(cfg, quiet=True):
                pass
