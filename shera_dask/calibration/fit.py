"""Multiplicative and additive shear bias with bootstrap errors and the bias budget (``E:calibbias``).

:func:`fit_shear_bias` (the fit, its noise-bias budget, selection bias, PSF leakage and bins);
:func:`sigma_e_scatter_ratio`; the JSON form of a result (:func:`shear_bias_dict`,
:func:`result_json`, :data:`RESULT_KEYS`, :data:`LEAKAGE_KEYS`, :data:`EXTRA_KEYS`).
"""

from __future__ import annotations

import dataclasses
import json
import warnings
from typing import Any

import numpy as np
import xarray as xr

from ..errors import DataError, InputError
from .bins import bin_edges, galaxy_bin_values, parse_bins
from .estimator import FitModel, bootstrap, evaluate_sums, galaxy_sums, spread
from .leakage import PSF_E_VARS, psf_distortions
from .selection import Cuts, estimate_kind
from .weighting import (
    ERMS_SHEAR_CHOICES,
    WEIGHT_CHOICES,
    FitInputs,
    calibration_arrays,
    fit_inputs,
    response_arrays,
    unsheared_for_kind,
)
from .words import describe_cuts

# xarray (with pandas, ~0.4 s to import) is imported where a Dataset is built: importing the
# package needs numpy only

#: the JSON keys of :func:`shear_bias_dict`, in print order
RESULT_KEYS = ("m1", "m2", "c1", "c2", "m1_err", "m2_err", "c1_err", "c2_err", "n_galaxies")
#: the PSF-leakage keys of :func:`shear_bias_dict` (NaN where the PSF ellipticity does not vary)
LEAKAGE_KEYS = ("alpha1", "alpha2", "alpha1_err", "alpha2_err")


#: ``fit --selection``: "every-shear" (a galaxy must pass in every shear set: no shear-dependent
#: selection, by construction) or "per-shear" (each shear set selects its own galaxies, as in the
#: paper; then the difference to every-shear is reported as the selection bias)
SELECTION_CHOICES = ("every-shear", "per-shear")


def _noiseless_counterpart(ds, inp: FitInputs, erms_shear: str):
    """The noiseless estimates of a noisy fit's images and where both exist.

    Returns
    -------
    e : (e1, e2) (G, S, R, N), the noiseless estimates repeated over realisations
    r : (e1, e2) for e_rms (applied shear removed or kept as ``erms_shear``)
    mask : (G, S, N) bool: the noisy selection where the noiseless pair is measured without a flag
    response : (G, S, R, N, 2, 2) the noiseless metacal responses (None for other kinds)
    """
    clean = Cuts(r2_min=None, sigma_gamma_max=None, e_tot_max=None, edge_ratio_max=None,
                 measurement_flags=True, galaxy_flags=False, all_shears=False)
    e1, e2, _, _, ok, g = calibration_arrays(ds, False, clean, inp.kind)
    N = inp.e1.shape[3]
    e1, e2 = np.repeat(e1, N, axis=3), np.repeat(e2, N, axis=3)
    response = np.repeat(response_arrays(ds, False), N, axis=3) if inp.kind == "metacal" else None
    r = unsheared_for_kind(e1, e2, g, inp.kind, response) if erms_shear == "removed" else (e1, e2)
    return (e1, e2), r, inp.mask & ok, response


def sigma_e_scatter_ratio(e1, e2, sigma_e, mask):
    """Empirical scatter of the estimates over noise realisations against their sigma_e.

    ``sqrt(mean_i (var_n(e1_i) + var_n(e2_i)) / (2 median_n(sigma_e_i)^2))`` over
    the images ``i`` (galaxy, shear set, rotation) selected in every
    realisation ``n`` (``var_n`` with ddof 1): 1 where sigma_e is right, ~1.3 for
    HSM's formula on real galaxies (paper Fig. 8).

    Parameters
    ----------
    e1, e2, sigma_e : ndarray (G, S, R, N), N >= 2
    mask : ndarray of bool (G, S, N)

    Returns
    -------
    (ratio, n_images) : (float, int); ratio NaN when no image qualifies.
    """
    sel = np.asarray(mask, bool).all(axis=2)                   # (G, S)
    with np.errstate(all="ignore"):
        var = 0.5 * (np.var(e1, axis=3, ddof=1) + np.var(e2, axis=3, ddof=1))   # (G, S, R)
        med = np.median(sigma_e, axis=3)
        ratio = var / med ** 2
    use = sel[:, :, None] & np.isfinite(ratio) & (med > 0)
    n = int(use.sum())
    return (float(np.sqrt(ratio[use].mean())) if n else float("nan")), n


def fit_shear_bias(ds, *, noisy: bool = False, cuts: Cuts | None = None, n_bootstrap: int = 500,
                   seed: int = 0, quadratic: bool = False, weighted: bool = True, kind: str | None = None,
                   weights: str = "paper", erms_shear: str = "removed", by=None):
    """Multiplicative and additive shear bias of the run (``E:calibbias``), with the bias budget.

    Selects galaxies (``cuts``), computes weights and e_rms self-consistently
    (``E:weightfunc`` with sigma_e = 0 for the noiseless fit, ``E:erms-nonoise``
    / ``E:erms-noisy``), estimates the ensemble shear of every shear set from
    the original + rotated pairs (``E:shearest``; noisy runs use every
    realisation as an independent pair) and fits ``gamma_hat - gamma = m gamma
    + c`` per component.  Errors are the standard deviations over
    ``n_bootstrap`` resamplings of the galaxies (with replacement; the
    responsivity is recomputed in each, the weights are kept); resamples that
    cannot constrain the fit (a shear set without weight, a negative noisy
    e_rms^2, ...) are dropped and counted (``n_bootstrap_dropped``).

    Estimates: distortions (REGAUSS, BJ, LINEAR) go through the responsivity
    ``S_sh = 1 - e_rms^2``: ``gamma_hat = sum w (e_orig + e_rot) / (4 S_sh sum
    w)``; shear estimates (KSB) are averaged directly, ``g_hat = sum w (g_orig +
    g_rot) / (2 sum w)`` (``responsivity`` 1), and their ``g_rms^2 = 1/2 sum w
    (g1^2 + g2^2 [- 2 sigma_g^2]) / sum w`` enters the weights only (reported as
    ``e_rms``).  Metacal estimates (kind ``metacal``: ``e1_corr, e2_corr`` with
    ``R11, R12, R21, R22`` per image) go through their own response, ``g_hat =
    <R>^-1 <e>`` per shear set (:func:`metacal_ensemble_shear`; ``<R>``
    recomputed in every bootstrap resample; ``responsivity`` is ``(R11 + R22) / 2``
    of ``<R>``, ``R11 .. R22`` its components, both averaged over the shear sets);
    their e_rms (on ``e - R g``, :func:`unsheared_metacal`) enters the weights
    only.  ``sigma_e`` is the per-component error of the estimate; the
    sigma_gamma cut is ``sigma_e / 2`` for distortions, ``sigma_e`` for shears and
    ``sigma_e / ((R11 + R22) / 2)`` for metacal (:func:`sigma_gamma`).

    A noisy fit also reports the paper's bias budget (section 9.3): the noise
    bias ``dm<a>_noise`` = noisy m minus the noiseless m of the same selected
    images with the same weights (paired bootstrap: the same resampled
    galaxies in both), and its responsivity part ``m<a>_responsivity`` = noisy
    m minus the noisy m through the noiseless e_rms's responsivity (the noisy
    e_rms against the noiseless e_rms of those galaxies); ``m<a>_rest`` =
    ``dm<a>_noise - m<a>_responsivity`` (insufficient dilution correction and
    noise rectification; for metacal the responsivity part is the noisy ``<e>``
    through the noisy ``<R>`` against through the noiseless ``<R>``, the rest the
    noise bias of ``<e>`` that the noisy ``<R>`` calibrates).  With ``realization`` >= 2, ``sigma_e_scatter_ratio``
    (:func:`sigma_e_scatter_ratio`).

    Selection: ``cuts.all_shears`` (default) keeps a galaxy only if it passes in
    every shear set, so the selection cannot depend on the applied shear; with
    ``all_shears=False`` (each shear set selects its own galaxies, the paper's
    way) the difference ``m<a>_selection`` = this m minus the every-shear m (same
    resamples) is the selection bias.

    PSF leakage: when the Dataset has per-galaxy target-PSF distortions
    ``psf_e1, psf_e2`` (dim galaxy) that vary over the selected galaxies, the
    model is ``e_hat = (1 + m) g + alpha e_PSF + c`` per component, with
    ``e_hat`` the galaxy's own pair estimate ``sum_r e_r / (2 R S_sh)`` (per
    realisation).  It is fitted jointly, with the pair weights, as one
    intercept per shear set plus ``alpha e_PSF`` (``alpha`` is then the
    within-shear-set regression slope); the intercepts, ``gamma_hat - alpha
    <e_PSF>_s`` (the weighted mean PSF distortion of the shear set), are fitted
    in ``gamma`` as without leakage, so ``c`` is the additive bias at zero PSF
    ellipticity.  Galaxies without a finite PSF distortion are then left out.
    Where a component does not vary (range <= :data:`PSF_E_CONSTANT`), or the
    variables are absent, its ``alpha`` is NaN (the attribute ``alpha_reason``
    says why) and ``m, c`` are exactly the plain fit's.  ``alpha`` multiplies
    the PSF *distortion* (adaptive moments, ``(Mxx - Myy, 2 Mxy) / (Mxx +
    Myy)``) and is dimensionless.

    Parameters
    ----------
    ds : xarray.Dataset
        Measurement Dataset (store layout), possibly Dask-backed.
    noisy : bool
        Use the ``*_noisy`` measurements.
    cuts : Cuts, optional
        Default :meth:`Cuts.noisy` / :meth:`Cuts.noiseless`.
    n_bootstrap : int
        Bootstrap resamplings (>= 2).
    seed : int
        Seed of the bootstrap resampling.
    quadratic : bool
        Also fit a ``q gamma^2`` term (then ``q1, q2`` are in the result).
    weighted : bool
        Use the weights of ``E:weightfunc`` (``False``: all weights 1).
    kind : {"distortion", "shear", "metacal"}, optional
        What ``e1_corr, e2_corr`` estimate (default: the Dataset's attribute
        ``estimate_kind``, else distortion).
    weights : {"paper", "noisy"}
        Weights of a noiseless fit (:data:`WEIGHT_CHOICES`); ignored by a noisy fit.
    erms_shear : {"removed", "kept"}
        Whether e_rms is measured with the applied shear taken out
        (:func:`unsheared_estimates`; default) or on the sheared estimates
        (:data:`ERMS_SHEAR_CHOICES`).
    by : str or (variable, bins), optional
        Also fit m, c per bin of a galaxy quantity (:func:`parse_bins`,
        :func:`galaxy_bin_values`): ``"snr:5"``, ``"r2:4"``, ``"mag:20,22,24"``.
        The bins use the whole fit's weights and responsivity (per resample;
        metacal: each bin's own ``<R>``), no leakage term, and the same
        bootstrap resamples.

    Returns
    -------
    xarray.Dataset
        Scalars ``m1, m2, c1, c2, m1_err, m2_err, c1_err, c2_err`` (and ``q1, q2,
        q1_err, q2_err``), ``alpha1, alpha2, alpha1_err, alpha2_err`` (NaN without
        varying PSF distortions), ``n_galaxies``, ``e_rms``, ``responsivity``,
        ``n_bootstrap_used``, ``n_bootstrap_dropped``; metacal: ``R11, R12, R21, R22`` and
        ``response (shear, component, shear_component)``; noisy: ``dm1_noise, dm2_noise,
        m1_responsivity, m2_responsivity, m1_rest, m2_rest`` with ``_err``,
        ``e_rms_noiseless``, ``responsivity_noiseless``, ``n_galaxies_noise_bias``,
        ``sigma_e_scatter_ratio``; per-shear selection: ``m1_selection,
        m2_selection`` with ``_err`` and ``n_galaxies_every_shear``; with ``by``:
        ``bin_lo, bin_hi, bin_n_galaxies, bin_m1, ...`` over dim ``bin``; per
        shear set ``gamma_hat (shear, component)`` (the ensemble estimate, not
        corrected for leakage), ``gamma_hat_err``, ``gamma (shear, component)``
        and, with leakage, ``psf_e_mean (shear, component)``; attrs ``cuts``
        (JSON), ``noisy``, ``n_bootstrap``, ``seed``, ``weights``, ``erms_shear``,
        ``selection``, ``alpha_reason``, ``noise_bias_reason``,
        ``scatter_reason``, ``by``.
        :func:`shear_bias_dict` turns it into the JSON dict of ``shera-dask fit --json``.
    """
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # no numpy warning reaches the user
        return _fit_shear_bias(ds, noisy=noisy, cuts=cuts, n_bootstrap=n_bootstrap, seed=seed,
                               quadratic=quadratic, weighted=weighted, kind=kind, weights=weights,
                               erms_shear=erms_shear, by=by)


def _fit_shear_bias(ds, *, noisy, cuts, n_bootstrap, seed, quadratic, weighted, kind, weights, erms_shear, by):
    if n_bootstrap < 2:
        raise InputError(f"n_bootstrap must be at least 2, got {n_bootstrap}")
    if weights not in WEIGHT_CHOICES:
        raise InputError(f"weights must be one of {', '.join(WEIGHT_CHOICES)}, got {weights!r}")
    if erms_shear not in ERMS_SHEAR_CHOICES:
        raise InputError(f"erms_shear must be one of {', '.join(ERMS_SHEAR_CHOICES)}, got {erms_shear!r}")
    if noisy and ds.sizes.get("realization", 0) == 0:
        raise DataError("noisy calibration asked for but the Dataset has no 'realization' dimension")
    cuts = cuts or (Cuts.noisy() if noisy else Cuts.noiseless())
    kind = estimate_kind(ds, kind)
    by = parse_bins(by) if by is not None else None
    arrays = calibration_arrays(ds, noisy, cuts, kind)
    mask = arrays[4]
    leak = psf_distortions(ds, mask)
    extra = None
    alpha_reason = ""
    if leak is not None:
        psf_e, varies = leak
        extra = np.broadcast_to(np.isfinite(psf_e[:, varies]).all(axis=1)[:, None, None], mask.shape)
        if not varies.all():
            alpha_reason = (f"alpha{int(np.flatnonzero(~varies)[0]) + 1}: the target-PSF distortion component "
                            "does not vary over the selected galaxies")
    elif all(v in ds.variables and ds[v].dims == ("galaxy",) for v in PSF_E_VARS):
        alpha_reason = "the target-PSF ellipticity does not vary over the selected galaxies"
    else:
        alpha_reason = "the galaxies share one target PSF (no per-galaxy psf_e1, psf_e2): no PSF leakage to fit"
    used = (mask & extra if extra is not None else mask).any(axis=(1, 2))
    n_gal = int(used.sum())
    if n_gal < 2:
        raise DataError(f"only {n_gal} galaxies pass the selection ({describe_cuts(cuts, kind)}); "
                        "cannot fit shear bias")
    inp = fit_inputs(ds, noisy=noisy, cuts=cuts, kind=kind, weighted=weighted, weights=weights,
                      erms_shear=erms_shear, arrays=arrays, mask_extra=extra)
    x = None
    model = FitModel(kind, inp.g, inp.e1.shape[2], quadratic)
    if leak is not None:
        # only varying components are regressed on (zero keeps the others out of the fit)
        x0 = np.array([np.mean(psf_e[used, a]) if varies[a] else 0.0 for a in (0, 1)])
        x = np.where(varies, np.nan_to_num(psf_e - x0), 0.0)   # shifted for the sums' precision
        model = dataclasses.replace(model, varies=varies, x0=x0)
    idx = np.flatnonzero(used)
    main = galaxy_sums(inp, x=x).take(idx)
    ones = np.ones((1, n_gal))
    point = evaluate_sums(main, ones, model)
    if not point["valid"][0]:
        empty = np.flatnonzero(~(point["gamma_hat"][0] == point["gamma_hat"][0]).all(axis=1))
        raise DataError("the selected galaxies do not constrain the fit"
                        + (f" (shear set(s) {empty.tolist()} have no selected galaxy)" if empty.size else ""))
    plain = dataclasses.replace(model, varies=None, x0=None)

    # the bias budget and the extra fits: sums over the same galaxies, so one bootstrap serves all
    parts: dict = {}
    reasons = {"noise_bias_reason": "", "scatter_reason": ""}
    if noisy:
        try:
            e0, r0, mask_b, resp0 = _noiseless_counterpart(ds, inp, erms_shear)
        except DataError as exc:
            reasons["noise_bias_reason"] = f"no noiseless counterpart: {exc}"
        else:
            parts["noisy_b"] = galaxy_sums(inp, mask=mask_b, x=x).take(idx)
            parts["clean_b"] = galaxy_sums(inp, mask=mask_b, e=e0, r=r0, x=x, response=resp0).take(idx)
            n_budget = int(mask_b.any(axis=(1, 2)).sum())
        if inp.e1.shape[3] >= 2:
            ratio, n_ratio = sigma_e_scatter_ratio(inp.e1, inp.e2, arrays[2], inp.mask)
        else:
            ratio, n_ratio = float("nan"), 0
            reasons["scatter_reason"] = "needs at least 2 noise realisations"
    every = None
    if not cuts.all_shears:
        # the every-shear selection is the per-shear one passed in all shear sets
        every_mask = np.broadcast_to(mask.all(axis=1, keepdims=True), mask.shape)
        every = fit_inputs(ds, noisy=noisy, cuts=dataclasses.replace(cuts, all_shears=True), kind=kind,
                            weighted=weighted, weights=weights, erms_shear=erms_shear,
                            arrays=(*arrays[:4], every_mask, arrays[5]), mask_extra=extra) \
            if (every_mask & (extra if extra is not None else True)).any() else None
        if every is not None:
            parts["every"] = galaxy_sums(every, x=x).take(idx)
    in_bins = None
    if by is not None:
        values = galaxy_bin_values(ds, by[0], noisy=noisy, mask=inp.mask)[idx]
        edges = bin_edges(values, by[1])
        which = np.digitize(values, edges) - 1
        in_bins = [(which == b).astype(float) for b in range(len(edges) - 1)]

    def evaluate(counts):
        res = evaluate_sums(main, counts, model)
        out = {"coef": (res["coef"], res["valid"]), "gamma_hat": (res["gamma_hat"], res["valid"]),
               "alpha": (res["alpha"], res["valid"])}
        if "noisy_b" in parts:
            n_, c_ = evaluate_sums(parts["noisy_b"], counts, model), evaluate_sums(parts["clean_b"], counts, model)
            n_s0 = evaluate_sums(parts["noisy_b"], counts, model, s=c_["s"])
            ok = n_["valid"] & c_["valid"] & n_s0["valid"]
            dm = n_["coef"][:, :, 0] - c_["coef"][:, :, 0]
            resp = n_["coef"][:, :, 0] - n_s0["coef"][:, :, 0]
            out["budget"] = (np.stack([dm, resp, dm - resp, c_["coef"][:, :, 0]], 1), ok)
            out["budget_erms"] = (np.stack([np.sqrt(c_["e_rms2"]), c_["responsivity"]], 1), ok)
        if "every" in parts:
            ev = evaluate_sums(parts["every"], counts, model)
            out["selection"] = (res["coef"][:, :, 0] - ev["coef"][:, :, 0], res["valid"] & ev["valid"])
        for b, inb in enumerate(in_bins or ()):
            # metacal: each bin is calibrated by its own response, as a survey calibrates its bins
            rb = evaluate_sums(main, counts * inb, plain, s=None if kind == "metacal" else res["s"])
            out[f"bin{b}"] = (rb["coef"], rb["valid"] & res["valid"])
        return out

    pt = {k: (v[0][0], v[1][0]) for k, v in evaluate(ones).items()}
    boot = bootstrap(evaluate, n_gal, n_bootstrap, seed)
    coef_valid = boot["coef"][1]
    n_used = int(coef_valid.sum())
    coef, err = pt["coef"][0], spread(*boot["coef"])                        # (2, P)
    gamma_hat = point["gamma_hat"][0]
    s_sh = float(point["responsivity"][0])
    e_rms = float(np.sqrt(point["e_rms2"][0]))
    alpha = pt["alpha"][0]
    alpha_err = np.where(np.isfinite(alpha), spread(*boot["alpha"]), np.nan)

    out = xr.Dataset(
        {
            "gamma_hat": (("shear", "component"), gamma_hat),
            "gamma_hat_err": (("shear", "component"), spread(*boot["gamma_hat"])),
            "gamma": (("shear", "component"), inp.g),
            "n_galaxies": ((), n_gal),
            "e_rms": ((), e_rms),
            "responsivity": ((), s_sh),
            "weights_e_rms": ((), float(inp.weights_e_rms)),
            "n_bootstrap_used": ((), n_used),
            "n_bootstrap_dropped": ((), int(n_bootstrap - n_used)),
        },
        coords={"shear": np.asarray(ds["shear"].values), "component": [1, 2]},
        attrs={"cuts": json.dumps(cuts.to_dict()), "noisy": int(noisy),
               "n_bootstrap": int(n_bootstrap), "seed": int(seed), "weighted": int(weighted),
               "estimate_kind": kind, "weights": weights if weighted else "unweighted",
               "erms_shear": erms_shear, "selection": "every-shear" if cuts.all_shears else "per-shear",
               "alpha_reason": alpha_reason if not np.isfinite(alpha).all() else "",
               "estimator": ("metacal g_hat = <R>^-1 <e> per shear set over the pairs" if kind == "metacal"
                             else "the paper's pair estimator (section 9)") + "; fit gamma_hat - gamma = m gamma + c",
               **reasons},
    )
    if kind == "metacal":   # the response used: per shear set, and its mean over the shear sets
        r_used = point["s"][0]
        out["response"] = (("shear", "component", "shear_component"), r_used)
        out = out.assign_coords(shear_component=[1, 2])
        for i in (0, 1):
            for j in (0, 1):
                out[f"R{i + 1}{j + 1}"] = ((), float(r_used[:, i, j].mean()))
    for p, name in enumerate(("m", "c", "q")[: coef.shape[1]]):
        for a in (0, 1):
            out[f"{name}{a + 1}"] = ((), float(coef[a, p]))
            out[f"{name}{a + 1}_err"] = ((), float(err[a, p]))
    for a in (0, 1):
        out[f"alpha{a + 1}"] = ((), float(alpha[a]))
        out[f"alpha{a + 1}_err"] = ((), float(alpha_err[a]))
    if leak is not None:
        xbar = main.leak[0].sum(0) / main.den_g.sum(0)[:, None]
        out["psf_e_mean"] = (("shear", "component"), np.where(varies, xbar + model.x0, np.nan))
        out.attrs["estimator"] += ("; with per-galaxy PSFs: joint weighted fit of per-galaxy pair "
                                   "estimates = shear-set intercept + alpha e_PSF")
    if "budget" in pt:
        vals, errs = pt["budget"][0], spread(*boot["budget"])              # (4, 2)
        for i, name in enumerate(("dm{}_noise", "m{}_responsivity", "m{}_rest", "m{}_noiseless")):
            for a in (0, 1):
                out[name.format(a + 1)] = ((), float(vals[i, a]))
                out[name.format(a + 1) + "_err"] = ((), float(errs[i, a]))
        out["e_rms_noiseless"] = ((), float(pt["budget_erms"][0][0]))
        out["responsivity_noiseless"] = ((), float(pt["budget_erms"][0][1]))
        out["n_galaxies_noise_bias"] = ((), n_budget)
    if noisy:
        out["sigma_e_scatter_ratio"] = ((), ratio)
        out["n_images_scatter"] = ((), n_ratio)
    if not cuts.all_shears:
        if "selection" in pt:
            sel, sel_err = pt["selection"][0], spread(*boot["selection"])
            out["n_galaxies_every_shear"] = ((), int(every.mask.any(axis=(1, 2)).sum()))
        else:
            sel = sel_err = np.full(2, np.nan)
            out.attrs["selection_reason"] = "no galaxy passes in every shear set"
        for a in (0, 1):
            out[f"m{a + 1}_selection"] = ((), float(sel[a]))
            out[f"m{a + 1}_selection_err"] = ((), float(sel_err[a]))
    if in_bins is not None:
        rows = {k: [] for k in ("bin_lo", "bin_hi", "bin_n_galaxies", "bin_n_bootstrap_dropped",
                                "bin_m1", "bin_m2", "bin_c1", "bin_c2",
                                "bin_m1_err", "bin_m2_err", "bin_c1_err", "bin_c2_err")}
        for b, inb in enumerate(in_bins):
            cb, vb = pt[f"bin{b}"]
            eb = spread(*boot[f"bin{b}"])
            rows["bin_lo"].append(edges[b])
            rows["bin_hi"].append(edges[b + 1])
            rows["bin_n_galaxies"].append(int(inb.sum()))
            rows["bin_n_bootstrap_dropped"].append(int(n_bootstrap - boot[f"bin{b}"][1].sum()))
            for a in (0, 1):
                rows[f"bin_m{a + 1}"].append(cb[a, 0] if vb else np.nan)
                rows[f"bin_c{a + 1}"].append(cb[a, 1] if vb else np.nan)
                rows[f"bin_m{a + 1}_err"].append(eb[a, 0])
                rows[f"bin_c{a + 1}_err"].append(eb[a, 1])
        for k, v in rows.items():
            out[k] = ("bin", np.asarray(v))
        out.attrs["by"] = by[0]
    return out


def _finite_or_none(value):
    """A JSON-ready value: non-finite floats (NaN, inf) become None, recursively."""
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_none(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def result_json(d: dict) -> str:
    """Strict JSON of a :func:`shear_bias_dict` (``null`` where a number is not finite, never bare NaN)."""
    return json.dumps(_finite_or_none(d), allow_nan=False)


#: scalar keys of :func:`shear_bias_dict` beyond RESULT_KEYS and LEAKAGE_KEYS, in order, where present
EXTRA_KEYS = ("q1", "q2", "q1_err", "q2_err", "e_rms", "responsivity", "R11", "R12", "R21", "R22", "weights_e_rms",
              "n_bootstrap_used", "n_bootstrap_dropped",
              "dm1_noise", "dm2_noise", "dm1_noise_err", "dm2_noise_err",
              "m1_responsivity", "m2_responsivity", "m1_responsivity_err", "m2_responsivity_err",
              "m1_rest", "m2_rest", "m1_rest_err", "m2_rest_err",
              "m1_noiseless", "m2_noiseless", "m1_noiseless_err", "m2_noiseless_err",
              "e_rms_noiseless", "responsivity_noiseless", "n_galaxies_noise_bias",
              "sigma_e_scatter_ratio", "n_images_scatter",
              "m1_selection", "m2_selection", "m1_selection_err", "m2_selection_err", "n_galaxies_every_shear")
_INT_KEYS = {"n_galaxies", "n_bootstrap_used", "n_bootstrap_dropped", "n_galaxies_noise_bias", "n_images_scatter",
             "n_galaxies_every_shear"}


def shear_bias_dict(result) -> dict[str, Any]:
    """The JSON-ready dict of a :func:`fit_shear_bias` result.

    Keys :data:`RESULT_KEYS`, then :data:`LEAKAGE_KEYS` (NaN where the PSF
    ellipticity does not vary, with ``alpha_reason``), then the present
    :data:`EXTRA_KEYS`, ``noisy``, ``estimate_kind``, ``weights``,
    ``erms_shear``, ``selection``, ``cuts`` and, with bins, ``by`` and ``bins``
    (a list of rows ``{lo, hi, n_galaxies, m1, m2, c1, c2, *_err,
    n_bootstrap_dropped}``).  Non-finite numbers stay NaN here;
    :func:`result_json` writes them as ``null``.
    """
    d: dict[str, Any] = {}
    for k in RESULT_KEYS:
        v = result[k].item()
        d[k] = int(v) if k == "n_galaxies" else float(v)
    for k in LEAKAGE_KEYS:
        d[k] = float(result[k].item()) if k in result else float("nan")
    if result.attrs.get("alpha_reason"):
        d["alpha_reason"] = result.attrs["alpha_reason"]
    for k in EXTRA_KEYS:
        if k in result:
            v = result[k].item()
            d[k] = int(v) if k in _INT_KEYS else float(v)
    for k in ("noise_bias_reason", "scatter_reason", "selection_reason"):
        if result.attrs.get(k):
            d[k] = result.attrs[k]
    d["noisy"] = bool(result.attrs.get("noisy", 0))
    d["estimate_kind"] = result.attrs.get("estimate_kind", "distortion")
    d["weights"] = result.attrs.get("weights", "paper")
    d["erms_shear"] = result.attrs.get("erms_shear", "kept")
    d["selection"] = result.attrs.get("selection", "every-shear")
    d["cuts"] = json.loads(result.attrs["cuts"])
    if "bin_lo" in result:
        d["by"] = result.attrs.get("by")
        names = {"bin_lo": "lo", "bin_hi": "hi", "bin_n_galaxies": "n_galaxies",
                 "bin_n_bootstrap_dropped": "n_bootstrap_dropped"}
        rows = []
        for b in range(result.sizes["bin"]):
            row = {}
            for var in ("bin_lo", "bin_hi", "bin_n_galaxies", "bin_m1", "bin_m2", "bin_c1", "bin_c2",
                        "bin_m1_err", "bin_m2_err", "bin_c1_err", "bin_c2_err", "bin_n_bootstrap_dropped"):
                v = result[var].values[b]
                key = names.get(var, var[4:])
                row[key] = int(v) if key in ("n_galaxies", "n_bootstrap_dropped") else float(v)
            rows.append(row)
        d["bins"] = rows
    return d
