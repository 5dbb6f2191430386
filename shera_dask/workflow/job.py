"""The run itself: plan, start the cluster, compute the batches, finalize, calibrate (``shera-dask run``)."""

from __future__ import annotations

import json
import os
import sys
import time
import warnings
from collections.abc import Mapping
from pathlib import Path

import dask

from ..calibration import rotation_pair_problem
from ..catalog import open_catalog
from ..cluster import compute_batches
from ..config import RunConfig, load_config
from ..inputs import check_unchanged, input_digests
from ..interrupts import DeferredInterrupts
from ..lock import store_lock
from ..replacement import (
    discard_replacement,
    dropped_groups,
    failure_note,
    plan_output,
    swap_in,
)
from ..store import (
    clear_calibration,
    create_store,
    finalize,
    measurement_group,
    store_attrs,
)
from .batch import process_batch
from .plan import (
    HASH_STAGE_BYTES,
    all_completed,
    batches_completed,
    check_layout_version,
    check_results_revision,
    check_resume,
    check_writable,
    prepare_repair,
    refuse_metadata_only,
    root_attrs,
    store_layout_for,
    verified_inputs,
    with_stored_batch_size,
)
from .runtime import ClusterInBackground, cluster_stage_line, print_stage
from .summary import RunSummary, dashboard_of, summarise_run


def run(config: RunConfig | Mapping | str | os.PathLike, *, resume: bool = False, overwrite: bool = False,
        progress: bool = True, client=None) -> RunSummary:
    """Run (or complete) a simulation and write its Zarr store ``config.out``: what ``shera-dask run`` does.

    Parameters
    ----------
    config : RunConfig or Mapping or str or os.PathLike
        The run: a configuration, or what :func:`shera_dask.config.load_config` reads one
        from (a mapping of its keys, a YAML or JSON file).
    resume : bool
        Complete an existing store of the same configuration, skipping its
        finished batches and recomputing its damaged ones (:mod:`shera_dask.integrity`).
    overwrite : bool
        Replace an existing shera-dask store at ``config.out``: the new store is built
        beside it and swapped in once complete (:mod:`shera_dask.replacement`); the old
        one stays untouched until then.  With ``resume``: complete such a replacement.
    progress : bool
        Print the dashboard address and a progress bar to the terminal.
    client : distributed.Client, optional
        Use this client (its workers are not warmed up); by default a cluster is
        started from ``config.cluster`` (:func:`shera_dask.cluster.open_client`), in a
        thread while the run is planned, its workers are warmed up (:func:`warm_up`),
        and it is closed at the end.

    Returns
    -------
    RunSummary
        What the run did; ``str(summary)`` is what ``shera-dask run`` prints, ``summary.store``
        the store's path, ``summary.calibration`` the noiseless fit of the default cuts.

    Raises
    ------
    ConfigError
        Bad configuration, an existing output without ``resume``/``overwrite``,
        a resume with a different configuration or changed input files, an
        unreachable scheduler.
    StoreLocked
        Another shera-dask process writes the store (:mod:`shera_dask.lock`).

    An exception leaving a replacement unfinished carries its
    :class:`~shera_dask.replacement.OutputPlan` as ``exc.output_plan`` (the command
    line says where each store is and how to finish or discard the replacement).
    """
    t0 = time.perf_counter()
    if not isinstance(config, RunConfig):
        config = load_config(config)
    config.validate()
    _warn_uncalibrated(config)
    store_path = Path(config.out).expanduser().resolve()
    plan = None
    try:
        # Ctrl-C is taken at checkpoints and in the waits only (never inside an import, for one)
        with DeferredInterrupts() as interrupts:
            # the lock comes first: nothing is created or deleted without it, and it is held through the swap
            with store_lock(store_path, "run", shown=config.out):
                plan = plan_output(store_path, resume=resume, overwrite=overwrite, shown=config.out)
                summary = _run_planned(config, plan, progress, client, t0, interrupts)
            interrupts.check()
            return summary
    except BaseException as exc:
        if plan is not None:
            exc.output_plan = plan
            note = failure_note(plan, ["shera-dask", "run", "--out", config.out])
            if note and not isinstance(exc, KeyboardInterrupt):
                exc.add_note(note)
        raise


def _warn_uncalibrated(config: RunConfig) -> None:
    """One warning when the run's rotations leave it without a shear calibration (images only)."""
    problem = rotation_pair_problem(config.rotations)
    if problem is not None:
        warnings.warn(f"this run makes and measures the images but computes no shear calibration: {problem}",
                      UserWarning, stacklevel=3)


def _run_planned(config: RunConfig, plan, progress: bool, client, t0: float, interrupts) -> RunSummary:
    build = str(plan.build)
    # every input is checked before anything is written: a failure up to the cluster start
    # leaves the output path as it was (no skeleton store, an overwritten store intact)
    if plan.resumes:
        config = with_stored_batch_size(build, config)
    refuse_metadata_only(config.catalog)
    report = None
    if plan.resumes and all_completed(build):
        report = verified_inputs(build, plan, config)  # nothing to do unless damaged: then no cluster is started
    background = None

    def start_cluster():
        """Start the run's own cluster: after every cheap check, so that a bad input never waits for it."""
        nonlocal background
        if client is None and background is None and not (report is not None and not report.damage):
            # the cluster starts (and its workers warm up) in a thread while this one plans the run
            print_stage(progress, cluster_stage_line(config.cluster_config()))
            background = ClusterInBackground(config, not progress)

    try:
        interrupts.check()
        print_stage(progress, f"opening the catalogue {config.catalog!r}")
        catalog = open_catalog(config.catalog)
        conditions = config.conditions()
        groups = config.estimator_groups()
        interrupts.check()
        layout = store_layout_for(config, catalog, conditions.noise, groups)
        config.check_catalog(catalog, layout.catalog_index)
        batches = layout.batches()
        if plan.resumes:
            check_resume(build, config, layout)
            check_writable(build, plan.shown_build)
        start_cluster()
        dropped = dropped_groups(plan, [est.name for est, _ in groups])
        if dropped:
            warnings.warn(f"the replacement of {plan.shown} will not have the old store's {', '.join(dropped)} "
                          "(the old store stays untouched until the new one is complete)", UserWarning, stacklevel=3)

        def announce(n_files, n_bytes):
            if n_bytes > HASH_STAGE_BYTES:  # a long phase is never silent
                print_stage(progress, f"hashing {n_files} input files ({n_bytes / 1e9:.1f} GB)")

        damaged, unfinished, creation = set(), [], []
        if plan.resumes:
            if report is None:
                report = verified_inputs(build, plan, config)
            done = batches_completed(build, batches)
            unfinished = [k for k, b in enumerate(batches) if not done[k]]
            group_names = {""} | {measurement_group(est.name) for est, _ in groups}
            damaged = report.damaged_batches(group_names)
            todo = [b for k, b in enumerate(batches) if k in damaged or k in unfinished]
            creation = [d for d in report.damage if d.batch is None and d.group in group_names]
            if todo or creation:
                check_results_revision(build)
                check_layout_version(build)
                check_unchanged(plan.shown_build, store_attrs(build),
                                input_digests(config, catalog, layout.catalog_index, announce=announce))
        else:
            todo = list(batches)
        interrupts.check()
        print_stage(progress, f"{layout.n_galaxies} galaxies in {len(batches)} batch(es) of {layout.batch_size}"
               + (f", {len(todo)} to compute" if plan.resumes else "")
               + (f" ({len(damaged)} damaged, recomputed)" if damaged else ""))
        attrs = None
        if not plan.resumes:
            attrs = {**root_attrs(config, conditions, groups), "input_digests": json.dumps(
                input_digests(config, catalog, layout.catalog_index, announce=announce))}

        def start_store():
            """Create / clean the store: only once the run is about to compute."""
            if plan.resumes:
                if damaged or creation:
                    prepare_repair(build, layout, groups, batches, damaged, creation)
                cleared = clear_calibration(build) if unfinished else []
                if cleared:
                    print_stage(progress, f"removed the stale fit(s) {', '.join(cleared)} (the run changes the measurements)")
                return
            if discard_replacement(plan):
                warnings.warn(f"discarded the unfinished replacement {plan.shown_build} of an earlier --overwrite",
                              UserWarning, stacklevel=2)
            create_store(build, layout, attrs)

        interrupts.check()
        t_plan = time.perf_counter()
        tables: list = []
        dashboard = None
        if not todo:
            start_store()
            t_ready = time.perf_counter()
        elif background is not None:
            with interrupts.waiting():
                own = background.client()
            dashboard = dashboard_of(own)
            interrupts.check()
            start_store()
            t_ready = time.perf_counter()
            with interrupts.waiting():
                tables = compute_batches(own, process_batch, todo, config, build, progress=progress)
        else:
            dashboard = dashboard_of(client)
            if progress:
                print(f"shera-dask: dashboard {dashboard or 'off'}", file=sys.stderr)
            start_store()
            t_ready = time.perf_counter()
            with interrupts.waiting():
                tables = compute_batches(client, process_batch, todo, config, build, progress=progress)
    finally:
        if background is not None:
            background.close()
    t_compute = time.perf_counter()
    interrupts.check()
    finalize(build)
    swap_in(plan)
    t_finalize = time.perf_counter()

    # the summary reads the store here, not through the workers (their memory stays that of one batch)

    with dask.config.set(scheduler="threads"):
        return summarise_run(config, str(plan.target), layout, batches, todo, tables, dashboard,
                          t0, t_plan, t_ready, t_compute, t_finalize)
