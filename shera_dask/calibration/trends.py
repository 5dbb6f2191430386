"""Binned trends of the calibration (paper Figs. 6 and 8): bias against galaxy and PSF properties, e_rms.

:func:`binned_statistics`; :func:`shear_bias_trends` (per-galaxy m against R2, |e| and Sersic n),
:func:`additive_bias_vs_psf` (per-galaxy additive bias against the target-PSF distortion, the
``plot`` panel of PSF leakage), :func:`erms_vs_magnitude`.
"""

from __future__ import annotations

import json

import numpy as np
import xarray as xr

from ..errors import DataError
from .ensemble import pair_terms, rms_distortion, unsheared_noise_factor
from .leakage import PSF_E_VARS, psf_distortions
from .metacal import inverse_2x2
from .per_galaxy import per_galaxy_bias, per_galaxy_shears
from .selection import Cuts, estimate_kind, loaded_variables, selection_mask
from .weighting import (
    calibration_arrays,
    fit_inputs,
    response_arrays,
    unsheared_for_kind,
    weights_and_erms,
)

# xarray (with pandas, ~0.4 s to import) is imported where a Dataset is built: importing the
# package needs numpy only


def binned_statistics(x, y, edges, weights=None):
    """Mean, standard error, median and count of ``y`` in bins of ``x``.

    Parameters
    ----------
    x, y : ndarray (n,)
    edges : ndarray (B+1,)
    weights : ndarray (n,), optional

    Returns
    -------
    dict of ndarray (B,): ``centre, count, mean, mean_err, median, median_err``
        (``median_err`` = 1.2533 x standard error, the Gaussian value).
    """
    x, y = np.asarray(x, float), np.asarray(y, float)
    w = np.ones_like(y) if weights is None else np.asarray(weights, float)
    good = np.isfinite(x) & np.isfinite(y) & np.isfinite(w) & (w > 0)
    x, y, w = x[good], y[good], w[good]
    edges = np.asarray(edges, float)
    nb = len(edges) - 1
    which = np.digitize(x, edges) - 1
    out = {k: np.full(nb, np.nan) for k in ("mean", "mean_err", "median", "median_err")}
    out["count"] = np.zeros(nb, int)
    out["centre"] = 0.5 * (edges[1:] + edges[:-1])
    for b in range(nb):
        sel = which == b
        n = int(sel.sum())
        out["count"][b] = n
        if n == 0:
            continue
        yb, wb = y[sel], w[sel]
        mean = np.sum(wb * yb) / np.sum(wb)
        out["mean"][b] = mean
        out["median"][b] = np.median(yb)
        if n > 1:
            n_eff = np.sum(wb) ** 2 / np.sum(wb ** 2)
            var = np.sum(wb * (yb - mean) ** 2) / np.sum(wb) * n / (n - 1)
            out["mean_err"][b] = np.sqrt(var / n_eff)
            out["median_err"][b] = 1.2533 * out["mean_err"][b]
    return out


def _trend_dataset(name, stats, edges):
    dim = f"{name}_bin"
    ds = xr.Dataset({k: (dim, v) for k, v in stats.items() if k != "centre"},
                    coords={dim: stats["centre"]})
    ds[f"{name}_edges"] = (f"{name}_edge", edges)
    return ds


def shear_bias_trends(ds, *, cuts: Cuts | None = None, noisy: bool = False, bins: dict | None = None):
    """Binned per-galaxy multiplicative bias against R2, |e| and Sersic n (Fig. 6 of the paper).

    Each galaxy's ``m`` is its fit over the shear sets of the exact per-galaxy
    shears (:func:`per_galaxy_shears`, :func:`per_galaxy_bias`), averaged over the
    two components; bins of the galaxy's mean R2 (over shears and rotations),
    of its intrinsic |e| (mean over shears of the solved intrinsic distortion)
    and of ``sersic_n`` when the Dataset has it.

    Returns
    -------
    dict name -> xarray.Dataset with ``count, mean, mean_err, median, median_err``
        over ``<name>_bin``; names ``R2``, ``e``, and ``sersic_n`` if present. Also
        ``"galaxies"``: the per-galaxy table (m, R2, e, sersic_n, weight, selected).
    """
    cuts = cuts or (Cuts.noisy() if noisy else Cuts.noiseless())
    mask = selection_mask(ds, cuts, noisy=noisy)
    if noisy:
        mask = mask.isel(realization=0)
    shears = per_galaxy_shears(ds, noisy=noisy)
    bias = per_galaxy_bias(shears, mask)
    r2name = "R2_noisy" if noisy else "R2"
    small = loaded_variables(ds, [r2name, "weight", "sersic_n"])
    r2 = small[r2name]
    if noisy:
        r2 = r2.isel(realization=0)
    table = xr.Dataset({
        "m": bias["m"],
        "R2": r2.where(mask).mean(("shear", "rotation")),
        "e": np.abs(shears["e1_int"] + 1j * shears["e2_int"]).where(mask).mean("shear"),
        "weight": small["weight"],
        "selected": mask.any("shear"),
    })
    if "sersic_n" in small:
        table["sersic_n"] = small["sersic_n"]
    bins = dict(bins or {})
    bins.setdefault("R2", np.linspace(1 / 3, 1.0, 9))
    bins.setdefault("e", np.linspace(0.0, 1.0, 9))
    bins.setdefault("sersic_n", np.array([0.1, 0.75, 1.25, 1.75, 2.5, 3.5, 4.5, 6.5]))
    sel = np.asarray(table["selected"].values)
    out = {"galaxies": table}
    for name in ("R2", "e", "sersic_n"):
        if name not in table:
            continue
        stats = binned_statistics(table[name].values[sel], table["m"].values[sel], bins[name],
                                  table["weight"].values[sel])
        out[name] = _trend_dataset(name, stats, bins[name])
    return out


def additive_bias_vs_psf(ds, result, *, n_bins: int = 8):
    """Per-galaxy additive shear bias in bins of the galaxy's target-PSF distortion.

    For every selected galaxy (pairs, and realisations for a noisy fit) the
    weighted mean over shear sets of ``e_hat - (1 + m) g [- q g^2]``, with ``m``
    (``q``) and the responsivity of ``result`` (metacal: ``e_hat = <R>_s^-1`` times
    the pair mean, with the fit's response of each shear set); binned in ``psf_e1`` (component
    1) and ``psf_e2`` (component 2) with the galaxies' summed pair weights.
    With leakage the bins follow ``c + alpha e_PSF`` of the fit.

    Parameters
    ----------
    ds : xarray.Dataset
        Measurement Dataset with per-galaxy ``psf_e1, psf_e2``.
    result : xarray.Dataset
        :func:`fit_shear_bias` of ``ds`` (its cuts, weighting, ``noisy`` are used).
    n_bins : int
        Equal-width bins between the 1st and 99th percentile of each component.

    Returns
    -------
    dict
        ``"psf_e1"``, ``"psf_e2"``: Datasets over ``psf_e<a>_bin`` with ``count,
        mean, mean_err, median, median_err`` (:func:`binned_statistics`) and the
        ``psf_e<a>_edges``, for the components that vary; ``"galaxies"``: per-galaxy
        ``bias1, bias2, psf_e1, psf_e2, weight`` of the selected galaxies.

    Raises
    ------
    DataError
        If the PSF distortion does not vary over the selected galaxies.
    """
    noisy = bool(result.attrs.get("noisy", 0))
    cuts = Cuts.from_dict(json.loads(result.attrs["cuts"]))
    kind = result.attrs.get("estimate_kind", "distortion")
    arrays = calibration_arrays(ds, noisy, cuts, kind)
    leak = psf_distortions(ds, arrays[4])
    if leak is None:
        raise DataError("the target-PSF distortions psf_e1, psf_e2 (galaxy) are absent or do not vary "
                        "over the selected galaxies: no PSF leakage to show")
    psf_e, varies = leak
    extra = np.broadcast_to(np.isfinite(psf_e[:, varies]).all(axis=1)[:, None, None], arrays[4].shape)
    mode = result.attrs.get("weights", "paper")
    # the fit's own weights (recomputed: the same fixed point of weights and e_rms)
    inp = fit_inputs(ds, noisy=noisy, cuts=cuts, kind=kind, weighted=bool(int(result.attrs.get("weighted", 1))),
                      weights="paper" if mode == "unweighted" else mode,
                      erms_shear=result.attrs.get("erms_shear", "kept"), arrays=arrays, mask_extra=extra)
    e1, e2, mask, g = inp.e1, inp.e2, inp.mask, inp.g
    num_g, den_g = pair_terms(e1, e2, inp.weights, mask)
    used = mask.any(axis=(1, 2))
    W = den_g.sum(1)
    out = {}
    table = {"weight": W[used]}
    if kind == "metacal":   # per galaxy and shear set: <R>_s^-1 times the pair sum, pair factor 1/2
        num_g = np.einsum("sij,gsj->gsi", inverse_2x2(np.asarray(result["response"].values, float)), num_g)
    for a in (0, 1):
        model = (1.0 + float(result[f"m{a + 1}"])) * g[:, a]
        if f"q{a + 1}" in result:
            model = model + float(result[f"q{a + 1}"]) * g[:, a] ** 2
        with np.errstate(all="ignore"):
            s = 0.5 if kind in ("shear", "metacal") else float(result["responsivity"])
            bias = (num_g[:, :, a].sum(1) / (2.0 * e1.shape[2] * s)
                    - den_g @ model) / W
        name = PSF_E_VARS[a]
        table[f"bias{a + 1}"], table[name] = bias[used], psf_e[used, a]
        if not varies[a]:
            continue
        lo, hi = np.percentile(psf_e[used, a], [1, 99])
        edges = np.linspace(lo, hi, int(n_bins) + 1)
        edges[-1] = np.nextafter(edges[-1], np.inf)
        stats = binned_statistics(psf_e[used, a], bias[used], edges, W[used])
        out[name] = _trend_dataset(name, stats, edges)
    out["galaxies"] = xr.Dataset({k: ("galaxy", v) for k, v in table.items()},
                                 coords={"galaxy": np.asarray(ds["galaxy"].values)[used]})
    return out


def erms_vs_magnitude(ds, *, cuts: Cuts | None = None, edges=None, erms_shear: str = "removed"):
    """rms distortion per component in bins of catalogue magnitude (Fig. 8 of the paper).

    The galaxies are those selected on the noisy images (all galaxies selected
    by ``cuts`` without the sigma_gamma cut when there are none); the applied
    shear is taken out of the estimates (:func:`unsheared_estimates`) unless
    ``erms_shear="kept"``.

    Returns
    -------
    xarray.Dataset over ``mag_bin``
        ``e_rms_noiseless`` (``E:erms-nonoise`` on the noiseless shapes, weights
        ``w_COSMOS / e_rms^2``), and when noisy measurements exist
        ``e_rms_noisy_raw`` (no noise subtraction) and ``e_rms_noisy``
        (``E:erms-noisy``, weights ``w_COSMOS / (sigma_e^2 + e_rms^2)``), plus ``count``.
    """
    has_noisy = "e1_corr_noisy" in ds.variables
    cuts = cuts or (Cuts.noisy() if has_noisy else Cuts.noiseless())
    kind = estimate_kind(ds)
    if "mag" not in ds.variables:
        raise DataError("e_rms versus magnitude needs the per-galaxy 'mag' variable")
    mag = np.asarray(ds["mag"].values, float)
    if edges is None:
        finite = mag[np.isfinite(mag)]
        edges = np.linspace(np.floor(finite.min() * 2) / 2, np.ceil(finite.max() * 2) / 2 + 1e-9, 7)
    edges = np.asarray(edges, float)
    nb = len(edges) - 1
    which = np.digitize(mag, edges) - 1
    res = {k: np.full(nb, np.nan) for k in ("e_rms_noiseless", "e_rms_noisy_raw", "e_rms_noisy")}
    count = np.zeros(nb, int)

    def shapes(e1, e2, g, noisy):
        if erms_shear != "removed":
            return e1, e2
        return unsheared_for_kind(e1, e2, g, kind, response_arrays(ds, noisy) if kind == "metacal" else None)

    e1, e2, sig, w_cosmos, mask, g = calibration_arrays(ds, False, Cuts.noiseless(
        **{k: v for k, v in cuts.to_dict().items() if k != "sigma_gamma_max"}), kind)
    e1, e2 = shapes(e1, e2, g, False)
    zero = np.zeros_like(sig)
    with np.errstate(all="ignore"):
        if has_noisy:
            n1, n2, nsig, _, nmask, _ = calibration_arrays(ds, True, cuts, kind)
            if erms_shear == "removed" and kind != "metacal":  # the noise of the unsheared estimates
                nsig = np.nan_to_num(nsig * unsheared_noise_factor(n1, n2, g, kind))
            n1, n2 = shapes(n1, n2, g, True)
            # the same galaxies for all three curves: those passing on the noisy images
            mask = mask & nmask.any(axis=2, keepdims=True)
            nw, _ = weights_and_erms(n1, n2, nsig, w_cosmos, nmask, nsig, kind=kind)
        w0, _ = weights_and_erms(e1, e2, zero, w_cosmos, mask, None, kind=kind)
        for b in range(nb):
            gal = which == b
            m0 = mask & gal[:, None, None]
            count[b] = int(m0.any(axis=(1, 2)).sum())
            if m0.any():
                res["e_rms_noiseless"][b] = rms_distortion(e1, e2, w0, m0)
            if has_noisy:
                mn = nmask & gal[:, None, None]
                if mn.any():
                    res["e_rms_noisy_raw"][b] = rms_distortion(n1, n2, nw, mn)
                    res["e_rms_noisy"][b] = rms_distortion(n1, n2, nw, mn, nsig)
    out = xr.Dataset({k: ("mag_bin", v) for k, v in res.items() if has_noisy or k == "e_rms_noiseless"},
                     coords={"mag_bin": 0.5 * (edges[1:] + edges[:-1])})
    out["count"] = ("mag_bin", count)
    out["mag_edges"] = ("mag_edge", edges)
    return out
