"""Shared test set-up.  Its presence puts tests/ on sys.path, so that test files in sub-folders
(tests/measurement/) import the helpers here: ``from extras import require`` (a missing test extra
fails in CI instead of skipping), ``analytic``, ``galsim_truth``, ``hsm_samples``."""

import pytest


@pytest.fixture(scope="module")
def client2():
    """A local cluster of 2 worker processes, one per test module that asks for it."""
    from shera_dask.cluster import open_client
    from shera_dask.config import ClusterConfig

    with open_client(ClusterConfig(workers=2, dashboard=False), quiet=True) as client:
        yield client


@pytest.fixture(scope="module")
def client():
    """A 1-worker, 1-thread in-process cluster, one per test module that asks for it: its tasks run in
    the test's process (cheap to start; monkeypatches reach them)."""
    from distributed import Client

    with Client(processes=False, n_workers=1, threads_per_worker=1, dashboard_address=None) as c:
        yield c
