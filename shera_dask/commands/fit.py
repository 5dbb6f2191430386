"""``shera-dask fit STORE``: shear calibration bias (m, c) of a finished run.

Prints the m/c table (or, with ``--json``, one JSON object) with the PSF
leakage alpha of ``e_hat = (1 + m) g + alpha e_PSF + c`` where each galaxy had
its own target PSF (NaN where the PSF ellipticity does not vary), and stores the
result as the Dataset group ``calibration/noiseless`` or ``calibration/noisy``
of the run's Zarr store.

``--estimator NAME`` calibrates the estimator of the store group
``measurements/NAME`` (a run's ``measurement.estimators`` or ``shera-dask
measure``; default: the run's first estimator, i.e. the top-level variables):
shear estimates are averaged directly, distortions go through the
responsivity, and the table says which.  Its result is stored as
``calibration/NAME/noiseless`` (or ``noisy``).
"""

from __future__ import annotations

import json
import math
import pathlib

from ..errors import DataError, SheraError
from . import plain


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("fit", help="fit the shear calibration bias m, c of a run's measurements",
                              description=plain(__doc__, 2))
    p.add_argument("store", help="Zarr store written by `shera-dask run`")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--noisy", dest="noisy", action="store_true", help="use the noisy measurements")
    mode.add_argument("--noiseless", dest="noisy", action="store_false",
                      help="use the noiseless measurements (default)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--bootstrap", type=int, default=500, metavar="N", help="bootstrap resamplings (500)")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed (0)")
    p.add_argument("--mag-max", type=float, default=None, help="keep galaxies with mag < MAG_MAX")
    p.add_argument("--mag-min", type=float, default=None, help="keep galaxies with mag >= MAG_MIN")
    p.add_argument("--r2-min", type=float, default=None, help="resolution cut (default 1/3)")
    p.add_argument("--quadratic", action="store_true", help="also fit a quadratic term q gamma^2")
    p.add_argument("--unweighted", action="store_true", help="all galaxy weights equal to 1")
    p.add_argument("--no-save", action="store_true", help="do not write the result into the store")
    p.add_argument("--partial", action="store_true",
                   help="fit an unfinished run's completed galaxies (otherwise refused; the result says so)")
    p.add_argument("--estimator", default=None, metavar="NAME",
                   help="calibrate the estimator of group measurements/NAME (default: the run's first)")
    p.set_defaults(func=run, noisy=False)


def open_measurements(path, *, partial: bool = False, estimator: str | None = None):
    """The measurement Dataset of a finished store.

    An unfinished store (some galaxies not ``completed``) is refused unless
    ``partial``: then only its completed galaxies are returned, and the
    Dataset's attribute ``partial`` says ``"<done> of <total> galaxies"``.

    ``estimator``: the estimate of group ``measurements/<estimator>`` takes the
    place of the top-level ``e1_corr, e2_corr, R2, sigma_e, flag`` (and their
    ``_noisy``), see :func:`estimator_view`.  The attributes ``estimator`` and
    ``estimate_kind`` say what the Dataset holds.

    Raises
    ------
    DataError
        No such store, or an unfinished one without ``partial``.
    """
    import numpy as np

    path = pathlib.Path(path)
    if not path.exists():
        raise DataError(f"no such store: {path}")
    from ..integrity import except_images, require_intact
    from ..store import open_results

    # every chunk present with its recorded size, and every array read here (not the images) checksummed
    require_intact(path, deep=except_images, shown=str(path))
    ds = open_results(path)
    if estimator is not None:
        ds = estimator_view(ds, path, estimator)
    else:
        first = default_estimator(path)
        ds.attrs["estimator"], ds.attrs["estimate_kind"] = first["name"], first["kind"]
    if "completed" not in ds:  # a store written without completion records counts as finished
        return ds
    done = np.asarray(ds["completed"].values, bool)
    if done.all():
        return ds
    fraction = f"{int(done.sum())} of {done.size} galaxies"
    if not partial:
        raise DataError(f"{str(path)!r} is an unfinished run ({fraction} completed, {done.mean():.0%}): "
                        f"complete it with `shera-dask run --out {path} --resume`, or pass --partial "
                        "to use the completed galaxies only")
    ds = ds.isel(galaxy=np.flatnonzero(done))
    ds.attrs["partial"] = fraction
    return ds


def default_estimator(path) -> dict:
    """``{name, kind}`` of a store's first estimator (REGAUSS for stores from before estimators)."""
    from ..store import store_attrs

    record = store_attrs(path).get("estimators")
    if record:
        first = json.loads(record)[0]
        return {"name": first["name"], "kind": first["kind"]}
    return {"name": "regauss", "kind": "distortion"}


#: top-level calibration variables <- the group's
_ESTIMATE_VARS = {"e1_corr": "e1", "e2_corr": "e2", "R2": "R2", "sigma_e": "sigma_e", "flag": "flag"}


def estimator_view(ds, path, name: str):
    """The store Dataset ``ds`` with estimator ``name``'s estimate in the calibration variables.

    ``e1_corr, e2_corr, R2, sigma_e, flag`` (and ``*_noisy``) become the group's
    ``e1, e2, R2, sigma_e, flag``; ``completed`` also requires the group's.  A
    group without a usable ``R2`` or ``sigma_e`` (all NaN: a plugin that does not
    return them) gets the attribute ``missing`` listing them, so that the
    caller can switch the cuts on them off.
    """
    import numpy as np

    from ..store import open_measurement_group

    grp = open_measurement_group(path, name)
    ds = ds.copy()
    missing = []
    for dst, src in _ESTIMATE_VARS.items():
        for suffix in ("", "_noisy"):
            if dst + suffix not in ds.variables and suffix:
                continue
            if src + suffix in grp.variables:
                ds[dst + suffix] = grp[src + suffix].assign_coords(galaxy=ds["galaxy"])
            elif suffix == "":
                raise DataError(f"group measurements/{name} lacks {src!r}")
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
    import warnings

    import zarr

    from ..store import checksummed_encoding

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result.to_zarr(str(path), group=group, mode="w", consolidated=False, encoding=checksummed_encoding(result))
        # the root's consolidated metadata must list the new group, or opening it fails
        if (pathlib.Path(path) / "zarr.json").is_file():
            zarr.consolidate_metadata(str(path))


def format_table(d: dict) -> str:
    if d.get("estimate_kind") == "shear":
        how = "shear estimates, averaged directly (no responsivity)"
        size = f"g_rms = {d['e_rms']:.4f}"
    else:
        how = f"distortions, through the responsivity S_sh = {d['responsivity']:.4f}"
        size = f"e_rms = {d['e_rms']:.4f}"
    lines = [f"shear calibration ({'noisy' if d['noisy'] else 'noiseless'}), "
             f"{d['n_galaxies']} galaxies, {size}",
             f"estimator {d.get('estimator', 'regauss')}: {how}",
             f"{'':6s}{'value':>12s}{'error':>14s}"]
    for k in ("m1", "m2", "c1", "c2", "q1", "q2", "alpha1", "alpha2"):
        if k in d:
            lines.append(f"{k:6s}{d[k]:>12.3e}{d[k + '_err']:>14.3e}")
    if "alpha1" in d and not (math.isfinite(d["alpha1"]) or math.isfinite(d["alpha2"])):
        lines.append("alpha (PSF leakage): NaN, the target-PSF ellipticity does not vary over the galaxies")
    if "cut_counts" in d:
        from ..calibration import cut_counts_in_words, sample_size_note

        lines.append(f"selection: {cut_counts_in_words(d['cut_counts'])}")
        note = sample_size_note(d["n_galaxies"])
        if note:
            lines.append(f"NOTE: {note}")
    else:
        lines.append("cuts: " + ", ".join(f"{k}={v}" for k, v in d["cuts"].items()))
    if d.get("cuts_off"):
        lines.append(f"cuts switched off: {d['cuts_off']} (the estimator reports no such quantity)")
    return "\n".join(lines)


def run(args) -> int:
    from ..lock import StoreLocked, StoreNotWritable, store_lock

    # a fit that saves is a writer: it holds the store's lock from before it reads until it has written
    lock, not_saved = None, None
    if not args.no_save:
        try:
            lock = store_lock(pathlib.Path(args.store).expanduser().resolve(), "fit", shown=args.store).acquire()
        except (StoreLocked, StoreNotWritable) as exc:
            not_saved = exc
    try:
        return _fit(args, not_saved)
    finally:
        if lock is not None:
            lock.release()


def _fit(args, not_saved) -> int:
    from .. import calibration as cal

    ds = open_measurements(args.store, partial=args.partial, estimator=args.estimator)
    base = cal.Cuts.noisy() if args.noisy else cal.Cuts.noiseless()
    changes = {k: v for k, v in (("mag_max", args.mag_max), ("mag_min", args.mag_min),
                                 ("r2_min", args.r2_min)) if v is not None}
    cuts_off = [c for c, var in (("r2_min", "R2"), ("sigma_gamma_max", "sigma_e"))
                if var in ds.attrs.get("missing", "").split(",") and getattr(base, c) is not None]
    changes.update({c: None for c in cuts_off})
    cuts = cal.Cuts.from_dict({**base.to_dict(), **changes})
    try:
        counts = cal.cut_counts(ds, cuts, noisy=args.noisy)
    except (DataError, KeyError):  # an estimator without some per-image quantity: no per-cut counts
        counts = None
    try:
        result = cal.fit_shear_bias(ds, noisy=args.noisy, cuts=cuts, n_bootstrap=args.bootstrap,
                                    seed=args.seed, quadratic=args.quadratic, weighted=not args.unweighted,
                                    kind=ds.attrs["estimate_kind"])
    except DataError as exc:
        raise DataError(f"{exc} [{cal.cut_counts_in_words(counts)}]" if counts else str(exc)) from None
    d = cal.shear_bias_dict(result)
    if counts:
        d["cut_counts"] = [[words, n] for words, n in counts]
    d["estimator"] = result.attrs["estimator_name"] = ds.attrs["estimator"]
    if cuts_off:
        d["cuts_off"] = result.attrs["cuts_off"] = ",".join(cuts_off)
    if "partial" in ds.attrs:  # an unfinished run: recorded with the result and said first
        result.attrs["partial"] = d["partial"] = ds.attrs["partial"]
    group = f"calibration/{'noisy' if args.noisy else 'noiseless'}"
    if args.estimator is not None:
        group = f"calibration/{args.estimator}/{'noisy' if args.noisy else 'noiseless'}"
    if not args.no_save and not_saved is None:
        try:
            save_result(result, args.store, group)
        except OSError as exc:  # a read-only store (its folder was writable for the lock)
            not_saved = exc
    saved = not args.no_save and not_saved is None
    if args.json:
        print(json.dumps(d))
    else:
        if "partial" in d:
            print(f"PARTIAL: an unfinished run, fitted on the {d['partial']} completed so far")
        print(format_table(d))
        if saved:
            print(f"stored as group {group!r} of {args.store}")
    if not_saved is not None:
        why = str(not_saved) if isinstance(not_saved, SheraError) else (
            f"{getattr(not_saved, 'strerror', None) or not_saved}: "
            f"{getattr(not_saved, 'filename', None) or args.store!r}")
        raise NotSaved(f"the result above was not saved in {args.store}: {why}")
    return 0


class NotSaved(SheraError):
    """``fit`` computed and printed its result but could not store it."""
