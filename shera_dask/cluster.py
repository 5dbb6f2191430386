"""Where the workflow's tasks run: a local cluster, an existing scheduler, or a batch system.

:func:`open_client` turns the run configuration's ``cluster:`` section (a
:class:`~shera_dask.config.ClusterConfig`) into a connected :class:`distributed.Client` and
tears everything down on exit.  Three kinds are supported:

``local``
    a :class:`distributed.LocalCluster` of ``workers`` processes with
    ``threads_per_worker`` threads each (default 2 × 1: the numerical kernels
    are single threaded, so processes are what scales).
``tcp://HOST:PORT`` (any scheduler address)
    connect to a scheduler somebody else started (``dask scheduler`` plus
    ``dask worker``, or a cluster on another machine).
``slurm``, ``pbs``, ``sge``, ``lsf``, ``htcondor``, ``oar``, ``moab``
    a dask-jobqueue cluster: every batch job runs one or more Dask workers.
    Job options come from the standard Dask configuration
    (``jobqueue.<kind>`` in ``~/.config/dask/jobqueue.yaml`` or
    ``DASK_JOBQUEUE__<KIND>__<OPTION>`` environment variables), overridden
    by :attr:`ClusterConfig.options`.  The number of jobs is fixed
    (``jobs``) or adaptive (``min_jobs`` .. ``max_jobs``).

The section itself is checked by :mod:`shera_dask.config.cluster`.
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import os
import signal
import sys
import threading
from typing import Any, Iterator

import dask
import dask.bag as db
import dask.config
from distributed import Client, LocalCluster
from distributed import progress as show_progress

from .config.cluster import (
    JOBQUEUE_KINDS,
    ClusterConfig,
    check_submit_command,
    cluster_class,
    jobqueue_kwargs,
)
from .errors import ConfigError


def _jobqueue_cluster(config: ClusterConfig, kwargs: dict | None = None):
    cls = cluster_class(config.kind)
    if kwargs is None:
        kwargs = jobqueue_kwargs(config)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError, RuntimeError) as exc:
        # e.g. an `interface` this machine does not have: "Cluster failed to start: 'ib0' is not ..."
        raise ConfigError(f"cannot set up a {JOBQUEUE_KINDS[config.kind]}: {exc}") from None


def job_script(config: ClusterConfig) -> str:
    """The batch job script ``config`` would submit, without submitting anything.

    A scheduler is started in this process (on 127.0.0.1, unless
    ``scheduler_options`` say otherwise) only to fill in its address, and
    closed before returning; the address in the script is therefore a
    placeholder for the one a real run will have.
    """
    if isinstance(config, dict):
        config = ClusterConfig.from_dict(config)
    kwargs = jobqueue_kwargs(config)
    scheduler_options = kwargs["scheduler_options"]
    if "host" not in scheduler_options and "interface" not in scheduler_options:
        # bind the throwaway scheduler to loopback: the workers' `interface`
        # (ib0, ...) need not exist on the machine that renders the script
        scheduler_options["host"] = "127.0.0.1"
    # dask-jobqueue creates log_directory when the cluster is built: a script
    # that is only printed should leave no directory behind
    log_directory = kwargs.get("log_directory") or dask.config.get(
        f"jobqueue.{config.kind}.log-directory", None
    )
    created = None
    if log_directory:
        created = os.path.expanduser(os.path.expandvars(str(log_directory)))
        if os.path.exists(created):
            created = None
    cluster = _jobqueue_cluster(config, kwargs)
    try:
        return cluster.job_script()
    finally:
        cluster.close()
        if created is not None:
            with contextlib.suppress(OSError):
                os.rmdir(created)


# ------------------------------------------------------------------ clients

def _local_cluster(config: ClusterConfig):
    kwargs: dict[str, Any] = dict(
        n_workers=config.workers,
        threads_per_worker=config.threads_per_worker,
        processes=True,
        # the scheduler's HTTP server (metrics, health) always starts: on a free
        # port, so that concurrent runs never compete for 8787
        dashboard_address=":0",
        scheduler_kwargs={"dashboard": config.dashboard},
        silence_logs=logging.ERROR,
    )
    if config.memory_limit is not None:
        kwargs["memory_limit"] = config.memory_limit
    # The workers' statistical profiler (a thread sampling every 10 ms) costs 3-7% of a worker's
    # CPU time here and is seen only on the dashboard: keep it only where a dashboard runs.
    # (The nanny hands this configuration to the worker processes it starts and restarts.)
    preload = [*(dask.config.get("distributed.worker.preload", default=None) or []), __name__]
    with dask.config.set({"distributed.worker.profile.enabled": bool(config.dashboard and _bokeh_available()),
                          "distributed.worker.preload": preload}):
        return LocalCluster(**kwargs)


def dask_setup(worker) -> None:  # noqa: ARG001 - the preload hook's signature
    """Worker preload (``distributed.worker.preload: [shera_dask.cluster]``): ignore Ctrl-C.

    Ctrl-C in a terminal signals the whole process group: each local worker would print a
    KeyboardInterrupt traceback.  The shera-dask process handles it and closes the cluster.
    Runs in the worker process's main thread, as signal handlers must.
    """
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def _bokeh_available() -> bool:
    return importlib.util.find_spec("bokeh") is not None


def _wait_for_worker(client, config: ClusterConfig, where: str) -> None:
    try:
        client.wait_for_workers(1, timeout=config.worker_timeout)
    except (TimeoutError, OSError) as exc:
        raise ConfigError(
            f"no Dask worker joined {where} within {config.worker_timeout:g} s ({exc or 'timed out'})"
        ) from None




def _scale_and_submit(cluster, jobs: int, kind: str) -> None:
    """``cluster.scale(jobs=jobs)`` and wait for the submissions; a refusal is a ConfigError.

    dask-jobqueue submits in the background and only logs a failed ``sbatch``
    / ``qsub``.  Scaling from inside the cluster's event loop and awaiting its
    state update there (before the update ``scale`` queues can start) reports
    the batch system's refusal at once instead of after ``worker_timeout``.
    """
    correct_state = getattr(cluster, "_correct_state", None)
    if correct_state is None:  # a distributed without this internal: fall back to the timeout
        cluster.scale(jobs=jobs)
        return

    async def scale_and_wait():
        cluster.scale(jobs=jobs)
        await correct_state()

    try:
        cluster.sync(scale_and_wait)
    except RuntimeError as exc:
        detail = " ".join(line.strip() for line in str(exc).splitlines() if "error" in line.lower())
        raise ConfigError(f"{kind} refused the job submission: {detail or exc}") from None


@contextlib.contextmanager
def open_client(config: ClusterConfig, *, quiet: bool = False) -> Iterator[Any]:
    """A connected :class:`distributed.Client` for ``config``; closes everything on exit.

    Parameters
    ----------
    config : ClusterConfig or dict
        The ``cluster:`` section.
    quiet : bool
        Do not print the one-line description of the cluster to stderr.

    Raises
    ------
    ConfigError
        When a scheduler cannot be reached, no worker arrives within
        ``config.worker_timeout`` seconds, or the batch-system options are
        incomplete.
    """
    if not isinstance(config, ClusterConfig):
        config = ClusterConfig.from_dict(config)
    cluster = None
    client = None
    try:
        if config.is_local:
            cluster = _local_cluster(config)
            client = Client(cluster)
        elif config.is_address:
            try:
                client = Client(config.kind, timeout=config.connect_timeout)
            except (OSError, TimeoutError) as exc:
                raise ConfigError(f"cannot reach scheduler at {config.kind}: {exc}") from None
            _wait_for_worker(client, config, f"the scheduler at {config.kind}")
        else:
            check_submit_command(config.kind)
            cluster = _jobqueue_cluster(config)
            if config.min_jobs is not None:
                cluster.adapt(minimum_jobs=config.min_jobs, maximum_jobs=config.max_jobs)
            else:
                _scale_and_submit(cluster, config.jobs or 1, config.kind)
            client = Client(cluster)
            _wait_for_worker(
                client, config, f"the {config.kind} cluster (are the jobs queued? see the job logs)"
            )
        if not config.is_address:
            # the scheduler runs in this process: its dashboard exists only if
            # it was asked for and bokeh is importable here
            client.shera_dashboard = bool(config.dashboard and _bokeh_available())
        if not quiet:
            print(f"shera-dask: {describe(client)}", file=sys.stderr)
        yield client
    finally:
        if client is not None:
            with contextlib.suppress(Exception):
                client.close()
        if cluster is not None:
            with contextlib.suppress(Exception):
                cluster.close()


def dashboard_link(client) -> str | None:
    """URL of the Dask dashboard of ``client``'s scheduler, or ``None`` when it has none.

    A client from :func:`open_client` knows whether its dashboard was started
    (``dashboard: false``, or ``bokeh`` not installed, give ``None``); for
    another client the scheduler's HTTP service is reported.
    """
    if getattr(client, "shera_dashboard", True) is False:
        return None
    try:
        info = client.scheduler_info()
        port = info.get("services", {}).get("dashboard")
    except Exception:
        return None
    if not port:
        return None
    address = info.get("address") or client.scheduler.address
    host = address.split("://", 1)[-1].rsplit(":", 1)[0]
    if host in ("", "0.0.0.0", "[::]"):
        host = "localhost"
    return f"http://{host}:{port}/status"


def describe(client) -> str:
    """One line: the kind of cluster, its workers and threads, and the dashboard."""
    cluster = getattr(client, "cluster", None)
    if cluster is None:
        kind = f"scheduler at {client.scheduler.address}"
    else:
        kind = type(cluster).__name__
    try:
        workers = client.scheduler_info(n_workers=-1).get("workers", {})
    except TypeError:  # older distributed without n_workers
        workers = client.scheduler_info().get("workers", {})
    threads = sum(w.get("nthreads", 0) for w in workers.values())
    link = dashboard_link(client)
    return (
        f"{kind}: {len(workers)} worker{'s' if len(workers) != 1 else ''}, {threads} thread"
        f"{'s' if threads != 1 else ''}, dashboard {link or 'off'}"
    )


def compute_batches(client, function, batches, *args, progress: bool = True) -> list:
    """``[function(batch, *args) for batch in batches]`` on the cluster, one task per batch.

    Parameters
    ----------
    client : distributed.Client
    function : callable
        A batch task (:func:`shera_dask.workflow.process_batch`, :func:`shera_dask.remeasure.measure_chunk`).
    batches : list of (start, stop)
        Galaxy index ranges, one task each.
    *args
        The task's other arguments, the same for every batch.
    progress : bool
        Show distributed's progress bar (on stderr) while the tasks run.

    Returns
    -------
    list
        The tasks' results, in the order of ``batches``.
    """
    bag = db.from_sequence(batches, partition_size=1).map(function, *args)
    future = client.compute(bag)
    if progress:
        show_progress(future)
        print(file=sys.stderr)
    return future.result()
