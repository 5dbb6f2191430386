"""Measure an existing run's store again with one estimator (``shera-dask measure``).

The stored noiseless and noisy images of every galaxy go through the
estimator on the cluster, one task per galaxy batch (= one chunk along
``galaxy``), each task the only writer of its chunks of the group
``measurements/<name>``; the group's ``completed`` record is written last by
each task, so an interrupted measurement resumes where it stopped.  The
numbers are those the run itself would have stored for that estimator: the
same images, per-galaxy PSF (``target_psf``) and sky variance (``sky_variance``) and
one call per galaxy.  A store that kept only its noiseless images
(``store.images: noiseless``) gets noiseless measurements only.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import zarr

from .cluster import compute_batches, open_client
from .config import RunConfig
from .errors import ConfigError, DataError, InputError, command_line
from .integrity import StoreDamaged, completed_batches, damage_line, verify_store
from .lock import store_lock
from .measurement.estimators import plugin_keys, plugin_problems, resolve_estimator
from .measurement.results import group_keys, measure_for_store
from .store import (
    create_measurement_group,
    finalize,
    is_store,
    layout_of_store,
    measurement_group,
    store_attrs,
)
from .store_chunks import write_region
from .wcs import pixel_frame, sky_group
from .workflow import empty_group, failed_everywhere, group_attrs


def measure_chunk(bounds, store_path: str, name: str, estimator_json: str, extra: tuple, method: str) -> dict:
    """Measure galaxies ``bounds = (start, stop)`` of a store into ``measurements/<name>``; on a worker.

    Returns ``{"start", "stop", "n_measured", "seconds", "problems"}`` (the plugin's breaches of the
    contract, one line each: :func:`~shera_dask.measurement.estimators.plugin_problems`).
    """
    with plugin_problems() as problems:
        out = _measure_chunk(bounds, store_path, name, estimator_json, extra, method)
    return {**out, "problems": list(problems)}


def _measure_chunk(bounds, store_path: str, name: str, estimator_json: str, extra: tuple, method: str) -> dict:
    t0 = time.perf_counter()
    start, stop = int(bounds[0]), int(bounds[1])
    est = resolve_estimator(json.loads(estimator_json))
    root = zarr.open_group(store_path, mode="r")
    psfs, skys = galaxy_conditions(store_path, start, stop)
    idents = np.asarray(root["galaxy"][start:stop], np.int64)
    seed = int(store_attrs(store_path).get("seed", 0))
    noiseless = np.asarray(root["noiseless"][start:stop])
    noisy = np.asarray(root["noisy"][start:stop]) if "noisy" in root else None
    # the run's shapes are on the sky of each galaxy's local WCS: so are these (stores without one: square pixels)
    jacobians = np.asarray(root["wcs_jacobian"][start:stop], float) if "wcs_jacobian" in root else None
    n, S, R = noiseless.shape[:3]
    nr = 0 if noisy is None else noisy.shape[3]
    keys = group_keys(est, extra)
    arrays = empty_group(keys, n, S, R, nr)
    measured = 0
    for k in range(n):
        if not np.isfinite(noiseless[k]).any():     # never simulated (galaxy_flag says why)
            continue
        # exactly the workflow's stack: float32 images, measured in float64, noiseless first
        stack = noiseless[k].astype(np.float64)[:, :, None]
        if nr:
            stack = np.concatenate([stack, noisy[k].astype(np.float64)], axis=2)
        values = measure_for_store(est, stack, psfs[k], skys[k], method=method, extra=extra, seed=seed,
                                   galaxy_id=int(idents[k]), noiseless=np.arange(stack.shape[2]) == 0)
        if jacobians is not None and np.all(np.isfinite(jacobians[k])):
            values = sky_group(values, pixel_frame(jacobians[k])[1], est.kind)
        for key in keys:
            arrays[key][k] = values[key][:, :, 0]
            if nr:
                arrays[f"{key}_noisy"][k] = values[key][:, :, 1:]
        measured += 1
    group = measurement_group(name)
    out = {f"{group}/{key}": value for key, value in arrays.items()}
    out[f"{group}/completed"] = np.ones(n, bool)
    write_region(store_path, start, out, record=True)
    return {"start": start, "stop": stop, "n_measured": measured, "seconds": time.perf_counter() - t0}


def galaxy_conditions(store_path, start: int, stop: int):
    """Each galaxy's measurement PSF ``(n, N, N)`` and sky variance ``(n,)`` as the run recorded them.

    The store's ``target_psf`` and ``sky_variance`` (per galaxy); a store written before
    they existed: the configuration's target PSF and the root attribute
    ``measurement_sky_variance``.  A galaxy without a recorded sky variance (an invalid
    per-galaxy noise level, or not simulated) gets the run's, else 0.
    """
    root = zarr.open_group(str(store_path), mode="r")
    attrs = store_attrs(store_path)
    n = stop - start
    default_sky = float(attrs.get("measurement_sky_variance", 0.0) or 0.0)
    if "target_psf" in root:
        psfs = np.asarray(root["target_psf"][start:stop], float)
    else:
        config = RunConfig.from_dict(json.loads(attrs["config"]), check=False)
        size = int(root["flag"].shape[-1]) if "noiseless" not in root else int(root["noiseless"].shape[-1])
        psfs = np.repeat(config.target_psf().image(size)[None], n, axis=0)
    if "sky_variance" in root:
        skys = np.asarray(root["sky_variance"][start:stop], float)
        skys = np.where(np.isfinite(skys), skys, default_sky)
    else:
        skys = np.full(n, default_sky)
    return psfs, skys


def measure_store(store, estimator, *, name=None, kind=None, options=None, overwrite=False, cluster=None,
                  client=None, progress=True) -> dict:
    """Add the group ``measurements/<name>`` to a finished run's store.

    Parameters
    ----------
    store : str or Path
        A finished ``shera-dask run`` store.
    estimator : str
        A built-in (``regauss``, ``ksb``, ``bj``, ``linear``) or a plugin ``"package.module:function"``.
    name, kind, options
        The group name (default: the built-in's, or the plugin function's name),
        a plugin's kind (``shear`` or ``distortion``, default distortion) and its options.
    overwrite : bool
        Replace an existing group of that name.  Without it an existing group
        is an error, except an unfinished one of the same estimator, which is
        completed (resumed).
    cluster : dict, optional
        ``cluster:`` section (default: the run's recorded one).
    client : distributed.Client, optional
        Use this client instead of starting a cluster.
    progress : bool
        Progress messages and bar on stderr.

    Returns
    -------
    dict
        ``group``, ``estimator`` (its dict), ``batches``, ``computed``,
        ``n_measured``, ``seconds``, ``problems`` (what a plugin did against the contract, each
        line once) and ``failed_everywhere`` (:func:`shera_dask.workflow.failed_everywhere`: the group is written, every
        image flagged ``ESTIMATOR_ERROR``; the command line then exits 1).

    Raises
    ------
    DataError
        Not a store, an unfinished run.
    ConfigError
        Bad estimator; the group exists (see ``overwrite``).
    """
    t0 = time.perf_counter()
    path = Path(store).expanduser().resolve()
    if not is_store(path):
        raise DataError(f"{str(store)!r} is not a shera-dask Zarr store")
    # one writer at a time, from before the group is created until its last chunk is written
    with store_lock(path, "measure", shown=str(store)):
        return _measure_locked(path, str(store), estimator, name=name, kind=kind, options=options,
                               overwrite=overwrite, cluster=cluster, client=client, progress=progress, t0=t0)


def _measure_locked(path: Path, store: str, estimator, *, name, kind, options, overwrite, cluster, client,
                    progress, t0) -> dict:
    try:
        est = resolve_estimator(estimator, name=name, kind=kind, options=options)
    except InputError as exc:
        raise ConfigError(str(exc)) from None
    group = measurement_group(est.name)
    # the images it reads and everything else must be what the run wrote; the group itself it recomputes
    report = verify_store(path, deep=True, shown=store)
    own = [d for d in report.damage if d.group == group]
    if len(own) < len(report.damage):
        report.damage = [d for d in report.damage if d.group != group]
        raise StoreDamaged(damage_line(report), report)
    if report.completed < report.batches:
        raise DataError(f"{store!r} is an unfinished run ({report.completed} of {report.batches} batches): "
                        f"complete it with `{command_line('shera-dask', 'run', '--out', store, '--resume')}` first")

    if "noiseless" not in zarr.open_group(str(path), mode="r"):
        raise DataError(f"{str(store)!r} keeps no images (store.images: none): nothing to measure again")
    attrs = store_attrs(path)
    config = RunConfig.from_dict(json.loads(attrs["config"]), check=False)
    method = config.measurement.get("method", "native")
    psf_image = galaxy_conditions(path, 0, 1)[0][0]
    if not np.isfinite(psf_image).all():   # the first galaxy was not simulated: any PSF shape will do
        psf_image = np.ones_like(psf_image)
    try:
        extra = () if est.builtin else plugin_keys(est, psf_image)
    except InputError as exc:
        raise ConfigError(str(exc)) from None
    layout = layout_of_store(path)
    batches = layout.batches()
    group_dir = path / group
    resume = False
    damaged = set()
    if (group_dir / "zarr.json").is_file() and not overwrite:
        g = zarr.open_group(str(path), path=group, mode="r")
        same = g.attrs.get("estimator") == json.dumps(est.to_dict()) and \
            g.attrs.get("extra_keys") == json.dumps(list(extra)) and "completed" in g
        damaged = {d.batch for d in own if d.batch is not None}
        finished = same and report.groups.get(group, (0, -1))[0] == len(batches) and not own
        if not same or finished:
            what = "a complete measurement" if finished else "another estimator's results"
            raise ConfigError(f"store group {group!r} exists ({what}); pass --overwrite to replace it, "
                              "or --name to write another group")
        if any(d.batch is None for d in own):  # its coordinates: a new group is the repair
            resume, damaged = False, set()
        else:
            resume = True
    if not resume:
        attrs = {**group_attrs(est, extra, method), "source": "shera-dask measure"}
        create_measurement_group(path, layout, est.name, group_keys(est, extra), attrs)

    for k in sorted(damaged):  # recomputed: an interruption meanwhile leaves them simply unfinished
        write_region(path, batches[k][0], {f"{group}/completed": np.zeros(batches[k][1] - batches[k][0], bool)})
    gdone = set(completed_batches(path, group))
    todo = [b for k, b in enumerate(batches) if k not in gdone]
    if progress:
        print(f"shera-dask measure: {est.name} ({est.kind}) on {layout.n_galaxies} galaxies, "
              f"{len(todo)} of {len(batches)} batch(es) to compute" + (" (resuming)" if resume else ""),
              file=sys.stderr)
    tables = []
    args = (str(path), est.name, json.dumps(est.to_dict()), tuple(extra), method)
    if todo:
        if client is not None:
            tables = compute_batches(client, measure_chunk, todo, *args, progress=progress)
        else:
            section = cluster if cluster is not None else config.cluster
            with open_client(section, quiet=not progress) as own:
                tables = compute_batches(own, measure_chunk, todo, *args, progress=progress)
    finalize(path)
    return {"group": group, "estimator": est.to_dict(), "batches": len(batches), "computed": len(todo),
            "n_measured": int(sum(t["n_measured"] for t in tables)), "seconds": time.perf_counter() - t0,
            "problems": list(dict.fromkeys(p for t in tables for p in t.get("problems", ()))),
            "failed_everywhere": failed_everywhere(path, est.name)}


