"""Tests of shera_dask.config.cluster: the ``cluster:`` section and its checks against dask-jobqueue."""

from __future__ import annotations


import dask
import dask.config
import pytest

from shera_dask.cluster import job_script
from shera_dask.config.cluster import (
    DEPRECATED_OPTIONS,
    ClusterConfig,
    jobqueue_kwargs,
)
from shera_dask.errors import ConfigError, SheraError

from extras import require  # noqa: E402

require("dask_jobqueue")


# ------------------------------------------------------------ configuration
def test_defaults_are_two_single_threaded_local_workers():
    cfg = ClusterConfig.from_dict(None)
    assert (cfg.kind, cfg.workers, cfg.threads_per_worker) == ("local", 2, 1)
    assert cfg.is_local and not cfg.is_address and not cfg.is_jobqueue
    assert ClusterConfig.from_dict("SLURM").kind == "slurm"
    addr = ClusterConfig.from_dict({"kind": "tcp://10.0.0.1:8786"})
    assert addr.is_address
    assert ClusterConfig.from_dict(addr.to_dict()) == addr


@pytest.mark.parametrize(
    "section, message",
    [
        ({"kind": "kubernetes"}, "neither 'local', a scheduler address"),
        ({"workers": 0}, "cluster.workers must be an integer >= 1"),
        ({"workers": 2.5}, "cluster.workers must be an integer"),
        ({"threads_per_worker": True}, "cluster.threads_per_worker"),
        ({"kind": "slurm", "jobs": 2, "max_jobs": 4, "min_jobs": 1}, "not both"),
        ({"kind": "slurm", "max_jobs": 4}, "needs both min_jobs and max_jobs"),
        ({"kind": "slurm", "min_jobs": 5, "max_jobs": 4}, "exceeds cluster.max_jobs"),
        ({"kind": "slurm", "jobs": 0}, "cluster.jobs must be an integer >= 1"),
        ({"cores": 4}, "go under cluster.options"),
        ({"nodes": 4}, "unknown key(s) 'nodes'"),
        ({"worker_timeout": -1}, "positive number of seconds"),
        ({"dashboard": "yes"}, "true or false"),
        ({"kind": "slurm", "options": {"cpus": 4}}, "'cpus' not accepted by dask-jobqueue's SLURMCluster"),
        ({"kind": "slurm", "options": {"job_script_prologue": [1, 2]}}, "must be a list of strings"),
        ({"kind": "slurm", "options": {"dashboard_address": ":1"}}, "cluster.dashboard"),
        ({"kind": "htcondor", "options": {"account": "x"}}, "accounting_group"),
        ({"options": []}, "cluster.options must be a mapping"),
    ],
)
def test_invalid_sections_are_refused_with_the_reason(section, message):
    with pytest.raises(ConfigError) as info:
        ClusterConfig.from_dict(section)
    assert message in str(info.value)
    assert isinstance(info.value, SheraError)


@pytest.mark.parametrize("old, new", sorted(DEPRECATED_OPTIONS.items()))
@pytest.mark.parametrize("spelling", ["underscore", "hyphen"])
def test_deprecated_jobqueue_names_are_refused_naming_the_new_one(old, new, spelling):
    key = old.replace("_", "-") if spelling == "hyphen" else old
    with pytest.raises(ConfigError, match=f"deprecated.*use '{new}'"):
        ClusterConfig.from_dict({"kind": "slurm", "options": {key: ["x"]}})


def test_deprecated_names_in_the_dask_configuration_are_refused():
    cfg = ClusterConfig.from_dict({"kind": "slurm", "options": {"cores": 1, "memory": "1GB"}})
    with dask.config.set({"jobqueue.slurm.env-extra": ["module load x"]}):
        with pytest.raises(ConfigError, match="jobqueue.slurm.env-extra.*'job-script-prologue'"):
            jobqueue_kwargs(cfg)
    # SGE/LSF/OAR call the account 'project' natively: not deprecated there
    sge = ClusterConfig.from_dict({"kind": "sge", "options": {"cores": 1, "memory": "1GB"}})
    with dask.config.set({"jobqueue.sge.project": "p1"}):
        assert "#$ -P p1" in job_script(sge)


def test_option_keys_are_normalised_and_single_strings_wrapped():
    cfg = ClusterConfig.from_dict(
        {"kind": "pbs", "options": {"job-script-prologue": "module load python", "local-directory": "/tmp"}}
    )
    assert cfg.options == {"job_script_prologue": ["module load python"], "local_directory": "/tmp"}


def test_cores_and_memory_are_required_from_options_or_dask_config():
    cfg = ClusterConfig.from_dict({"kind": "slurm", "options": {"cores": 2}})
    with pytest.raises(ConfigError, match="cluster.options.memory is required.*jobqueue.slurm.memory"):
        jobqueue_kwargs(cfg)
    with dask.config.set({"jobqueue.slurm.memory": "3GB"}):
        assert "--mem=" in job_script(cfg)
    with pytest.raises(ConfigError, match="disk is required"):
        job_script({"kind": "htcondor", "options": {"cores": 1, "memory": "1GB"}})
