"""Where the batches run: the cluster started beside the planning, the workers' warm-up, stage lines."""

from __future__ import annotations

import asyncio
import importlib
import sys
from concurrent.futures import ThreadPoolExecutor

from distributed import WorkerPlugin

from .. import store, store_chunks  # noqa: F401 - a worker warming up (_warm) loads zarr and the raw chunk writer
from ..cluster import open_client
from ..config import RunConfig
from ..measurement.estimators import plugin_problems
from .batch import (
    cached_catalog,
    galaxy_frame,
    process_setup,
    read_galaxies,
    run_rows,
    simulate_galaxy,
)


def _warm(config: RunConfig) -> None:
    """Import everything a batch uses and load its compiled code, by simulating one galaxy (discarded)."""
    config, conditions, jac, shared = process_setup(config)
    catalog = cached_catalog(config.catalog)
    rows = run_rows(config, len(catalog))[:1]
    groups = config.estimator_groups()  # with the plugins' extra outputs, as the batches measure them

    with plugin_problems():  # the batches report what a plugin does; the discarded galaxy says nothing
        for (galaxy, _), given in zip(read_galaxies(catalog, rows), conditions.for_batch(catalog, rows, [0])):
            if galaxy is not None and given.target is not None and given.noise is not None:
                psf_image = shared[1] if shared else given.target.image(config.target.stamp_size)
                jac_k, frame = galaxy_frame(given, jac)
                simulate_galaxy(galaxy, config, given.target, given.noise, jac_k, psf_image, groups, frame)


def _warm_up_plugin(config: RunConfig):
    class WarmUp(WorkerPlugin):
        """Runs :func:`_warm` when a worker starts or joins (off the worker's event loop)."""

        name = "shera-dask-warm-up"

        def __init__(self, config: RunConfig):
            self.config = config

        async def setup(self, worker):
            def warm():
                try:
                    _warm(self.config)
                except Exception:  # noqa: BLE001 - best effort: the batches report real errors
                    pass

            await asyncio.get_running_loop().run_in_executor(None, warm)

    return WarmUp(config)


def warm_up(client, config: RunConfig) -> None:
    """Warm every worker of ``client`` up for the run ``config``; returns when they are warm.

    A new worker process spends ~2 s importing the numerical modules and
    loading their compiled (numba) code on its first galaxy.  This runs that
    first galaxy (the run's first, discarded) on every worker now, and on
    every worker that joins later (batch-system jobs, restarted workers),
    through a worker plugin.  :func:`run` calls it from the thread that
    starts its cluster, so that it overlaps with the client's planning.
    Errors are ignored here (the batches report them).
    """
    client.register_plugin(_warm_up_plugin(config))


#: modules whose compiled (numba, ``cache=True``) functions a batch runs
COMPILED_MODULES = ("shera_dask.kernel.deconvolution", "shera_dask.kernel.reconvolution", "shera_dask.stamps",
                    "shera_dask.measurement.adaptive_kernels", "shera_dask.measurement.shapelets")


def compiled_code_cached() -> bool | None:
    """Whether numba's on-disk cache holds every compiled function of :data:`COMPILED_MODULES` for
    their current source (then a worker loads them in ~2 s instead of compiling them for ~30 s);
    None where that cannot be told (numba's cache internals changed).  Workers on this machine
    share this cache; remote workers have their own."""
    try:
        # numba's private API: inside the try, so that a numba without it makes this unknown
        from numba.core.registry import CPUDispatcher

        for name in COMPILED_MODULES:
            module = importlib.import_module(name)
            for value in vars(module).values():
                cache = getattr(value, "_cache", None)
                if isinstance(value, CPUDispatcher) and value.__module__ == name and hasattr(cache, "_cache_file") \
                        and not cache._cache_file._load_index():   # missing, or of another source
                    return False
    except Exception:  # noqa: BLE001 - private numba API: unknown, not an error
        return None
    return True


class ClusterInBackground:
    """The run's own cluster, started and warmed up (:func:`warm_up`) in a thread while the client plans."""

    def __init__(self, config: RunConfig, quiet: bool):
        self._context = _open_client(config, quiet)
        self._quiet = quiet
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="shera-dask-cluster")
        self._started = self._pool.submit(self._start, config)

    def _start(self, config: RunConfig):
        client = self._context.__enter__()
        try:
            if compiled_code_cached() is not True:  # the workers compile it in their warm-up: a long silence
                print_stage(not self._quiet, "compiling the measurement kernels on the workers (first run after an "
                                        "install or update only, ~30 s)...")
            warm_up(client, config)
        except Exception:  # noqa: BLE001 - warming up is an optimisation
            pass
        return client

    def client(self):
        """The connected client (waits for the start; raises what the start raised)."""
        return self._started.result()

    def close(self) -> None:
        """Close the cluster (after waiting for its start to finish)."""
        self._pool.shutdown(wait=True)
        if self._started.exception() is None:  # a failed start has cleaned up after itself
            self._context.__exit__(None, None, None)


# ------------------------------------------------------------------ client side


def print_stage(progress: bool, message: str) -> None:
    """One line on stderr saying what the run is doing (a long phase is never silent)."""
    if progress:
        print(f"shera-dask: {message}", file=sys.stderr, flush=True)


def cluster_stage_line(cluster) -> str:
    if cluster.is_address:
        return f"connecting to the scheduler at {cluster.kind}"
    if cluster.is_local:
        return f"starting a local cluster of {cluster.workers} worker(s)"
    return f"submitting the {cluster.kind} job(s) and waiting for the first worker"


def _open_client(config: RunConfig, quiet: bool):
    return open_client(config.cluster_config(), quiet=quiet)
