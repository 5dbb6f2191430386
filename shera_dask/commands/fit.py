"""``shera-dask fit STORE``: shear calibration bias (m, c) of a finished run.

Prints the m/c table (or, with ``--json``, one JSON object) with the PSF
leakage alpha of ``e_hat = (1 + m) g + alpha e_PSF + c`` where each galaxy had
its own target PSF (NaN where the PSF ellipticity does not vary), and stores the
result as the Dataset group ``calibration/noiseless`` or ``calibration/noisy``
of the run's Zarr store.
"""

from __future__ import annotations

import json
import math
import pathlib

from ..errors import DataError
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
    p.set_defaults(func=run, noisy=False)


def open_measurements(path, *, partial: bool = False):
    """The measurement Dataset of a finished store.

    An unfinished store (some galaxies not ``completed``) is refused unless
    ``partial``: then only its completed galaxies are returned, and the
    Dataset's attribute ``partial`` says ``"<done> of <total> galaxies"``.

    Raises
    ------
    DataError
        No such store, or an unfinished one without ``partial``.
    """
    import numpy as np

    path = pathlib.Path(path)
    if not path.exists():
        raise DataError(f"no such store: {path}")
    from ..store import open_results

    ds = open_results(path)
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


def save_result(result, path, group: str) -> None:
    """Write ``result`` as Dataset group ``group`` of the store and reconsolidate its metadata."""
    import warnings

    import zarr

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result.to_zarr(str(path), group=group, mode="w", consolidated=False)
        # the root's consolidated metadata must list the new group, or opening it fails
        if (pathlib.Path(path) / "zarr.json").is_file():
            zarr.consolidate_metadata(str(path))


def format_table(d: dict) -> str:
    lines = [f"shear calibration ({'noisy' if d['noisy'] else 'noiseless'}), "
             f"{d['n_galaxies']} galaxies, e_rms = {d['e_rms']:.4f}, S_sh = {d['responsivity']:.4f}",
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
    return "\n".join(lines)


def run(args) -> int:
    from .. import calibration as cal

    ds = open_measurements(args.store, partial=args.partial)
    base = cal.Cuts.noisy() if args.noisy else cal.Cuts.noiseless()
    changes = {k: v for k, v in (("mag_max", args.mag_max), ("mag_min", args.mag_min),
                                 ("r2_min", args.r2_min)) if v is not None}
    cuts = cal.Cuts.from_dict({**base.to_dict(), **changes})
    counts = cal.cut_counts(ds, cuts, noisy=args.noisy)
    try:
        result = cal.fit_shear_bias(ds, noisy=args.noisy, cuts=cuts, n_bootstrap=args.bootstrap,
                                    seed=args.seed, quadratic=args.quadratic, weighted=not args.unweighted)
    except DataError as exc:
        raise DataError(f"{exc} [{cal.cut_counts_in_words(counts)}]") from None
    d = cal.shear_bias_dict(result)
    d["cut_counts"] = [[words, n] for words, n in counts]
    if "partial" in ds.attrs:  # an unfinished run: recorded with the result and said first
        result.attrs["partial"] = d["partial"] = ds.attrs["partial"]
    group = f"calibration/{'noisy' if args.noisy else 'noiseless'}"
    if not args.no_save:
        save_result(result, args.store, group)
    if args.json:
        print(json.dumps(d))
    else:
        if "partial" in d:
            print(f"PARTIAL: an unfinished run, fitted on the {d['partial']} completed so far")
        print(format_table(d))
        if not args.no_save:
            print(f"stored as group {group!r} of {args.store}")
    return 0
