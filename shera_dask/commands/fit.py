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
responsivity, metacal estimates through their own response (``g_hat =
<R>^-1 <e>`` per shear set, R the weighted mean 2 x 2 response of the pairs),
and the table says which.  Its result is stored as
``calibration/NAME/noiseless`` (or ``noisy``).
"""

from __future__ import annotations

import math
import pathlib

from .. import calibration as cal
from ..calibration import (
    Cuts,
    cut_counts_in_words,
    describe_cuts,
    sample_size_note,
    selection_in_words,
)
from ..errors import DataError, SheraError, command_line
from ..lock import StoreLocked, StoreNotWritable, store_lock
from ..results import open_measurements, save_result
from . import add_command, plain


def add_parser(subparsers) -> None:
    p = add_command(subparsers, "fit", plain(__doc__, 2))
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
    p.add_argument("--weights", choices=("paper", "noisy"), default="paper",
                   help="weights of a noiseless fit: paper = w_COSMOS/e_rms^2 (the paper's weights, section 9, "
                        "with sigma_e = 0); noisy = the noisy fit's w_COSMOS/(sigma_e^2 + e_rms^2), so that noiseless and "
                        "noisy differ only by the noise (default: paper)")
    p.add_argument("--erms-shear", choices=("removed", "kept"), default="removed",
                   help="measure e_rms with the applied shear taken out of each estimate (removed, the default: "
                        "the intrinsic population's rms, whose responsivity S_sh is) or on the sheared estimates")
    p.add_argument("--selection", choices=("every-shear", "per-shear"), default="every-shear",
                   help="every-shear: a galaxy must pass in every shear set (no shear-dependent selection by "
                        "construction, the default); per-shear: each shear set selects its own galaxies, and "
                        "the difference is reported as the selection bias m_selection")
    p.add_argument("--by", default=None, metavar="VAR:N",
                   help="also fit m, c per bin of snr, r2 or mag: VAR:N for N bins of equal galaxy numbers "
                        "(e.g. snr:5) or VAR:EDGE,EDGE,... (e.g. mag:20,22,24)")
    p.set_defaults(func=run, noisy=False)


def _components(d: dict, key: str, label: str, sep: str = " ") -> str:
    """``<label>1<sep>V +- E, <label>2<sep>V +- E``: ``d[key.format(a)]`` and its ``_err`` for components 1, 2."""
    return ", ".join(f"{label}{a}{sep}{_value(d[key.format(a)])} +- {_value(d[key.format(a) + '_err'])}"
                     for a in (1, 2))


def _value(v, fmt=".3e"):
    return "null" if v is None or not math.isfinite(v) else format(v, fmt)


def format_table(d: dict) -> str:
    """The table ``shera-dask fit`` prints for a :func:`~shera_dask.calibration.shear_bias_dict`."""
    kind = d.get("estimate_kind", "distortion")
    rms = "g_rms" if kind == "shear" else "e_rms"
    shear_word = "applied shear removed" if d.get("erms_shear") == "removed" else "applied shear kept"
    if kind == "metacal":
        shear_word += (" (e - R g), in the weights only" if d.get("erms_shear") == "removed"
                       else ", in the weights only")
    if kind == "shear":
        how = "shear estimates, averaged directly: g_hat = sum w (g_orig + g_rot) / (2 sum w) (no responsivity)"
    elif kind == "metacal":
        r = "; ".join(", ".join(_value(d.get(f"R{i}{j}"), ".4f") for j in (1, 2)) for i in (1, 2))
        how = ("metacal, through its own response: g_hat = <R>^-1 <e> per shear set, <R> the weighted mean "
               f"2x2 response over both members of each pair (mean over the shear sets [{r}], "
               f"(R11 + R22)/2 = {_value(d['responsivity'], '.4f')})")
    else:
        how = (f"distortions, through the responsivity S_sh = 1 - e_rms^2 = {_value(d['responsivity'], '.4f')}: "
               "gamma_hat = sum w (e_orig + e_rot) / (4 S_sh sum w) (paper section 9)")
    noise_words = "(2 sigma_e^2 subtracted, paper section 9.3)" if d["noisy"] else "(paper section 9.3, no noise)"
    lines = [f"shear calibration ({'noisy' if d['noisy'] else 'noiseless'}), "
             f"{d['n_galaxies']} galaxies, {rms} = {_value(d['e_rms'], '.4f')} {noise_words}, {shear_word}",
             f"estimator {d.get('estimator', 'regauss')}: {how}"]
    weights = d.get("weights", "paper")
    if weights == "unweighted":
        lines.append("weights: all 1 (--unweighted)")
    elif d["noisy"]:
        lines.append(f"weights: w_COSMOS / (sigma_e^2 + {rms}^2) (paper section 9)")
    elif weights == "noisy":
        lines.append(f"weights: the noisy fit's, w_COSMOS / (sigma_e^2 + {rms}^2) with its sigma_e and "
                     f"{rms} = {_value(d.get('weights_e_rms'), '.4f')} (--weights noisy)")
    else:
        lines.append(f"weights: w_COSMOS / {rms}^2 (the paper's, section 9, with sigma_e = 0: no measurement noise)")
    lines.append(f"{'':6s}{'value':>12s}{'error':>14s}")
    for k in ("m1", "m2", "c1", "c2", "q1", "q2", "alpha1", "alpha2"):
        if k in d:
            lines.append(f"{k:6s}{_value(d[k]):>12s}{_value(d[k + '_err']):>14s}")
    if "alpha1" in d and not any(v is not None and math.isfinite(v) for v in (d["alpha1"], d["alpha2"])):
        why = d.get("alpha_reason") or "the target-PSF ellipticity does not vary"
        lines.append(f"alpha (PSF leakage): null, {why}")
    if "dm1_noise" in d:
        n = d.get("n_galaxies_noise_bias", d["n_galaxies"])
        lines.append(f"noise bias (noisy m minus the noiseless m of the same {n} galaxies and weights; paired "
                     "bootstrap): " + _components(d, "dm{}_noise", "dm", " = "))
        if kind in ("distortion", "metacal"):
            response = f"{_value(d['responsivity'], '.4f')} vs {_value(d['responsivity_noiseless'], '.4f')}"
            if kind == "distortion":
                source = (f"the responsivity (noisy e_rms {_value(d['e_rms'], '.4f')} against the noiseless "
                          f"{_value(d['e_rms_noiseless'], '.4f')}: S_sh {response})")
                rest = "dilution correction, noise rectification"
            else:
                source = ("the response (noisy <R> against the noiseless <R> of those galaxies: "
                          f"(R11 + R22)/2 = {response})")
                rest = "the noise bias of <e> itself, which the noisy <R> calibrates"
            lines.append(f"  from {source}: " + _components(d, "m{}_responsivity", "m"))
            lines.append(f"  the rest ({rest}): " + _components(d, "m{}_rest", "m"))
        else:
            lines.append("  none of it from a responsivity (shear estimates have none)")
    elif d.get("noise_bias_reason"):
        lines.append(f"noise bias: not computed, {d['noise_bias_reason']}")
    if d["noisy"]:
        if d.get("sigma_e_scatter_ratio") is not None and math.isfinite(d["sigma_e_scatter_ratio"]):
            lines.append(f"sigma_e: scatter of the estimates over noise realisations / median sigma_e = "
                         f"{d['sigma_e_scatter_ratio']:.3f} ({d.get('n_images_scatter', 0)} images)")
        elif d.get("scatter_reason"):
            lines.append(f"sigma_e scatter ratio: not computed, {d['scatter_reason']}")
    if "cut_counts" in d:
        lines.append(f"cuts applied: {describe_cuts(Cuts.from_dict(d['cuts']), kind)}")
        lines.append(f"selection: {cut_counts_in_words(d['cut_counts'])}")
        note = sample_size_note(d["n_galaxies"])
        if note:
            lines.append(f"NOTE: {note}")
    else:
        lines.append(f"cuts applied: {describe_cuts(Cuts.from_dict(d['cuts']), kind)}")
    cuts = Cuts.from_dict(d["cuts"])
    lines.append(f"shear sets: {selection_in_words(cuts)}")
    if "m1_selection" in d:
        lines.append("selection bias (per-shear m minus every-shear m, same resamples): "
                     + ", ".join(f"m{a}_selection = {_value(d[f'm{a}_selection'])} +- "
                                 f"{_value(d[f'm{a}_selection_err'])}" for a in (1, 2))
                     + (f" ({d['n_galaxies_every_shear']} galaxies pass in every shear set)"
                        if "n_galaxies_every_shear" in d else f" ({d.get('selection_reason', '')})"))
    if d.get("bins"):
        lines.append(f"per bin of {d['by']} (the whole fit's weights and responsivity; no leakage term):")
        lines.append(f"  {'from':>9s}{'to':>9s}{'n':>6s}{'m1':>11s}{'+-':>10s}{'m2':>11s}{'+-':>10s}"
                     f"{'c1':>11s}{'+-':>10s}{'c2':>11s}{'+-':>10s}")
        for row in d["bins"]:
            lines.append(f"  {_value(row['lo'], '.4g'):>9s}{_value(row['hi'], '.4g'):>9s}{row['n_galaxies']:>6d}"
                         + "".join(f"{_value(row[k], '.2e'):>11s}{_value(row[k + '_err'], '.1e'):>10s}"
                                   for k in ("m1", "m2", "c1", "c2")))
    if d.get("n_bootstrap_dropped"):
        lines.append(f"bootstrap: {d['n_bootstrap_dropped']} of {d['n_bootstrap_used'] + d['n_bootstrap_dropped']} "
                     "resamples could not constrain the fit (a shear set without weight, a negative e_rms^2) "
                     "and were dropped")
    if d.get("cuts_off"):
        lines.append(f"cuts switched off: {d['cuts_off']} (the estimator reports no such quantity)")
    return "\n".join(lines)


def run(args) -> int:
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
    ds = open_measurements(args.store, partial=args.partial, estimator=args.estimator)
    base = cal.Cuts.noisy() if args.noisy else cal.Cuts.noiseless()
    changes = {k: v for k, v in (("mag_max", args.mag_max), ("mag_min", args.mag_min),
                                 ("r2_min", args.r2_min)) if v is not None}
    changes["all_shears"] = args.selection == "every-shear"
    cuts_off = [c for c, var in (("r2_min", "R2"), ("sigma_gamma_max", "sigma_e"))
                if var in ds.attrs.get("missing", "").split(",") and getattr(base, c) is not None]
    changes.update({c: None for c in cuts_off})
    cuts = cal.Cuts.from_dict({**base.to_dict(), **changes})
    if args.by is not None:
        cal.parse_bins(args.by)  # a bad --by is said before any work
    try:
        counts = cal.cut_counts(ds, cuts, noisy=args.noisy)
    except (DataError, KeyError):  # an estimator without some per-image quantity: no per-cut counts
        counts = None
    try:
        result = cal.fit_shear_bias(ds, noisy=args.noisy, cuts=cuts, n_bootstrap=args.bootstrap,
                                    seed=args.seed, quadratic=args.quadratic, weighted=not args.unweighted,
                                    kind=ds.attrs["estimate_kind"], weights=args.weights,
                                    erms_shear=args.erms_shear, by=args.by)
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
        print(cal.result_json(d))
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
        raise NotSaved(f"the result above was not saved in {args.store}: {why}; {_how_to_save(args, not_saved)}")
    return 0


def _how_to_save(args, not_saved) -> str:
    """The clause after a fit that could not be saved: how to save it, or not to try."""
    if isinstance(not_saved, StoreLocked):
        return "fit again once that process is done to save it, or pass --no-save not to"
    copy = f"{pathlib.Path(args.store).name.split('.')[0]}-copy.zarr"
    return (f"to save it, fit a copy you can write (`{command_line('cp', '-r', args.store, copy)}`, then the same "
            f"fit of {copy}), or pass --no-save not to")


class NotSaved(SheraError):
    """``fit`` computed and printed its result but could not store it."""
