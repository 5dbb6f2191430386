"""Opening a run store's measurements as xarray, and saving calibration results into the store.

:func:`open_measurements` is what ``shera-dask fit`` and ``shera-dask plot`` read: the
store's measurement Dataset, checked for damage and completion, with the calibration
variables ``e1_corr, e2_corr, R2, sigma_e, flag`` (and ``*_noisy``) holding the chosen
estimator's estimate (:func:`estimator_view`) in the shape-error convention of this
version (:func:`with_sigma_e_of_the_estimate`).  :func:`save_result` writes a fit
(:func:`shera_dask.calibration.fit_shear_bias`) into the store as a ``calibration/*`` group.
"""

from __future__ import annotations

import json
import pathlib
import warnings

import numpy as np
import zarr

from .errors import DataError, command_line
from .integrity import except_images, measure_command, require_intact
from .store import (
    checksummed_encoding,
    completed_mask,
    open_measurement_group,
    open_results,
    store_attrs,
)
from .variables import estimate_keys


def open_measurements(store, estimator: str | None = None, *, partial: bool = False):
    """The measurement Dataset of a finished store, with one estimator's estimate in the calibration variables.

    Every chunk it reads is checked first (presence, size and, except the images, checksum:
    :func:`shera_dask.integrity.require_intact`).  Stores of results revision < 4 have their
    built-in distortion estimators' ``sigma_e`` doubled, with a warning
    (:func:`with_sigma_e_of_the_estimate`).

    Parameters
    ----------
    store : str or os.PathLike
        The Zarr store of a run (``shera-dask run``, :func:`shera_dask.run`).
    estimator : str, optional
        Name of the estimator whose group ``measurements/<estimator>`` takes the place of the
        top-level ``e1_corr, e2_corr, R2, sigma_e, flag`` (and their ``_noisy``), see
        :func:`estimator_view`.  Default: the run's first estimator (the top-level variables;
        a metacal first estimator is read from its group, which holds its response), as
        ``shera-dask fit`` does.
    partial : bool
        Accept an unfinished store (some galaxies not ``completed``): only its completed
        galaxies are returned, and the Dataset's attribute ``partial`` says ``"<done> of
        <total> galaxies"``.

    Returns
    -------
    xarray.Dataset
        The store's variables (lazy, Dask-backed; dims ``galaxy, shear, rotation[,
        realization]`` for the measurements), what :func:`shera_dask.fit_shear_bias` takes.
        Attributes ``estimator`` (its name) and ``estimate_kind`` (``distortion``, ``shear`` or
        ``metacal``) say what ``e1_corr, e2_corr`` hold; ``missing`` lists ``R2, sigma_e`` where
        a named estimator's group reports none.

    Raises
    ------
    DataError
        No such store, a damaged one, no group for ``estimator``, or an unfinished store
        without ``partial``.
    """
    path = pathlib.Path(store)
    if not path.exists():
        raise DataError(f"no such store: {path}")

    # every chunk present with its recorded size, and every array read here (not the images) checksummed
    require_intact(path, deep=except_images, shown=str(path))
    ds = open_results(path)
    first = default_estimator(path) if estimator is None else None
    if estimator is not None:
        ds = estimator_view(ds, path, estimator)
    elif first["kind"] == "metacal":   # the top level lacks metacal's response: read its group
        ds = estimator_view(ds, path, first["name"])
    else:
        ds.attrs["estimator"], ds.attrs["estimate_kind"] = first["name"], first["kind"]
    ds = with_sigma_e_of_the_estimate(ds, path, estimator)
    if "completed" not in ds:  # a store written without completion records counts as finished
        return ds
    done = np.asarray(ds["completed"].values, bool)
    if done.all():
        return ds
    fraction = f"{int(done.sum())} of {done.size} galaxies"
    if not partial:
        what, command = unfinished_repair(path, estimator)
        raise DataError(f"{what} ({fraction} completed, {done.mean():.0%}): complete it with `{command}`, "
                        "or pass --partial to use the completed galaxies only")
    ds = ds.isel(galaxy=np.flatnonzero(done))
    ds.attrs["partial"] = fraction
    return ds


def unfinished_repair(path, estimator: str | None) -> tuple[str, str]:
    """What is unfinished in a store whose ``completed`` is not all true, and the command that completes it.

    The run itself unfinished: ``("'X' is an unfinished run", "shera-dask run --out X
    --resume")``.  The run complete but group ``measurements/<estimator>`` not (an
    interrupted or failed ``shera-dask measure``, or a group the run does not
    write): the ``shera-dask measure`` command that completes that group, which
    ``run --resume`` does not touch.  Both commands shell-quoted.
    """
    shown = str(path)
    if estimator is not None and completed_mask(path).all():
        try:
            run_names = {e["name"] for e in json.loads(store_attrs(path).get("estimators", "[]"))}
        except (TypeError, ValueError, KeyError):
            run_names = set()
        attrs = dict(open_measurement_group(path, estimator).attrs)
        if attrs.get("source") == "shera-dask measure" or estimator not in run_names:
            return (f"group measurements/{estimator} of {shown!r} is an unfinished measurement",
                    measure_command(shown, attrs, estimator))
    return f"{shown!r} is an unfinished run", command_line("shera-dask", "run", "--out", shown, "--resume")


#: built-in estimators whose sigma_e was GalSim's shear error before results revision 4
_DISTORTION_BUILTINS = ("regauss", "bj", "linear")
#: the results revision from which sigma_e is the error of the estimate beside it
SIGMA_E_REVISION = 4


def with_sigma_e_of_the_estimate(ds, path, estimator: str | None = None):
    """``ds`` with ``sigma_e`` (and ``sigma_e_noisy``) the per-component error of the estimate.

    Stores of results revision < 4 (and estimator groups written by them: no
    ``sigma_e_convention`` attribute) hold, for the built-in distortion
    estimators REGAUSS, BJ and LINEAR, GalSim's ``corrected_shape_err``, a
    shear error (sigma_gamma = sigma_e / 2, paper section 9.3): it is doubled
    here, with a note (a warning, which the command line prints as one
    ``note:`` line).  Shear estimators (KSB) and plugins are left as they are.
    """
    if estimator is not None:
        grp = open_measurement_group(path, estimator)
        old = "sigma_e_convention" not in grp.attrs and grp.attrs.get("method") != "plugin"
        name = grp.attrs.get("name", estimator)
    else:
        old = int(store_attrs(path).get("results_revision", 1)) < SIGMA_E_REVISION
        name = default_estimator(path)["name"]
        if "estimators" in store_attrs(path):
            first = json.loads(store_attrs(path)["estimators"])[0]
            old = old and "function" not in first
    if not old or str(name).lower() not in _DISTORTION_BUILTINS:
        return ds
    ds = ds.copy()
    for var in ("sigma_e", "sigma_e_noisy"):
        if var in ds.variables:
            ds[var] = ds[var] * 2.0
    warnings.warn(f"{str(path)!r} was written before results revision {SIGMA_E_REVISION}: its {name} sigma_e is "
                  "GalSim's shear error (sigma_gamma); doubled here to the distortion's error, as this version "
                  "stores it", stacklevel=2)
    return ds


def default_estimator(path) -> dict:
    """``{name, kind}`` of a store's first estimator (REGAUSS for stores from before estimators)."""
    record = store_attrs(path).get("estimators")
    if record:
        first = json.loads(record)[0]
        return {"name": first["name"], "kind": first["kind"]}
    return {"name": "regauss", "kind": "distortion"}


#: top-level calibration variables <- the group's (metacal's response R11..R22 as they are)
#: the calibration variables an estimator's group provides (the estimate by its group's names)
_ESTIMATE_VARS = ("e1_corr", "e2_corr", "R2", "sigma_e", "flag")
_RESPONSE_VARS = ("R11", "R12", "R21", "R22")


def estimator_view(ds, path, name: str):
    """The store Dataset ``ds`` with estimator ``name``'s estimate in the calibration variables.

    ``e1_corr, e2_corr, R2, sigma_e, flag`` (and ``*_noisy``) become the group's
    (its estimate ``e1_corr, e2_corr``, or a shear estimator's ``g1_corr, g2_corr``; a metacal
    group adds ``R11, R12, R21, R22``);
    ``completed`` also requires the group's.  A
    group without a usable ``R2`` or ``sigma_e`` (all NaN: a plugin that does not
    return them) gets the attribute ``missing`` listing them, so that the
    caller can switch the cuts on them off.
    """
    grp = open_measurement_group(path, name)
    ds = ds.copy()
    missing = []
    c1, c2 = estimate_keys(grp.attrs.get("kind", "distortion"))
    for dst in _ESTIMATE_VARS:
        src = {"e1_corr": c1, "e2_corr": c2}.get(dst, dst)
        for suffix in ("", "_noisy"):
            if dst + suffix not in ds.variables and suffix:
                continue
            if src + suffix in grp.variables:
                ds[dst + suffix] = grp[src + suffix].assign_coords(galaxy=ds["galaxy"])
            elif suffix == "":
                raise DataError(f"group measurements/{name} lacks {src!r}")
    if grp.attrs.get("kind") == "metacal":
        for var in _RESPONSE_VARS:
            for suffix in ("", "_noisy"):
                if var + suffix in grp.variables:
                    ds[var + suffix] = grp[var + suffix].assign_coords(galaxy=ds["galaxy"])
    for src in ("R2", "sigma_e"):
        if not np.isfinite(np.asarray(grp[src].values, float)).any():
            missing.append(src)
    group_done = grp["completed"].assign_coords(galaxy=ds["galaxy"]).astype(bool)
    ds["completed"] = ds["completed"] & group_done if "completed" in ds else group_done
    ds.attrs["estimator"] = name
    ds.attrs["estimate_kind"] = grp.attrs.get("kind", "distortion")
    ds.attrs["missing"] = ",".join(missing)
    return ds


def save_result(result, path, group: str) -> None:
    """Write ``result`` as Dataset group ``group`` of the store and reconsolidate its metadata."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result.to_zarr(str(path), group=group, mode="w", consolidated=False, encoding=checksummed_encoding(result))
        # the root's consolidated metadata must list the new group, or opening it fails
        if (pathlib.Path(path) / "zarr.json").is_file():
            zarr.consolidate_metadata(str(path))
