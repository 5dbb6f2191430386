"""The ``cluster:`` section: where a run's tasks run, checked against dask-jobqueue.

:class:`ClusterConfig` holds the section (every bad value a
:class:`~shera_dask.errors.ConfigError` naming its key); :func:`jobqueue_kwargs` turns a batch
system's section into the keyword arguments of its dask-jobqueue cluster class, checking them
against the class's signature and the Dask configuration.  Starting and connecting the cluster is
:mod:`shera_dask.cluster`'s.

Only the current dask-jobqueue parameter names are accepted
(``job_extra_directives``, ``job_script_prologue``, ``worker_extra_args``,
``job_directives_skip``, ``account``); the deprecated ones are refused with a
message naming their replacement.
"""

from __future__ import annotations

import importlib
import inspect
import re
import shutil
from dataclasses import asdict, dataclass, field
from typing import Any

import dask.config

from ..errors import UNSET, ConfigError

#: batch systems reachable through dask-jobqueue: kind -> cluster class name
JOBQUEUE_KINDS = {
    "slurm": "SLURMCluster",
    "pbs": "PBSCluster",
    "sge": "SGECluster",
    "lsf": "LSFCluster",
    "htcondor": "HTCondorCluster",
    "oar": "OARCluster",
    "moab": "MoabCluster",
}


#: deprecated dask-jobqueue names -> current ones
DEPRECATED_OPTIONS = {
    "job_extra": "job_extra_directives",
    "env_extra": "job_script_prologue",
    "extra": "worker_extra_args",
    "header_skip": "job_directives_skip",
    "project": "account",
}


#: batch systems whose job class calls the accounting project ``project``;
#: ``account`` is translated for them
_ACCOUNT_IS_PROJECT = {"sge", "lsf", "oar"}


#: options that must be lists of strings (a single string is accepted and wrapped)
_LIST_OPTIONS = {"job_script_prologue", "worker_extra_args", "job_directives_skip"}


#: cluster-level keywords JobQueueCluster accepts besides the job class's ones
_CLUSTER_OPTIONS = {
    "scheduler_options",
    "shared_temp_directory",
    "protocol",
    "security",
    "interface",
    "name",
    "silence_logs",
}


#: ``scheduler_options`` are set by shera-dask through ``dashboard``; this
#: keyword is owned by the cluster and would be refused by dask-jobqueue
_REFUSED_OPTIONS = {
    "dashboard_address": "set cluster.dashboard (true/false) or "
    "cluster.options.scheduler_options.dashboard_address",
    "host": "use cluster.options.scheduler_options.host",
    "n_workers": "use cluster.jobs, or cluster.min_jobs/max_jobs",
}


_ADDRESS = re.compile(r"^([a-z][a-z0-9+]*://\S+|[\w.\-]+:\d+)$")


_FIELDS = (
    "kind",
    "workers",
    "threads_per_worker",
    "memory_limit",
    "jobs",
    "min_jobs",
    "max_jobs",
    "options",
    "dashboard",
    "connect_timeout",
    "worker_timeout",
)


@dataclass
class ClusterConfig:
    """The run configuration's ``cluster:`` section.

    Attributes
    ----------
    kind : str
        ``"local"``, a scheduler address (``"tcp://HOST:PORT"``) or a batch
        system (one of :data:`JOBQUEUE_KINDS`).
    workers : int
        Number of local worker processes (``kind="local"`` only).
    threads_per_worker : int
        Threads per local worker.
    memory_limit : str or None
        Memory limit per local worker (``"2GB"``); ``None`` lets Dask share the
        machine's memory between the workers.
    jobs : int or None
        Batch systems: a fixed number of jobs.  When neither ``jobs`` nor
        ``min_jobs``/``max_jobs`` is given, one job is submitted.
    min_jobs, max_jobs : int or None
        Batch systems: adaptive scaling between these numbers of jobs.
    options : dict
        dask-jobqueue keyword arguments (``cores``, ``memory``, ``processes``,
        ``walltime``, ``queue``, ``account``, ``interface``,
        ``job_script_prologue``, ``job_extra_directives``,
        ``local_directory``, ...), overriding the Dask configuration.  Keys may
        be written with ``-`` or ``_``.  Ignored for ``local`` and addresses.
    dashboard : bool
        Start the Dask dashboard (on a free port).  It needs ``bokeh``.
    connect_timeout : float
        Seconds to wait for an existing scheduler to answer.
    worker_timeout : float
        Seconds to wait for the first worker (of an existing scheduler or of a
        batch job) before giving up with an error.
    """

    kind: str = "local"
    workers: int = 2
    threads_per_worker: int = 1
    memory_limit: str | None = None
    jobs: int | None = None
    min_jobs: int | None = None
    max_jobs: int | None = None
    options: dict = field(default_factory=dict)
    dashboard: bool = True
    connect_timeout: float = 10.0
    worker_timeout: float = 300.0

    # ------------------------------------------------------------------ build
    @classmethod
    def from_dict(cls, d: dict | str | None) -> "ClusterConfig":
        """Validate a ``cluster:`` mapping (or a bare kind string) into a config.

        Raises
        ------
        ConfigError
            On an unknown key, a value of the wrong type or range, an unknown
            kind, a deprecated or unknown dask-jobqueue option.
        """
        if d is None:
            d = {}
        if isinstance(d, ClusterConfig):
            d = asdict(d)
        if isinstance(d, str):
            d = {"kind": d}
        if not isinstance(d, dict):
            raise _cluster_error(None, f"expected a mapping or a kind string, got {type(d).__name__}", d)
        unknown = sorted(map(str, set(d) - set(_FIELDS)))
        if unknown:
            hint = ""
            if any(k.replace("-", "_") in _known_option_names() for k in unknown):
                hint = " (dask-jobqueue options such as cores/memory/walltime go under cluster.options)"
            raise _cluster_error(None, f"unknown key(s) {', '.join(map(repr, unknown))}{hint}; "
                                       f"allowed: {', '.join(_FIELDS)}")
        cfg = cls(**{k: v for k, v in d.items()})
        cfg.validate()
        return cfg

    def to_dict(self) -> dict:
        """The configuration as a plain (YAML/JSON-serialisable) dictionary."""
        return asdict(self)

    # --------------------------------------------------------------- validate
    @property
    def is_local(self) -> bool:
        return self.kind == "local"

    @property
    def is_address(self) -> bool:
        return not self.is_local and self.kind not in JOBQUEUE_KINDS

    @property
    def is_jobqueue(self) -> bool:
        return self.kind in JOBQUEUE_KINDS

    def validate(self) -> None:
        """Check every field in place (normalising ``kind`` and option keys)."""
        if not isinstance(self.kind, str) or not self.kind.strip():
            raise _cluster_error("kind", f"must be a non-empty string, got {self.kind!r}", self.kind)
        kind = self.kind.strip()
        if kind.lower() in ("local",) or kind.lower() in JOBQUEUE_KINDS:
            kind = kind.lower()
        elif not _ADDRESS.match(kind):
            raise _cluster_error("kind", f"{self.kind!r} is neither 'local', a scheduler address "
                                 f"(tcp://HOST:PORT) nor a batch system ({', '.join(JOBQUEUE_KINDS)})", self.kind)
        self.kind = kind
        _check_int("workers", self.workers, 1)
        _check_int("threads_per_worker", self.threads_per_worker, 1)
        for name in ("jobs", "min_jobs", "max_jobs"):
            value = getattr(self, name)
            if value is not None:
                _check_int(name, value, 0 if name == "min_jobs" else 1)
        if self.jobs is not None and (self.min_jobs is not None or self.max_jobs is not None):
            raise _cluster_error(None, "give either jobs (fixed) or min_jobs/max_jobs (adaptive), not both")
        if (self.min_jobs is None) != (self.max_jobs is None):
            raise _cluster_error(None, "adaptive scaling needs both min_jobs and max_jobs")
        if self.min_jobs is not None and self.min_jobs > self.max_jobs:
            raise _cluster_error("min_jobs", f"({self.min_jobs}) exceeds cluster.max_jobs ({self.max_jobs})",
                                 self.min_jobs)
        if self.memory_limit is not None and not isinstance(self.memory_limit, (str, int)):
            raise _cluster_error("memory_limit", f"must be a string such as '2GB', got {self.memory_limit!r}",
                                 self.memory_limit)
        if not isinstance(self.dashboard, bool):
            raise _cluster_error("dashboard", f"must be true or false, got {self.dashboard!r}", self.dashboard)
        for name in ("connect_timeout", "worker_timeout"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value <= 0:
                raise _cluster_error(name, f"must be a positive number of seconds, got {value!r}", value)
        if self.options is None:
            self.options = {}
        if not isinstance(self.options, dict):
            raise _cluster_error("options", f"must be a mapping, got {type(self.options).__name__}", self.options)
        self.options = _normalised_options(self.options)
        if self.is_jobqueue and jobqueue_module(required=False) is not None:
            _check_options(self.kind, self.options)


def _cluster_error(key: str | None, message: str, value: Any = UNSET, *, colon: bool = False) -> ConfigError:
    """The error of cluster key ``key`` (None: the section itself), keyed locally.

    A run configuration puts it under ``cluster`` (:meth:`ConfigError.under`); on its own (``shera-dask
    cluster-script``, :func:`open_client` of a mapping) it reads ``cluster.KEY message``, or
    ``cluster.KEY: message`` with ``colon`` and ``cluster: message`` for the section.
    """
    where = "cluster" if key is None else f"cluster.{key}"
    sep = ": " if colon or key is None else " "
    return ConfigError(message, key=key, value=value, text=f"{where}{sep}{message}")


def _check_int(name: str, value: Any, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise _cluster_error(name, f"must be an integer >= {minimum}, got {value!r}", value)


def _normalise_key(key: Any) -> str:
    if not isinstance(key, str):
        raise _cluster_error("options", f"keys must be strings, got {key!r}", key)
    return key.strip().replace("-", "_")


def _normalised_options(options: dict) -> dict:
    out = {}
    for key, value in options.items():
        k = _normalise_key(key)
        if k in DEPRECATED_OPTIONS:
            raise _cluster_error(f"options.{key}", f"is a deprecated dask-jobqueue name: use "
                                 f"{DEPRECATED_OPTIONS[k]!r} instead", value)
        if k in _REFUSED_OPTIONS:
            raise _cluster_error(f"options.{key}", f"is not accepted: {_REFUSED_OPTIONS[k]}", value)
        if k in _LIST_OPTIONS or k == "job_extra_directives":
            if isinstance(value, str):
                value = [value]
            if k == "job_extra_directives" and isinstance(value, dict):  # HTCondor submit attributes
                value = dict(value)
            elif not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
                raise _cluster_error(f"options.{key}", f"must be a list of strings, got {value!r}", value)
            else:
                value = list(value)
        out[k] = value
    return out


def jobqueue_module(required: bool = True):
    try:
        return importlib.import_module("dask_jobqueue")
    except ImportError:
        if required:
            raise ConfigError(
                "batch-system clusters need dask-jobqueue: pip install 'shera-dask[hpc]'"
            ) from None
        return None


def cluster_class(kind: str):
    return getattr(jobqueue_module(), JOBQUEUE_KINDS[kind])


def _accepted_options(kind: str) -> set[str]:
    """Keyword names the dask-jobqueue cluster of ``kind`` accepts."""
    cls = cluster_class(kind)
    names = set(_CLUSTER_OPTIONS)
    for klass in inspect.getmro(cls.job_cls):
        if "__init__" in vars(klass):
            names |= {
                p.name
                for p in inspect.signature(klass.__init__).parameters.values()
                if p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)
            }
    names -= {"self", "scheduler", "config_name"} | set(DEPRECATED_OPTIONS)
    if kind in _ACCOUNT_IS_PROJECT:
        names.add("account")
    return names


def _known_option_names() -> set[str]:
    if jobqueue_module(required=False) is None:
        return {"cores", "memory", "processes", "walltime", "queue", "account"}
    return set().union(*(_accepted_options(k) for k in JOBQUEUE_KINDS))


def _check_options(kind: str, options: dict) -> None:
    accepted = _accepted_options(kind)
    unknown = sorted(set(options) - accepted)
    if "account" in unknown and kind == "htcondor":
        raise _cluster_error("options.account", "HTCondor has no account option; set the accounting group "
                             "through job_extra_directives, e.g. {'accounting_group': 'GROUP'}", colon=True)
    if unknown:
        raise _cluster_error("options", f"{', '.join(map(repr, unknown))} not accepted by dask-jobqueue's "
                             f"{JOBQUEUE_KINDS[kind]}; accepted: {', '.join(sorted(accepted))}", colon=True)


def _check_dask_config(kind: str) -> None:
    """Refuse deprecated names set in the Dask configuration for ``kind``."""
    section = dask.config.get(f"jobqueue.{kind}", default={}) or {}
    for key, value in section.items():
        k = key.replace("-", "_")
        if k in DEPRECATED_OPTIONS and value not in (None, [], "") and not (
            k == "project" and kind in _ACCOUNT_IS_PROJECT
        ):
            raise ConfigError(
                f"Dask configuration jobqueue.{kind}.{key} is a deprecated dask-jobqueue name "
                f"(check ~/.config/dask/jobqueue.yaml and DASK_JOBQUEUE__ variables): "
                f"use {DEPRECATED_OPTIONS[k].replace('_', '-')!r} instead"
            )


def jobqueue_kwargs(config: ClusterConfig) -> dict:
    """Keyword arguments for the dask-jobqueue cluster class of ``config.kind``.

    Values missing from ``config.options`` are left to dask-jobqueue, which
    reads them from the Dask configuration (``jobqueue.<kind>``).  ``cores``
    and ``memory`` must be known from one or the other.
    """
    if not config.is_jobqueue:
        raise _cluster_error("kind", f"{config.kind!r} is not a batch system", config.kind)
    _check_options(config.kind, config.options)
    _check_dask_config(config.kind)
    kwargs = dict(config.options)
    needed_options = ("cores", "memory", "disk") if config.kind == "htcondor" else ("cores", "memory")
    for needed in needed_options:
        if kwargs.get(needed) is None and dask.config.get(f"jobqueue.{config.kind}.{needed}", None) is None:
            raise _cluster_error(f"options.{needed}", f"is required for kind {config.kind!r} (or set "
                                 f"jobqueue.{config.kind}.{needed} in ~/.config/dask/jobqueue.yaml)")
    if config.kind in _ACCOUNT_IS_PROJECT and "account" in kwargs:
        kwargs["project"] = kwargs.pop("account")
    scheduler_options = dict(
        kwargs.pop("scheduler_options", None)
        or dask.config.get(f"jobqueue.{config.kind}.scheduler-options", default={})
        or {}
    )
    scheduler_options.setdefault("dashboard_address", ":0")
    scheduler_options.setdefault("dashboard", config.dashboard)
    kwargs["scheduler_options"] = scheduler_options
    if not config.dashboard:
        # as on local clusters (see _local_cluster): without a dashboard nobody sees the workers'
        # profiler, which costs 3-7% of their CPU time; a prologue from the Dask configuration is kept
        prologue = kwargs.get("job_script_prologue")
        if prologue is None:
            prologue = dask.config.get(f"jobqueue.{config.kind}.job-script-prologue", default=None) or []
        kwargs["job_script_prologue"] = [*prologue, NO_WORKER_PROFILER]
    return kwargs


#: the job-script line that turns the workers' statistical profiler off
NO_WORKER_PROFILER = "export DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False"


def check_submit_command(kind: str) -> None:
    """Refuse a batch system whose submit command (sbatch, qsub, ...) is not on PATH, before anything starts."""
    job_cls = getattr(cluster_class(kind), "job_cls", None)
    command = str(getattr(job_cls, "submit_command", "") or "").split()
    if command and shutil.which(command[0]) is None:
        raise _cluster_error("kind", f"{kind!r}: the batch system's submit command {command[0]!r} was not found on "
                             f"PATH; run shera-dask where {command[0]} works (the cluster's login node), or choose "
                             "another cluster (--cluster local, or a scheduler address tcp://HOST:PORT)", kind)
