"""Shear calibration from the measurement Dataset (paper section 9).

The measurement Dataset (``docs/interfaces.md``, "Store layout") holds, for
every galaxy, shear set and rotation, the PSF-corrected distortions
``e1_corr, e2_corr`` and the diagnostics the selection needs.  This module turns
it into what the paper reports:

* selection cuts (:class:`Cuts`, :func:`selection_mask`), section 9.1 / 9.3;
* weights ``w = w_COSMOS / (sigma_e^2 + e_rms^2)`` (``E:weightfunc``), the rms
  ellipticity per component without noise (``E:erms-nonoise``) and with the
  measurement noise subtracted (``E:erms-noisy``), the responsivity
  ``S_sh = 1 - e_rms^2``;
* the ensemble estimator over original + rotated pairs (``E:shearest``) and
  per-component fits ``gamma_hat - gamma = m gamma + c`` (``E:calibbias``) with
  bootstrap errors over galaxies (:func:`fit_shear_bias`);
* for the metacal estimator (estimate kind ``metacal``: a distortion ``e`` with its
  own 2 x 2 response ``R`` per image), the response-calibrated ensemble estimate
  ``g_hat = <R>^-1 <e>`` per shear set (Sheldon & Huff 2017;
  :func:`metacal_ensemble_shear`) in place of ``E:shearest``;
* per-galaxy shears from the four original/rotated measurements, solving the
  exact shear transformation of distortions (Bernstein & Jarvis 2002,
  eq. 2-13) for intrinsic shape and shear (:func:`per_galaxy_shears`);
* binned trends of the shear error in R2, |e| and Sersic n
  (:func:`shear_bias_trends`) and e_rms against magnitude
  (:func:`erms_vs_magnitude`).

Conventions: distortions ``e = (Mxx - Myy, 2 Mxy) / (Mxx + Myy)`` are handled as
complex numbers ``e1 + i e2``; reduced shears likewise ``g1 + i g2`` (GalSim sign
convention); a counter-clockwise rotation by theta of the intrinsic galaxy
multiplies its distortion by ``exp(2 i theta)`` (90 degrees: ``e -> -e``).

The numerical core works on numpy arrays; the xarray layer only selects the
(small) measurement variables from a possibly Dask-backed store and loads
them, so opening a store with images never reads the pixels.
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from typing import Any

import numpy as np

from .errors import DataError, InputError

#: PSF-corrected shape variables (and their diagnostics) used by the estimator
_SHAPE_VARS = ("e1_corr", "e2_corr", "R2", "sigma_e", "flag")
#: what an estimate can be: a distortion (responsivity ``S_sh``), a shear, or metacal's distortion
#: with its own response matrix per image
ESTIMATE_KINDS = ("distortion", "shear", "metacal")
#: the metacal estimator's per-image response ``R_ij = d e_i / d g_j`` (beside ``e1_corr, e2_corr``)
RESPONSE_VARS = ("R11", "R12", "R21", "R22")
#: the JSON keys of :func:`shear_bias_dict`, in print order
RESULT_KEYS = ("m1", "m2", "c1", "c2", "m1_err", "m2_err", "c1_err", "c2_err", "n_galaxies")
#: the PSF-leakage keys of :func:`shear_bias_dict` (NaN where the PSF ellipticity does not vary)
LEAKAGE_KEYS = ("alpha1", "alpha2", "alpha1_err", "alpha2_err")
#: per-galaxy target-PSF distortions (dim galaxy) that the leakage fit regresses on
PSF_E_VARS = ("psf_e1", "psf_e2")
#: a PSF distortion component whose range over the selected galaxies is at most this
#: does not vary: no leakage is fitted for it (alpha NaN) and m, c are the plain fit's
PSF_E_CONSTANT = 1e-8


# ---------------------------------------------------------------------------
# exact shear transformation of distortions (Bernstein & Jarvis 2002, eq. 2-13)
# ---------------------------------------------------------------------------

def distortion_of_shear(g):
    """Distortion ``delta = 2 g / (1 + |g|^2)`` of a reduced shear ``g`` (complex, any shape)."""
    g = np.asarray(g, dtype=complex)
    return 2.0 * g / (1.0 + np.abs(g) ** 2)


def sheared_distortion(e, g):
    """Distortion of a galaxy of distortion ``e`` after the reduced shear ``g``.

    Bernstein & Jarvis (2002) eq. 2-13 in the frame where the shear's
    distortion ``delta`` is real and positive::

        e1' = (e1 + delta) / (1 + delta e1)
        e2' = e2 sqrt(1 - delta^2) / (1 + delta e1)

    rotated back to the original frame.  Exact for elliptical isophotes
    (second moments), i.e. for the moment matrix ``M' = A M A^T``.

    Parameters
    ----------
    e, g : complex array_like, broadcastable
        Intrinsic distortion ``e1 + i e2`` and reduced shear ``g1 + i g2``
        (``|g| < 1``).

    Returns
    -------
    complex ndarray, broadcast shape
    """
    e = np.asarray(e, dtype=complex)
    delta = distortion_of_shear(g)
    d = np.abs(delta)
    # unit phase exp(2 i phi) of the shear; 1 where there is no shear
    u = np.where(d > 0, delta / np.where(d > 0, d, 1.0), 1.0 + 0j)
    er = e * np.conj(u)
    den = 1.0 + d * er.real
    out = ((er.real + d) + 1j * er.imag * np.sqrt(1.0 - d * d)) / den
    return out * u


def rotated_distortion(e, theta_deg):
    """Distortion after a counter-clockwise rotation by ``theta_deg`` degrees: ``e exp(2 i theta)``."""
    return np.asarray(e, dtype=complex) * np.exp(2j * np.deg2rad(theta_deg))


# ---------------------------------------------------------------------------
# selection
# ---------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Cuts:
    """Selection cuts of section 9 (``None`` switches a cut off).

    Each per-image cut must hold in *every* rotation of a pair (original and
    rotated); with ``all_shears`` a galaxy must pass in every shear set, so that
    the selection cannot depend on the applied shear (otherwise the selection
    is done per (galaxy, shear set)).

    Attributes
    ----------
    r2_min : float or None
        Resolution cut ``R2 > r2_min`` (paper: 1/3).
    sigma_gamma_max : float or None
        ``sigma_gamma = sigma_e / 2 < sigma_gamma_max`` (paper: 0.21, noisy runs).
    e_tot_max : float or None
        ``|e_corr| < e_tot_max`` (paper: 2).
    mag_min, mag_max : float or None
        Catalogue magnitude window ``mag_min <= mag < mag_max``.
    edge_ratio_max : float or None
        Largest edge pixel / largest pixel of the noiseless image must not exceed
        this (paper section 8.2.1: 0.01).
    measurement_flags : bool
        Reject images whose measurement ``flag`` is non-zero.
    galaxy_flags : bool
        Reject galaxies whose ``galaxy_flag`` is non-zero.
    all_shears : bool
        Require a galaxy to pass in all shear sets (default).
    """

    r2_min: float | None = 1.0 / 3.0
    sigma_gamma_max: float | None = 0.21
    e_tot_max: float | None = 2.0
    mag_min: float | None = None
    mag_max: float | None = None
    edge_ratio_max: float | None = 0.01
    measurement_flags: bool = True
    galaxy_flags: bool = True
    all_shears: bool = True

    @classmethod
    def noiseless(cls, **changes) -> "Cuts":
        """Cuts for noiseless runs: no sigma_gamma cut (the paper cuts on magnitude instead)."""
        return dataclasses.replace(cls(sigma_gamma_max=None), **changes)

    @classmethod
    def noisy(cls, **changes) -> "Cuts":
        """Cuts for noisy runs (section 9.3): R2, sigma_gamma < 0.21, e_tot < 2, flags."""
        return dataclasses.replace(cls(), **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Cuts":
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise InputError(f"unknown selection cut(s) {sorted(unknown)}; known: "
                             f"{[f.name for f in dataclasses.fields(cls)]}")
        return cls(**d)


def _names(noisy: bool) -> dict[str, str]:
    suffix = "_noisy" if noisy else ""
    return {v: v + suffix for v in _SHAPE_VARS}


def _check_dataset(ds, noisy: bool, kind: str = "distortion", pairs_only: bool = True) -> None:
    need = list(_names(noisy).values()) + ["weight"]
    if kind == "metacal":
        need += [v + ("_noisy" if noisy else "") for v in RESPONSE_VARS]
    missing = [v for v in need if v not in ds.variables]
    if missing:
        kind = "noisy" if noisy else "noiseless"
        raise DataError(f"measurement Dataset lacks {missing} needed for the {kind} calibration; "
                        f"it has {sorted(map(str, ds.data_vars))}")
    for dim in ("galaxy", "shear", "rotation"):
        if dim not in ds.dims:
            raise DataError(f"measurement Dataset has no {dim!r} dimension (dims: {dict(ds.sizes)})")
    if "g1" not in ds.variables or "g2" not in ds.variables:
        raise DataError("measurement Dataset lacks the shear coordinates g1, g2 (shear)")
    problem = rotation_pair_problem(np.asarray(ds["rotation"].values, float))
    if problem is not None and (pairs_only or ds.sizes["rotation"] != 2):
        raise DataError(problem)


def rotation_pair_problem(rotations) -> str | None:
    """Why ``rotations`` (degrees) are not the pair the paper's estimator needs, or None if they are.

    The estimator (section 9) averages each galaxy at a rotation r and r + 90 degrees, where the
    intrinsic distortion changes sign and cancels: two rotations 90 degrees apart (mod 180).  Any
    other pair leaves the intrinsic shapes in the mean (a [0, 45] run gave c1 = 4e-2).
    """
    rot = [float(r) for r in np.asarray(rotations, float).ravel()]
    if len(rot) == 2 and math.isclose(abs(rot[1] - rot[0]) % 180.0, 90.0, abs_tol=1e-9):
        return None
    shown = "[" + ", ".join(f"{r:g}" for r in rot) + "]"
    return ("the shear calibration needs each galaxy at two rotations 90 degrees apart (paper section 9: only "
            f"then do the intrinsic shapes cancel), e.g. rotations: [0, 90]; the rotations are {shown}")


def _loaded(ds, names):
    """The named variables (those present) as an in-memory Dataset; images are never touched."""
    present = [n for n in names if n in ds.variables]
    return ds[present].load()


def _as_gsrn(da, noisy: bool) -> np.ndarray:
    """A per-image variable as numpy (galaxy, shear, rotation, realization); N = 1 without noise."""
    if noisy:
        return np.asarray(da.transpose("galaxy", "shear", "rotation", "realization").values)
    return np.asarray(da.transpose("galaxy", "shear", "rotation").values)[..., None]


def estimate_kind(ds, kind: str | None = None) -> str:
    """What ``e1_corr, e2_corr`` estimate: ``kind``, else the Dataset's ``estimate_kind``, else distortion."""
    kind = kind if kind is not None else ds.attrs.get("estimate_kind", "distortion")
    if kind not in ESTIMATE_KINDS:
        raise InputError(f"estimate kind must be one of {', '.join(ESTIMATE_KINDS)}, got {kind!r}")
    return kind


def sigma_gamma(sigma_e, kind: str = "distortion", response=None):
    """The paper's shear error ``sigma_gamma`` (section 9.3) of an estimate's per-component error.

    ``sigma_e`` is the error of the estimate itself: for a distortion (REGAUSS,
    BJ, LINEAR) ``sigma_gamma = sigma_e / 2``; a shear estimate's (KSB) is its
    shear error already.  For metacal the galaxy's shear estimate is ``g = R^-1 e``
    with its own response: the noise ``de`` of ``e`` gives ``dg = R^-1 de``, for
    the nearly diagonal R of a galaxy ``sigma_gamma = sigma_e / r`` with
    ``r = (R11 + R22) / 2`` (``response``, the image's own; infinite where
    ``r <= 0``).  The paper's ``sigma_e / 2`` is the same rule with the distortion's
    response ``de/dg = 2`` of a round galaxy.
    """
    if kind == "metacal":
        if response is None:
            raise InputError("the metacal sigma_gamma needs the response (R11 + R22) / 2")
        with np.errstate(divide="ignore", invalid="ignore"):
            out = sigma_e / response
        if hasattr(out, "where"):           # xarray: keep the dims
            return out.where(response > 0, np.inf)
        return np.where(np.asarray(response) > 0, out, np.inf)
    return sigma_e / 2.0 if kind == "distortion" else sigma_e


def selection_mask(ds, cuts: Cuts | None = None, *, noisy: bool = False, kind: str | None = None):
    """Which (galaxy, shear set[, realization]) pairs pass the selection.

    Parameters
    ----------
    ds : xarray.Dataset
        Measurement Dataset (store layout).
    cuts : Cuts, optional
        Default :meth:`Cuts.noiseless` or :meth:`Cuts.noisy`.
    noisy : bool
        Select on the ``*_noisy`` measurements (then the mask has a
        ``realization`` dimension).
    kind : {"distortion", "shear", "metacal"}, optional
        What the estimate is (default :func:`estimate_kind`): the sigma_gamma cut
        is ``sigma_e / 2 < sigma_gamma_max`` for distortions, ``sigma_e <
        sigma_gamma_max`` for shears and ``sigma_e / ((R11 + R22) / 2)`` for
        metacal (:func:`sigma_gamma`), whose images must also have a finite response.

    Returns
    -------
    xarray.DataArray of bool, dims (galaxy, shear) or (galaxy, shear, realization)
    """
    import xarray as xr

    cuts = cuts or (Cuts.noisy() if noisy else Cuts.noiseless())
    kind = estimate_kind(ds, kind)
    _check_dataset(ds, noisy, kind)
    names = _names(noisy)
    response = [v + ("_noisy" if noisy else "") for v in RESPONSE_VARS] if kind == "metacal" else []
    small = _loaded(ds, [*names.values(), *response, "mag", "galaxy_flag", "edge_ratio", "completed"])
    e1 = small[names["e1_corr"]]
    e2 = small[names["e2_corr"]]
    ok = np.isfinite(e1) & np.isfinite(e2)
    for v in response:
        ok &= np.isfinite(small[v])
    if cuts.r2_min is not None:
        ok &= small[names["R2"]] > cuts.r2_min
    if cuts.sigma_gamma_max is not None:
        trace = 0.5 * (small[response[0]] + small[response[3]]) if response else None
        ok &= sigma_gamma(small[names["sigma_e"]], kind, trace) < cuts.sigma_gamma_max
    if cuts.e_tot_max is not None:
        ok &= np.hypot(e1, e2) < cuts.e_tot_max
    if cuts.measurement_flags:
        ok &= small[names["flag"]] == 0
    if cuts.edge_ratio_max is not None and "edge_ratio" in small:
        ok &= ~(small["edge_ratio"] > cuts.edge_ratio_max)
    ok = ok.all("rotation")
    if cuts.all_shears:
        ok = ok.all("shear").broadcast_like(ok)
    per_galaxy = xr.ones_like(small["galaxy"], dtype=bool)
    if "completed" in small:  # galaxies of unfinished batches have no measurements
        per_galaxy &= small["completed"].astype(bool)
    if cuts.galaxy_flags and "galaxy_flag" in small:
        per_galaxy &= small["galaxy_flag"] == 0
    if "mag" in small:
        if cuts.mag_min is not None:
            per_galaxy &= small["mag"] >= cuts.mag_min
        if cuts.mag_max is not None:
            per_galaxy &= small["mag"] < cuts.mag_max
    elif cuts.mag_min is not None or cuts.mag_max is not None:
        raise DataError("a magnitude cut was asked for but the Dataset has no 'mag' variable")
    ok = ok & per_galaxy
    dims = ("galaxy", "shear", "realization") if noisy else ("galaxy", "shear")
    return ok.transpose(*dims).rename("selected")


# ---------------------------------------------------------------------------
# weights, e_rms, responsivity, ensemble estimator (pure numpy)
# ---------------------------------------------------------------------------

def pair_weights(w_cosmos, sigma_e, e_rms):
    """Weights ``w = w_COSMOS / (sigma_e^2 + e_rms^2)`` (``E:weightfunc``) of original+rotated pairs.

    Parameters
    ----------
    w_cosmos : ndarray (G,)
        Catalogue weights (inverse stamp selection function).
    sigma_e : ndarray (G, S, R, N)
        Per-image shape error per component; the pair's weight uses the mean
        of ``sigma_e^2`` over its R rotations.
    e_rms : float
        rms distortion per component.

    Returns
    -------
    ndarray (G, S, N)
    """
    s2 = np.nanmean(np.asarray(sigma_e, float) ** 2, axis=2)
    return np.asarray(w_cosmos, float)[:, None, None] / (s2 + e_rms ** 2)


def rms_distortion(e1, e2, weights, mask, sigma_e=None):
    """rms distortion per component, ``E:erms-nonoise`` or, with ``sigma_e``, ``E:erms-noisy``.

    ``e_rms^2 = 1/2 sum w (e1^2 + e2^2 [- 2 sigma_e^2]) / sum w`` over the
    selected images.

    Parameters
    ----------
    e1, e2 : ndarray (G, S, R, N)
        Distortions.
    weights : ndarray (G, S, N)
        Pair weights (shared by the R images of a pair).
    mask : ndarray of bool (G, S, N)
    sigma_e : ndarray (G, S, R, N), optional
        Per-component measurement error to subtract (noisy estimate).

    Returns
    -------
    float
        e_rms (NaN if its square is negative, which only noise can produce).
    """
    num, den = _erms_terms(e1, e2, weights, mask, sigma_e)
    e2ms = 0.5 * num.sum() / den.sum()
    return float(np.sqrt(e2ms)) if e2ms >= 0 else float("nan")


def _erms_terms(e1, e2, weights, mask, sigma_e=None):
    """Per-galaxy numerator and denominator sums of the e_rms^2 estimator, each (G,)."""
    sq = e1 ** 2 + e2 ** 2
    if sigma_e is not None:
        sq = sq - 2.0 * sigma_e ** 2
    w = np.where(mask, weights, 0.0)
    num = np.einsum("gsn,gsrn->g", w, np.where(mask[:, :, None, :], sq, 0.0))
    den = w.sum(axis=(1, 2)) * e1.shape[2]
    return num, den


def responsivity(e_rms):
    """Shear responsivity ``S_sh = 1 - e_rms^2`` of the distortion (section 9)."""
    return 1.0 - np.asarray(e_rms) ** 2


def _pair_terms(e1, e2, weights, mask):
    """Per-galaxy sums of the pair estimator: numerator (G, S, 2) and denominator (G, S)."""
    w = np.where(mask, weights, 0.0)
    esum = np.stack([np.nansum(np.where(mask[:, :, None, :], e, 0.0), axis=2) for e in (e1, e2)], -1)
    num = np.einsum("gsn,gsnc->gsc", w, esum)
    return num, w.sum(axis=2)


def ensemble_shear(e1, e2, weights, mask, s_sh):
    """Ensemble shear estimate per shear set, ``E:shearest``.

    ``gamma_hat_a = sum_i w_i sum_r e_a,i,r / (2 R S_sh sum_i w_i)``; with the
    paper's two rotations the denominator is ``4 S_sh sum w``.

    Parameters
    ----------
    e1, e2 : ndarray (G, S, R, N)
    weights : ndarray (G, S, N)
    mask : ndarray of bool (G, S, N)
    s_sh : float
        Responsivity.

    Returns
    -------
    ndarray (S, 2)
    """
    num, den = _pair_terms(e1, e2, weights, mask)
    return num.sum(0) / (2.0 * e1.shape[2] * s_sh * den.sum(0)[:, None])


# ---------------------------------------------------------------------------
# metacal: the response-calibrated ensemble estimate (Sheldon & Huff 2017)
# ---------------------------------------------------------------------------

def inverse_2x2(r):
    """Inverse of 2 x 2 matrices ``r (..., 2, 2)`` in closed form (NaN or inf where singular, no exception)."""
    r = np.asarray(r, float)
    a, b, c, d = r[..., 0, 0], r[..., 0, 1], r[..., 1, 0], r[..., 1, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.stack([np.stack([d, -b], -1), np.stack([-c, a], -1)], -2) / (a * d - b * c)[..., None, None]


def _response_terms(response, weights, mask):
    """Per-galaxy sums of the pair response: ``sum_n w sum_r R`` (G, S, 2, 2) over the selected pairs."""
    w = np.where(mask, weights, 0.0)
    rsum = np.sum(np.where(mask[:, :, None, :, None, None], np.nan_to_num(response), 0.0), axis=2)
    return np.einsum("gsn,gsnij->gsij", w, rsum)


def metacal_ensemble_shear(e1, e2, response, weights, mask):
    """Response-calibrated ensemble shear per shear set, ``g_hat = <R>^-1 <e>`` (Sheldon & Huff 2017).

    ``<e>_s = sum_i w_i sum_r e_i,r / (n_r sum_i w_i)`` and ``<R>_s`` the same
    weighted mean of the 2 x 2 responses over both members of each rotation pair,
    over the pairs selected in shear set ``s``: the pair cancels the intrinsic
    shape in ``<e>`` (a 90-degree rotation turns ``e`` into ``-e`` and leaves ``R``
    unchanged), and ``<R>`` is the response of that mean.

    Parameters
    ----------
    e1, e2 : ndarray (G, S, R, N)
        Metacal estimates (the noshear image's distortion).
    response : ndarray (G, S, R, N, 2, 2)
        Each image's ``R_ij = d e_i / d g_j``.
    weights : ndarray (G, S, N)
    mask : ndarray of bool (G, S, N)

    Returns
    -------
    g_hat : ndarray (S, 2)
    r_mean : ndarray (S, 2, 2)
        ``<R>_s``.
    """
    num, den = _pair_terms(e1, e2, weights, mask)
    num_r = _response_terms(response, weights, mask)
    return _metacal_shear(num.sum(0), num_r.sum(0), den.sum(0), e1.shape[2])


def _metacal_shear(num, num_r, den, n_rotations, r_mean=None):
    """``g_hat = <R>^-1 <e>`` (..., S, 2) and ``<R>`` (..., S, 2, 2) from the summed pair terms
    ``num (..., S, 2)``, ``num_r (..., S, 2, 2)``, ``den (..., S)``; ``r_mean`` replaces ``<R>``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        if r_mean is None:
            r_mean = num_r / (n_rotations * den[..., None, None])
        e_mean = num / (n_rotations * den[..., None])
    return np.einsum("...ij,...j->...i", inverse_2x2(r_mean), e_mean), r_mean


def unsheared_metacal(e1, e2, response, g):
    """The metacal estimates with the applied shear taken out to first order, ``e - R g``.

    ``R`` is each image's own response (measured on the sheared image), so what
    remains of the shear is ``O(|g|^2)`` per image: e.g. ``-2 g^3`` for a round
    galaxy, whose ``e = 2 g / (1 + g^2)``.  The noise this adds (that of ``R``
    times ``|g|``) is not subtracted by ``E:erms-noisy``; e_rms enters the metacal
    weights only.

    Parameters
    ----------
    e1, e2 : ndarray (G, S, R, N)
    response : ndarray (G, S, R, N, 2, 2)
    g : ndarray (S, 2)

    Returns
    -------
    (e1, e2) ndarrays (G, S, R, N)
    """
    rg = np.einsum("gsrnij,sj->gsrni", np.asarray(response, float), np.asarray(g, float))
    return np.asarray(e1, float) - rg[..., 0], np.asarray(e2, float) - rg[..., 1]


def linear_fit(gamma, gamma_hat, *, quadratic=False):
    """Least-squares fit of ``gamma_hat - gamma = m gamma + c [+ q gamma^2]``, vectorised.

    Parameters
    ----------
    gamma : ndarray (S,)
        True shear component over the shear sets.
    gamma_hat : ndarray (..., S)
        Estimates (leading axes: bootstrap samples, ...).
    quadratic : bool
        Add the ``q gamma^2`` term.

    Returns
    -------
    ndarray (..., 2 or 3)
        ``(m, c)`` or ``(m, c, q)``.
    """
    gamma = np.asarray(gamma, float)
    cols = [gamma, np.ones_like(gamma)] + ([gamma ** 2] if quadratic else [])
    design = np.stack(cols, axis=1)
    if np.linalg.matrix_rank(design) < design.shape[1]:
        raise InputError(f"the shear sets do not constrain the fit (gamma = {gamma.tolist()}); "
                         f"need at least {design.shape[1]} distinct values per component")
    return (np.asarray(gamma_hat, float) - gamma) @ np.linalg.pinv(design).T


# ---------------------------------------------------------------------------
# the fit's inputs: arrays, weights, e_rms
# ---------------------------------------------------------------------------

#: ``fit_shear_bias(weights=...)``: the weights of a noiseless fit.  "paper": ``E:weightfunc`` with
#: sigma_e = 0 (``w_COSMOS / e_rms^2``, the paper's noiseless estimator); "noisy": the noisy fit's
#: weights ``w_COSMOS / (sigma_e^2 + e_rms^2)`` (its sigma_e and e_rms), so that the noiseless and the
#: noisy fit differ only by the noise.  A noisy fit always uses the noisy weights.
WEIGHT_CHOICES = ("paper", "noisy")
#: ``fit_shear_bias(erms_shear=...)``: "removed" (default) measures e_rms on the estimates with the
#: applied shear taken out exactly (the intrinsic population's rms, whose responsivity ``S_sh``
#: is); "kept" on the sheared estimates as they are (adds 2 <|g|^2> <1 - 5|e|^2/2 + 3|e|^4/2> to
#: e_rms^2 for distortions, ~2e-3 with the 14 default shears: ~+0.2% in m)
ERMS_SHEAR_CHOICES = ("removed", "kept")
#: ``fit --selection``: "every-shear" (a galaxy must pass in every shear set: no shear-dependent
#: selection, by construction) or "per-shear" (each shear set selects its own galaxies, as in the
#: paper; then the difference to every-shear is reported as the selection bias)
SELECTION_CHOICES = ("every-shear", "per-shear")
#: galaxy quantities ``fit --by`` bins in: the median S/N of the fit's images, the mean resolution
#: R2 of the fit's images, the catalogue magnitude
BIN_VARIABLES = ("snr", "r2", "mag")


def _calibration_arrays(ds, noisy: bool, cuts: Cuts, kind: str | None = None):
    """Numpy inputs of the estimator: e1, e2, sigma_e (G,S,R,N), w_cosmos (G,), mask (G,S,N), g (S,2)."""
    names = _names(noisy)
    mask = selection_mask(ds, cuts, noisy=noisy, kind=kind)
    small = _loaded(ds, [names["e1_corr"], names["e2_corr"], names["sigma_e"], "weight"])
    e1 = _as_gsrn(small[names["e1_corr"]], noisy).astype(float)
    e2 = _as_gsrn(small[names["e2_corr"]], noisy).astype(float)
    sig = _as_gsrn(small[names["sigma_e"]], noisy).astype(float)
    sig = np.where(np.isfinite(sig), sig, 0.0)
    m = np.asarray(mask.values)
    if not noisy:
        m = m[..., None]
    w_cosmos = np.asarray(small["weight"].values, float)
    g = np.stack([np.asarray(ds["g1"].values, float), np.asarray(ds["g2"].values, float)], -1)
    return e1, e2, sig, w_cosmos, m, g


def _response_arrays(ds, noisy: bool) -> np.ndarray:
    """The metacal responses ``R_ij`` of every image as numpy (G, S, R, N, 2, 2)."""
    sfx = "_noisy" if noisy else ""
    names = [v + sfx for v in RESPONSE_VARS]
    small = _loaded(ds, names)
    r = np.stack([_as_gsrn(small[n], noisy).astype(float) for n in names], -1)
    return r.reshape(r.shape[:-1] + (2, 2))


def unsheared_estimates(e1, e2, g, kind: str = "distortion"):
    """The estimates with the applied shear taken out exactly.

    A distortion ``e`` of an image sheared by ``g`` becomes the distortion of
    the image sheared back by ``-g`` (:func:`sheared_distortion`; the inverse
    of a reduced shear is its negative); a shear estimate ``g'`` becomes
    ``(g' - g) / (1 - conj(g) g')`` (the inverse of the reduced-shear
    addition).  Exact for a perfect estimator; an estimator's own bias m
    leaves ``m g`` in it.

    Parameters
    ----------
    e1, e2 : ndarray (G, S, R, N)
    g : ndarray (S, 2)
        The applied reduced shears.
    kind : {"distortion", "shear"}

    Returns
    -------
    (e1, e2) ndarrays (G, S, R, N)
    """
    e = np.asarray(e1, float) + 1j * np.asarray(e2, float)
    gc = (np.asarray(g, float) @ np.array([1.0, 1j]))[None, :, None, None]
    with np.errstate(all="ignore"):
        if kind == "distortion":
            u = sheared_distortion(e, -gc)
        else:
            u = (e - gc) / (1.0 - np.conj(gc) * e)
    return u.real, u.imag


def unsheared_noise_factor(e1, e2, g, kind: str = "distortion", h: float = 1e-6):
    """How much taking the applied shear out scales an estimate's noise: ``sqrt(tr(J J^T) / 2)``.

    ``J`` is the 2 x 2 Jacobian of :func:`unsheared_estimates` at the estimate
    (central differences); white noise of per-component rms ``sigma`` on the
    estimate has ``E |dT|^2 = sigma^2 tr(J J^T)`` after it, so ``E:erms-noisy``
    on the unsheared estimates subtracts ``2 (factor sigma)^2``.  1 + O(|g|^2).

    Returns
    -------
    ndarray, the shape of ``e1``
    """
    e1, e2 = np.asarray(e1, float), np.asarray(e2, float)
    tr = np.zeros(np.broadcast(e1, e2).shape)
    for d1, d2 in ((h, 0.0), (0.0, h)):
        p1, p2 = unsheared_estimates(e1 + d1, e2 + d2, g, kind)
        m1, m2 = unsheared_estimates(e1 - d1, e2 - d2, g, kind)
        tr = tr + ((p1 - m1) ** 2 + (p2 - m2) ** 2) / (2 * h) ** 2
    with np.errstate(all="ignore"):
        return np.sqrt(0.5 * tr)


@dataclasses.dataclass
class _FitInputs:
    """What the estimator needs, arrays over (G galaxies, S shear sets, R rotations, N realisations)."""

    e1: np.ndarray          # (G, S, R, N) the estimates
    e2: np.ndarray
    r1: np.ndarray          # (G, S, R, N) the estimates e_rms is measured on
    r2: np.ndarray
    sig_sub: np.ndarray | None  # (G, S, R, N) noise subtracted in E:erms-noisy (None: noiseless)
    weights: np.ndarray     # (G, S, N) pair weights
    e_rms: float            # rms per component of the estimates (g_rms for shear estimates)
    weights_e_rms: float    # the e_rms in the weights' denominator
    mask: np.ndarray        # (G, S, N) selection
    g: np.ndarray           # (S, 2)
    kind: str
    w_cosmos: np.ndarray    # (G,)
    response: np.ndarray | None = None   # (G, S, R, N, 2, 2) metacal's R per image (None: other kinds)


def _fit_inputs(ds, *, noisy: bool, cuts: Cuts, kind: str, weighted: bool = True, weights: str = "paper",
                erms_shear: str = "removed", arrays=None, mask_extra=None) -> _FitInputs:
    """Selection, weights and e_rms (self-consistent) of one fit.

    ``arrays``: :func:`_calibration_arrays` of ``ds`` if already read (its mask
    is the selection).  ``mask_extra`` (G, S, N) bool further restricts the
    selection (PSF leakage: galaxies without a PSF distortion).  Weights:
    :data:`WEIGHT_CHOICES`; with ``weighted=False`` all weights are equal (the
    noise is still subtracted from a noisy e_rms).
    """
    e1, e2, sig, w_cosmos, mask, g = arrays if arrays is not None else _calibration_arrays(ds, noisy, cuts, kind)
    if mask_extra is not None:
        mask = mask & mask_extra
    response = _response_arrays(ds, noisy) if kind == "metacal" else None
    r1, r2 = _unsheared(e1, e2, g, kind, response) if erms_shear == "removed" else (e1, e2)
    sig_sub = None
    if noisy:  # E:erms-noisy: 2 sigma^2 of the estimates e_rms is measured on
        sig_sub = sig * unsheared_noise_factor(e1, e2, g, kind) \
            if erms_shear == "removed" and kind != "metacal" else sig
        sig_sub = np.where(np.isfinite(sig_sub), sig_sub, sig)
    if not weighted:
        w_cosmos = np.ones_like(w_cosmos)
    if noisy or weights == "paper" or not weighted:
        # E:weightfunc; the noiseless fit's sigma_e is 0 (its shapes have no measurement error)
        sig_w = sig if (noisy and weighted) else np.zeros_like(sig)
        w, e_rms = _weights_and_erms(r1, r2, sig_w, w_cosmos, mask, sig_sub, kind=kind)
        w_e_rms = e_rms
    else:  # the noisy fit's weights, averaged over its realisations
        if "e1_corr_noisy" not in ds.variables or ds.sizes.get("realization", 0) == 0:
            raise DataError("--weights noisy needs the noisy measurements, and this Dataset has none")
        noisy_cuts = cuts if cuts.sigma_gamma_max is not None else dataclasses.replace(
            cuts, sigma_gamma_max=Cuts.noisy().sigma_gamma_max)
        n = _fit_inputs(ds, noisy=True, cuts=noisy_cuts, kind=kind, weighted=True, erms_shear=erms_shear)
        w = n.weights.mean(axis=2, keepdims=True)
        w_e_rms = n.e_rms
        e_rms = _rms(r1, r2, w, mask, None, kind)
    return _FitInputs(e1, e2, r1, r2, sig_sub, w, e_rms, w_e_rms, mask, g, kind, w_cosmos, response)


def _unsheared(e1, e2, g, kind, response=None):
    """The estimates with the applied shear taken out: :func:`unsheared_metacal` (with ``response``)
    for metacal, else :func:`unsheared_estimates`."""
    if kind == "metacal":
        return unsheared_metacal(e1, e2, response, g)
    return unsheared_estimates(e1, e2, g, kind)


def _rms(e1, e2, weights, mask, sig_sub, kind):
    e_rms = rms_distortion(e1, e2, weights, mask, sig_sub)
    if not np.isfinite(e_rms):
        what = "g_rms^2" if kind == "shear" else "e_rms^2"
        raise DataError(f"the noise-subtracted {what} is negative: the shape errors sigma_e "
                        "exceed the scatter of the measured shapes")
    return e_rms


def _psf_distortions(ds, mask):
    """Per-galaxy target-PSF distortions for the leakage fit, or None when they do not vary.

    Parameters
    ----------
    ds : xarray.Dataset
        Measurement Dataset; ``psf_e1, psf_e2`` (dim galaxy) when each galaxy had
        its own target PSF (attributes or scalars of a global PSF do not count).
    mask : ndarray of bool (G, S, N)
        Selection.

    Returns
    -------
    None, or (psf_e, varies)
        ``psf_e`` ndarray (G, 2); ``varies`` bool (2,): the component's range
        over the selected galaxies with finite values exceeds :data:`PSF_E_CONSTANT`.
    """
    if not all(v in ds.variables and ds[v].dims == ("galaxy",) for v in PSF_E_VARS):
        return None
    psf_e = np.stack([np.asarray(ds[v].values, float) for v in PSF_E_VARS], -1)
    used = mask.any(axis=(1, 2))
    varies = np.zeros(2, bool)
    for a in (0, 1):
        x = psf_e[used, a]
        x = x[np.isfinite(x)]
        varies[a] = x.size > 1 and float(x.max() - x.min()) > PSF_E_CONSTANT
    return (psf_e, varies) if varies.any() else None


def _leakage_terms(num_g, den_g, x, full: bool = False):
    """Per-galaxy sums of the leakage fit: X (G, S, 2), XX (G, S, 2), XY (G, S, 2).

    ``x`` (G, 2) is the (shifted) PSF distortion, ``num_g, den_g`` as from
    :func:`_pair_terms`; the shear-set sums of these and of ``den_g, num_g``
    are all the within-shear-set regression needs.  ``full``: XY (G, S, 2, 2)
    with ``XY[..., a, b] = x_a num_b`` (metacal, whose shear estimate ``<R>^-1 num``
    mixes the components of ``num``).
    """
    xy = x[:, None, :, None] * num_g[:, :, None, :] if full else num_g * x[:, None, :]
    return den_g[..., None] * x[:, None, :], den_g[..., None] * x[:, None, :] ** 2, xy


def _leakage_fit(A, Y, X, XX, XY, scale):
    """Leakage ``alpha`` and the per-shear mean shifted PSF distortion from shear-set sums.

    The joint weighted least-squares fit of the per-galaxy shear estimates
    ``y_is = Y_is / (A_is scale)`` against one intercept per shear set and
    ``alpha x_i``: ``alpha = S_xy / S_xx`` with the within-shear-set sums
    ``S_xx = sum_s (XX_s - X_s^2 / A_s)``, ``S_xy = sum_s (XY_s - X_s Y_s / A_s) / scale``.

    Parameters
    ----------
    A : ndarray (..., S)
        Summed weights.
    Y, X, XX, XY : ndarray (..., S, 2)
    scale : float or ndarray (...)
        ``2 R S_sh``.

    Returns
    -------
    alpha : ndarray (..., 2)
    xbar : ndarray (..., S, 2)
        Weighted mean (shifted) PSF distortion per shear set.
    """
    scale = np.asarray(scale, float)[..., None]
    Ac = A[..., None]
    with np.errstate(all="ignore"):
        sxx = np.sum(XX - X ** 2 / Ac, axis=-2)
        sxy = np.sum(XY - X * Y / Ac, axis=-2) / scale
        return sxy / sxx, X / Ac


def _weights_and_erms(e1, e2, sig, w_cosmos, mask, sig_sub=None, n_iter=20, tol=1e-12, kind="distortion"):
    """Fixed point of ``w(e_rms)`` (``E:weightfunc`` with ``sig``) and ``e_rms(w)``.

    ``sig_sub`` (or ``True``: ``sig``) is the noise subtracted in ``E:erms-noisy``;
    None or False: ``E:erms-nonoise``.  Returns (weights (G,S,N), e_rms).
    """
    if sig_sub is True:
        sig_sub = sig
    elif sig_sub is False:
        sig_sub = None
    e_rms = 0.3
    for _ in range(n_iter):
        w = pair_weights(w_cosmos, sig, e_rms)
        new = _rms(e1, e2, w, mask, sig_sub, kind)
        if abs(new - e_rms) < tol:
            e_rms = new
            break
        e_rms = new
    return pair_weights(w_cosmos, sig, e_rms), e_rms


def _pair_factor(kind: str, e_rms):
    """``S`` of ``gamma_hat = sum w sum_r e / (2 R S sum w)``: the responsivity for distortions; 1/2
    for shear estimates, whose weighted mean over each rotation pair estimates g directly."""
    if kind == "shear":
        return np.full(np.shape(e_rms), 0.5)
    if kind != "distortion":
        raise InputError(f"no pair factor for estimate kind {kind!r} (metacal has its response R)")
    return responsivity(e_rms)


# ---------------------------------------------------------------------------
# the estimator on per-galaxy sums (point estimate and bootstrap alike)
# ---------------------------------------------------------------------------

@dataclasses.dataclass
class _Sums:
    """Per-galaxy partial sums of one estimator: everything it needs, summed over shear sets' images.

    ``num_g (G, S, 2)``, ``den_g (G, S)``: the pair estimator (:func:`_pair_terms`);
    ``num_e, den_e (G,)``: e_rms^2 (:func:`_erms_terms`); ``leak``: the leakage
    fit's (X, XX, XY), each (G, S, 2) (metacal: XY (G, S, 2, 2), every component
    of the estimate against every component of the PSF distortion), or None;
    ``num_r (G, S, 2, 2)``: metacal's pair response sums (:func:`_response_terms`), or None.
    """

    num_g: np.ndarray
    den_g: np.ndarray
    num_e: np.ndarray
    den_e: np.ndarray
    leak: tuple | None = None
    num_r: np.ndarray | None = None

    def take(self, idx) -> "_Sums":
        return _Sums(self.num_g[idx], self.den_g[idx], self.num_e[idx], self.den_e[idx],
                     None if self.leak is None else tuple(t[idx] for t in self.leak),
                     None if self.num_r is None else self.num_r[idx])


def _sums(inp: _FitInputs, mask=None, e=None, r=None, x=None, response=None) -> _Sums:
    """The per-galaxy sums of ``inp`` (optionally with another mask, estimates ``e = (e1, e2)``,
    e_rms estimates ``r``, metacal responses ``response``), with the leakage terms of the shifted
    PSF distortions ``x`` (G, 2)."""
    mask = inp.mask if mask is None else mask
    e1, e2 = (inp.e1, inp.e2) if e is None else e
    r1, r2 = (inp.r1, inp.r2) if r is None else r
    response = inp.response if response is None else response
    sig_sub = inp.sig_sub if e is None else None
    num_g, den_g = _pair_terms(e1, e2, inp.weights, mask)
    num_e, den_e = _erms_terms(r1, r2, inp.weights, mask, sig_sub)
    leak = None if x is None else _leakage_terms(num_g, den_g, x, full=inp.kind == "metacal")
    num_r = _response_terms(response, inp.weights, mask) if inp.kind == "metacal" else None
    return _Sums(num_g, den_g, num_e, den_e, leak, num_r)


@dataclasses.dataclass(frozen=True)
class _Model:
    """What turns sums into m, c: the estimate's kind, shears, rotations, the fit's terms."""

    kind: str
    g: np.ndarray               # (S, 2)
    n_rotations: int
    quadratic: bool = False
    varies: np.ndarray | None = None   # (2,) bool: leakage components fitted (None: no leakage)
    x0: np.ndarray | None = None       # (2,) shift of the PSF distortions


def _evaluate(sums: _Sums, counts, model: _Model, s=None) -> dict:
    """The estimator for each row of galaxy multiplicities ``counts`` (B, G).

    Parameters
    ----------
    sums : _Sums
    counts : ndarray (B, G)
        Galaxy multiplicities (ones: the point estimate; multinomial: bootstrap
        resamples; zeros outside a bin: that bin).
    model : _Model
    s : ndarray (B,), optional
        Pair factor (responsivity) to use instead of the one from the sums' e_rms;
        metacal: the response ``<R>`` (B, S, 2, 2) to use instead of the sums' own.

    Returns
    -------
    dict of arrays over B
        ``e_rms2 (B,)``, ``s (B,)`` (metacal: ``<R>`` (B, S, 2, 2)), ``responsivity
        (B,)`` (``S_sh``; 1 for shears; metacal: ``(R11 + R22) / 2`` of ``<R>``
        averaged over the shear sets), ``gamma_hat (B, S, 2)``, ``coef (B, 2, P)``
        (m, c[, q] per component), ``alpha (B, 2)`` (NaN where not fitted),
        ``valid (B,)``: the resample constrains the fit (every shear set has
        weight, a non-negative e_rms^2 for distortions, a response of positive
        determinant for metacal, finite coefficients).
    """
    counts = np.asarray(counts, float)
    metacal = model.kind == "metacal"
    with np.errstate(all="ignore"):
        e2ms = 0.5 * (counts @ sums.num_e) / (counts @ sums.den_e)
        num = np.einsum("bg,gsc->bsc", counts, sums.num_g)
        den = counts @ sums.den_g
        scale = 2.0 * model.n_rotations
        if metacal:   # g_hat = <R>^-1 <e> per shear set
            num_r = np.einsum("bg,gsij->bsij", counts, sums.num_r)
            gh, s = _metacal_shear(num, num_r, den, model.n_rotations, None if s is None else np.asarray(s, float))
            resp = 0.5 * (s[..., 0, 0] + s[..., 1, 1]).mean(axis=1)
            r_inv = inverse_2x2(s)
        else:
            if s is None:
                s = _pair_factor(model.kind, np.sqrt(np.clip(e2ms, 0.0, None)))
            s = np.asarray(s, float)
            gh = num / (scale * s[:, None, None] * den[:, :, None])
            resp = s if model.kind == "distortion" else np.ones_like(s)
        alpha = np.full((len(counts), 2), np.nan)
        inter = gh
        spread_ok = True
        if model.varies is not None:
            lt = [np.einsum("bg,gs...->bs...", counts, t) for t in sums.leak]
            if metacal:   # the regression of the calibrated estimates <R>^-1 num (pair factor 1/2)
                y = np.einsum("bsij,bsj->bsi", r_inv, num)
                lt[2] = np.einsum("bsij,bsij->bsi", r_inv, lt[2])
                a_b, xbar = _leakage_fit(den, y, *lt, np.full(len(counts), 0.5 * scale))
            else:
                a_b, xbar = _leakage_fit(den, num, *lt, scale * s)
            a_b = np.where(model.varies, a_b, 0.0)
            # a resample whose PSF distortions do not vary within the shear sets (one galaxy drawn
            # again and again) leaves alpha to rounding errors: it does not constrain the fit
            sxx = np.sum(lt[1] - lt[0] ** 2 / den[..., None], axis=1)
            spread_ok = (sxx > 1e-9 * np.sum(lt[1], axis=1))[:, model.varies].all(axis=1)
            inter = gh - a_b[:, None, :] * (xbar + model.x0)
            alpha = np.where(model.varies, a_b, np.nan)
        coef = np.stack([linear_fit(model.g[:, a], inter[..., a], quadratic=model.quadratic) for a in (0, 1)], 1)
    valid = np.isfinite(coef).all(axis=(1, 2)) & (den > 0).all(axis=1)
    if metacal:
        with np.errstate(invalid="ignore"):
            valid &= np.isfinite(s).all(axis=(1, 2, 3)) & \
                (s[..., 0, 0] * s[..., 1, 1] - s[..., 0, 1] * s[..., 1, 0] > 0).all(axis=1)
    else:
        valid &= np.isfinite(s)
    if model.kind == "distortion":
        valid &= e2ms >= 0
    if model.varies is not None:
        valid &= np.isfinite(alpha[:, model.varies]).all(axis=1) & spread_ok
    return {"e_rms2": e2ms, "s": s, "responsivity": resp, "gamma_hat": gh, "coef": coef, "alpha": alpha,
            "valid": valid}


def _bootstrap(evaluate, n_gal: int, n_bootstrap: int, seed: int) -> dict:
    """Resample the galaxies with replacement ``n_bootstrap`` times and collect ``evaluate(counts)``.

    ``evaluate`` maps counts (B, G) to ``{name: (values (B, ...), valid (B,))}``;
    the same resamples serve every name (paired bootstrap).  Returns
    ``{name: (values (n_bootstrap, ...), valid (n_bootstrap,))}``.
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 5]))
    out: dict = {}
    block = max(1, int(2_000_000 // max(1, n_gal)))
    for start in range(0, n_bootstrap, block):
        nb = min(block, n_bootstrap - start)
        counts = rng.multinomial(n_gal, np.full(n_gal, 1.0 / n_gal), size=nb).astype(float)
        for name, (values, valid) in evaluate(counts).items():
            out.setdefault(name, ([], []))
            out[name][0].append(values)
            out[name][1].append(valid)
    return {k: (np.concatenate(v), np.concatenate(ok)) for k, (v, ok) in out.items()}


def _spread(values, valid):
    """Standard deviation (ddof 1) over the valid resamples, NaN with fewer than 2."""
    v = np.asarray(values)[np.asarray(valid, bool)]
    if len(v) < 2:
        return np.full(np.shape(values)[1:], np.nan)
    with np.errstate(all="ignore"):
        return v.std(axis=0, ddof=1)


# ---------------------------------------------------------------------------
# the bias budget: noise bias, its responsivity part; selection bias; bins
# ---------------------------------------------------------------------------

def _noiseless_counterpart(ds, inp: _FitInputs, erms_shear: str):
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
    e1, e2, _, _, ok, g = _calibration_arrays(ds, False, clean, inp.kind)
    N = inp.e1.shape[3]
    e1, e2 = np.repeat(e1, N, axis=3), np.repeat(e2, N, axis=3)
    response = np.repeat(_response_arrays(ds, False), N, axis=3) if inp.kind == "metacal" else None
    r = _unsheared(e1, e2, g, inp.kind, response) if erms_shear == "removed" else (e1, e2)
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


def parse_bins(spec):
    """``"snr:5"`` (5 bins of equal galaxy numbers) or ``"mag:20,22,24"`` (edges) -> (variable, bins).

    Raises
    ------
    InputError
        Unknown variable, fewer than 1 bin, non-increasing edges.
    """
    if isinstance(spec, (tuple, list)):
        variable, bins = spec
    else:
        variable, _, bins = str(spec).partition(":")
    variable = str(variable).strip().lower()
    if variable not in BIN_VARIABLES:
        raise InputError(f"--by {spec!r}: bin variable must be one of {', '.join(BIN_VARIABLES)} "
                         "(e.g. snr:5, r2:4, mag:20,22,24)")
    if isinstance(bins, str):
        try:
            values = [float(v) for v in bins.split(",")] if bins.strip() else [5]
        except ValueError:
            raise InputError(f"--by {spec!r}: after the ':' give a number of bins or comma-separated edges") \
                from None
        bins = int(values[0]) if len(values) == 1 and float(values[0]).is_integer() else values
    if np.ndim(bins) == 0:
        if int(bins) < 1:
            raise InputError(f"--by {spec!r}: need at least one bin")
        return variable, int(bins)
    edges = np.asarray(bins, float)
    if len(edges) < 2 or not np.all(np.diff(edges) > 0) or not np.isfinite(edges).all():
        raise InputError(f"--by {spec!r}: bin edges must be at least two increasing finite numbers")
    return variable, edges


def galaxy_bin_values(ds, variable: str, *, noisy: bool, mask) -> np.ndarray:
    """Per-galaxy value (G,) of a :data:`BIN_VARIABLES` quantity over the fit's selected images.

    ``snr``: median S/N (``snr`` or ``snr_noisy``) of the galaxy's selected
    images; ``r2``: their mean ``R2``; ``mag``: the catalogue magnitude.
    NaN for galaxies without selected images.
    """
    sel = np.asarray(mask, bool)                               # (G, S, N)
    if variable == "mag":
        if "mag" not in ds.variables:
            raise DataError("--by mag needs the per-galaxy 'mag' variable, which this Dataset lacks")
        return np.where(sel.any(axis=(1, 2)), np.asarray(ds["mag"].values, float), np.nan)
    name = {"snr": "snr", "r2": "R2"}[variable] + ("_noisy" if noisy else "")
    if name not in ds.variables:
        raise DataError(f"--by {variable} needs the variable {name!r}, which this Dataset lacks")
    v = _as_gsrn(_loaded(ds, [name])[name], noisy).astype(float)            # (G, S, R, N)
    v = np.where(sel[:, :, None, :] & np.isfinite(v), v, np.nan)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)       # galaxies without images: NaN
        flat = v.reshape(v.shape[0], -1)
        out = np.nanmedian(flat, axis=1) if variable == "snr" else np.nanmean(flat, axis=1)
    return out


def _bin_edges(values, bins) -> np.ndarray:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        raise DataError("no selected galaxy has a finite value of the bin variable")
    if np.ndim(bins) == 0:  # equal numbers of galaxies per bin
        edges = np.quantile(finite, np.linspace(0.0, 1.0, int(bins) + 1))
        edges[-1] = np.nextafter(edges[-1], np.inf)
        return edges
    return np.asarray(bins, float)


# ---------------------------------------------------------------------------
# the fit with bootstrap errors
# ---------------------------------------------------------------------------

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
    import xarray as xr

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
    arrays = _calibration_arrays(ds, noisy, cuts, kind)
    mask = arrays[4]
    leak = _psf_distortions(ds, mask)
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
    inp = _fit_inputs(ds, noisy=noisy, cuts=cuts, kind=kind, weighted=weighted, weights=weights,
                      erms_shear=erms_shear, arrays=arrays, mask_extra=extra)
    x = None
    model = _Model(kind, inp.g, inp.e1.shape[2], quadratic)
    if leak is not None:
        # only varying components are regressed on (zero keeps the others out of the fit)
        x0 = np.array([np.mean(psf_e[used, a]) if varies[a] else 0.0 for a in (0, 1)])
        x = np.where(varies, np.nan_to_num(psf_e - x0), 0.0)   # shifted for the sums' precision
        model = dataclasses.replace(model, varies=varies, x0=x0)
    idx = np.flatnonzero(used)
    main = _sums(inp, x=x).take(idx)
    ones = np.ones((1, n_gal))
    point = _evaluate(main, ones, model)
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
            parts["noisy_b"] = _sums(inp, mask=mask_b, x=x).take(idx)
            parts["clean_b"] = _sums(inp, mask=mask_b, e=e0, r=r0, x=x, response=resp0).take(idx)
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
        every = _fit_inputs(ds, noisy=noisy, cuts=dataclasses.replace(cuts, all_shears=True), kind=kind,
                            weighted=weighted, weights=weights, erms_shear=erms_shear,
                            arrays=(*arrays[:4], every_mask, arrays[5]), mask_extra=extra) \
            if (every_mask & (extra if extra is not None else True)).any() else None
        if every is not None:
            parts["every"] = _sums(every, x=x).take(idx)
    in_bins = None
    if by is not None:
        values = galaxy_bin_values(ds, by[0], noisy=noisy, mask=inp.mask)[idx]
        edges = _bin_edges(values, by[1])
        which = np.digitize(values, edges) - 1
        in_bins = [(which == b).astype(float) for b in range(len(edges) - 1)]

    def evaluate(counts):
        res = _evaluate(main, counts, model)
        out = {"coef": (res["coef"], res["valid"]), "gamma_hat": (res["gamma_hat"], res["valid"]),
               "alpha": (res["alpha"], res["valid"])}
        if "noisy_b" in parts:
            n_, c_ = _evaluate(parts["noisy_b"], counts, model), _evaluate(parts["clean_b"], counts, model)
            n_s0 = _evaluate(parts["noisy_b"], counts, model, s=c_["s"])
            ok = n_["valid"] & c_["valid"] & n_s0["valid"]
            dm = n_["coef"][:, :, 0] - c_["coef"][:, :, 0]
            resp = n_["coef"][:, :, 0] - n_s0["coef"][:, :, 0]
            out["budget"] = (np.stack([dm, resp, dm - resp, c_["coef"][:, :, 0]], 1), ok)
            out["budget_erms"] = (np.stack([np.sqrt(c_["e_rms2"]), c_["responsivity"]], 1), ok)
        if "every" in parts:
            ev = _evaluate(parts["every"], counts, model)
            out["selection"] = (res["coef"][:, :, 0] - ev["coef"][:, :, 0], res["valid"] & ev["valid"])
        for b, inb in enumerate(in_bins or ()):
            # metacal: each bin is calibrated by its own response, as a survey calibrates its bins
            rb = _evaluate(main, counts * inb, plain, s=None if kind == "metacal" else res["s"])
            out[f"bin{b}"] = (rb["coef"], rb["valid"] & res["valid"])
        return out

    pt = {k: (v[0][0], v[1][0]) for k, v in evaluate(ones).items()}
    boot = _bootstrap(evaluate, n_gal, n_bootstrap, seed)
    coef_valid = boot["coef"][1]
    n_used = int(coef_valid.sum())
    coef, err = pt["coef"][0], _spread(*boot["coef"])                        # (2, P)
    gamma_hat = point["gamma_hat"][0]
    s_sh = float(point["responsivity"][0])
    e_rms = float(np.sqrt(point["e_rms2"][0]))
    alpha = pt["alpha"][0]
    alpha_err = np.where(np.isfinite(alpha), _spread(*boot["alpha"]), np.nan)

    out = xr.Dataset(
        {
            "gamma_hat": (("shear", "component"), gamma_hat),
            "gamma_hat_err": (("shear", "component"), _spread(*boot["gamma_hat"])),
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
        vals, errs = pt["budget"][0], _spread(*boot["budget"])              # (4, 2)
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
            sel, sel_err = pt["selection"][0], _spread(*boot["selection"])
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
            eb = _spread(*boot[f"bin{b}"])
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


# ---------------------------------------------------------------------------
# per-galaxy shears: exact solution of the four orig/rot equations
# ---------------------------------------------------------------------------

def _residual(x, obs, phases):
    """Residuals (..., 2R) of unknowns x = (e_int1, e_int2, g1, g2) (..., 4) against obs (..., R) complex."""
    e_int = x[..., 0] + 1j * x[..., 1]
    g = x[..., 2] + 1j * x[..., 3]
    pred = sheared_distortion(e_int[..., None] * phases, g[..., None])
    diff = pred - obs
    return np.concatenate([diff.real, diff.imag], axis=-1)


def solve_pair_shears(obs, rotations_deg, *, tol=1e-10, max_iter=30):
    """Intrinsic distortion and reduced shear from an original/rotated pair of distortions.

    Solves ``obs_r = T(e_int exp(2 i theta_r); g)`` for r = 1, 2 (4 real
    equations, 4 unknowns), with ``T`` the exact shear transformation
    (:func:`sheared_distortion`).  All systems are iterated together with
    Newton's method (central-difference Jacobians, batched 4x4 solves) from the
    linear estimate; systems still unconverged are handed one by one to
    :func:`scipy.optimize.root` (``hybr``).

    Parameters
    ----------
    obs : complex ndarray (..., 2)
        Measured distortions of the two rotations.
    rotations_deg : sequence of 2 floats
        Rotation angles (degrees) of the two images (paper: 0 and 90).
    tol : float
        Convergence: max |residual| (in distortion) below ``tol``.  Newton's
        method converges to ~1e-15 on exact inputs of the 0/90 pair; for
        non-orthogonal pairs and |e| > 0.8 the Newton iteration can stall, and
        ``scipy.optimize.root`` takes over from the linear estimate.

    Returns
    -------
    g : complex ndarray (...)
        Reduced shear (NaN where not converged or the input is not finite).
    e_int : complex ndarray (...)
        Intrinsic distortion of the unrotated galaxy (image r had
        ``e_int exp(2 i theta_r)`` before the shear).
    converged : bool ndarray (...)
    """
    from scipy.optimize import root

    obs = np.asarray(obs, dtype=complex)
    rot = np.asarray(rotations_deg, float)
    if obs.shape[-1] != 2 or rot.shape != (2,):
        raise InputError(f"need exactly two rotations, got obs shape {obs.shape} and rotations {rot}")
    phases = np.exp(2j * np.deg2rad(rot))
    if abs(phases[1] - phases[0]) < 1e-6:
        raise InputError(f"rotations {rot.tolist()} give the same intrinsic shape twice; the pair "
                         "does not separate shape from shear")
    shape = obs.shape[:-1]
    flat = obs.reshape(-1, 2)
    finite = np.isfinite(flat).all(axis=1)
    # linear start: obs_r ~ e_int p_r + 2 g  ->  two complex linear equations
    a = np.array([[phases[0], 2.0], [phases[1], 2.0]])
    sol0 = np.linalg.solve(a, np.where(finite[:, None], flat, 0).T).T
    x = np.stack([sol0[:, 0].real, sol0[:, 0].imag, sol0[:, 1].real, sol0[:, 1].imag], -1)
    h = 1e-6
    eye = np.eye(4) * h
    active = finite.copy()
    for _ in range(max_iter):
        if not active.any():
            break
        act_idx = np.flatnonzero(active)
        xa, oa = x[act_idx], flat[act_idx]
        f = _residual(xa, oa, phases)
        norm = np.abs(f).max(axis=1)
        done = norm < tol
        jac = np.stack([(_residual(xa + eye[k], oa, phases) - _residual(xa - eye[k], oa, phases)) / (2 * h)
                        for k in range(4)], axis=-1)
        with np.errstate(all="ignore"):
            ok_jac = np.isfinite(jac).all(axis=(1, 2)) & (np.abs(np.linalg.det(np.where(
                np.isfinite(jac), jac, 0))) > 1e-300)
            step = np.zeros_like(xa)
            step[ok_jac] = np.linalg.solve(jac[ok_jac], f[ok_jac][..., None])[..., 0]
        step[done | ~np.isfinite(step).all(axis=1)] = 0.0
        # damped Newton: halve the step until the residual decreases (keeps |e|, |g| < 1)
        lam = np.ones(len(xa))
        trial = xa - step
        for _ in range(12):
            with np.errstate(all="ignore"):
                tn = np.abs(_residual(trial, oa, phases)).max(axis=1)
            worse = ~(tn < norm) & ~done & (lam > 1e-3)
            if not worse.any():
                break
            lam[worse] *= 0.5
            trial[worse] = xa[worse] - lam[worse, None] * step[worse]
        x[act_idx] = trial
        stuck = ~done & ~(lam > 1e-3)
        active[act_idx[done | stuck]] = False
    res = np.full(len(flat), np.inf)
    res[finite] = np.abs(_residual(x[finite], flat[finite], phases)).max(axis=1)
    converged = res < tol
    for i in np.flatnonzero(finite & ~converged):
        start = np.array([sol0[i, 0].real, sol0[i, 0].imag, sol0[i, 1].real, sol0[i, 1].imag])
        for x0 in (start, x[i]):
            if not np.isfinite(x0).all():
                continue
            sol = root(lambda v: _residual(v, flat[i], phases), x0, method="hybr", tol=1e-14)
            # hybr may report "no further improvement" at a residual of 1e-16: judge by the residual
            if np.isfinite(sol.x).all() and np.abs(_residual(sol.x, flat[i], phases)).max() < tol:
                x[i], converged[i] = sol.x, True
                break
    g = np.where(converged, x[:, 2] + 1j * x[:, 3], np.nan + 0j)
    e_int = np.where(converged, x[:, 0] + 1j * x[:, 1], np.nan + 0j)
    return g.reshape(shape), e_int.reshape(shape), converged.reshape(shape)


def per_galaxy_shears(ds, *, noisy: bool = False, realization: int = 0, tol=1e-10):
    """Per-galaxy shear estimates from the PSF-corrected orig/rot distortions (section 9.2).

    Parameters
    ----------
    ds : xarray.Dataset
        Measurement Dataset.
    noisy, realization :
        Use ``*_noisy`` measurements of this realisation.

    Returns
    -------
    xarray.Dataset, dims (galaxy, shear)
        ``g1_hat, g2_hat`` (reduced shear), ``e1_int, e2_int`` (intrinsic
        distortion of the original image), ``converged`` (bool).
    """
    import xarray as xr

    _check_dataset(ds, noisy, pairs_only=False)  # any two distinct rotations: solved per galaxy
    names = _names(noisy)
    small = _loaded(ds, [names["e1_corr"], names["e2_corr"]])
    e = small[names["e1_corr"]] + 1j * small[names["e2_corr"]]
    if noisy:
        e = e.isel(realization=realization)
    e = e.transpose("galaxy", "shear", "rotation")
    g, e_int, conv = solve_pair_shears(np.asarray(e.values), np.asarray(ds["rotation"].values, float),
                                       tol=tol)
    dims = ("galaxy", "shear")
    return xr.Dataset(
        {"g1_hat": (dims, g.real), "g2_hat": (dims, g.imag),
         "e1_int": (dims, e_int.real), "e2_int": (dims, e_int.imag), "converged": (dims, conv)},
        coords={"galaxy": ds["galaxy"].values, "shear": ds["shear"].values,
                "g1": ("shear", np.asarray(ds["g1"].values)), "g2": ("shear", np.asarray(ds["g2"].values))},
    )


def per_galaxy_bias(shears, mask=None):
    """Per-galaxy, per-component fit of ``g_hat - g = m g + c`` over the shear sets.

    Parameters
    ----------
    shears : xarray.Dataset
        Output of :func:`per_galaxy_shears`.
    mask : xarray.DataArray of bool (galaxy, shear), optional
        Extra selection (e.g. :func:`selection_mask`).

    Returns
    -------
    xarray.Dataset, dims (galaxy,)
        ``m1, m2, c1, c2``, ``m`` (mean of the components) and ``n_shears`` used.
    """
    import xarray as xr

    ok = np.asarray(shears["converged"].values)
    if mask is not None:
        ok = ok & np.asarray(mask.transpose("galaxy", "shear").values)
    out = {}
    for a in (1, 2):
        g = np.asarray(shears[f"g{a}"].values, float)[None, :]
        y = np.asarray(shears[f"g{a}_hat"].values, float) - g
        wt = ok.astype(float)
        y = np.where(ok, y, 0.0)
        s0, s1, s2 = wt.sum(1), (wt * g).sum(1), (wt * g * g).sum(1)
        t0, t1 = (wt * y).sum(1), (wt * g * y).sum(1)
        det = s0 * s2 - s1 * s1
        with np.errstate(all="ignore"):
            m = np.where(det > 0, (s0 * t1 - s1 * t0) / det, np.nan)
            c = np.where(det > 0, (s2 * t0 - s1 * t1) / det, np.nan)
        out[f"m{a}"], out[f"c{a}"] = m, c
    res = xr.Dataset({k: ("galaxy", v) for k, v in out.items()},
                     coords={"galaxy": shears["galaxy"].values})
    res["m"] = 0.5 * (res["m1"] + res["m2"])
    res["n_shears"] = ("galaxy", ok.sum(1))
    return res


# ---------------------------------------------------------------------------
# binned trends
# ---------------------------------------------------------------------------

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
    import xarray as xr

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
    import xarray as xr

    cuts = cuts or (Cuts.noisy() if noisy else Cuts.noiseless())
    mask = selection_mask(ds, cuts, noisy=noisy)
    if noisy:
        mask = mask.isel(realization=0)
    shears = per_galaxy_shears(ds, noisy=noisy)
    bias = per_galaxy_bias(shears, mask)
    r2name = "R2_noisy" if noisy else "R2"
    small = _loaded(ds, [r2name, "weight", "sersic_n"])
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
    import xarray as xr

    noisy = bool(result.attrs.get("noisy", 0))
    cuts = Cuts.from_dict(json.loads(result.attrs["cuts"]))
    kind = result.attrs.get("estimate_kind", "distortion")
    arrays = _calibration_arrays(ds, noisy, cuts, kind)
    leak = _psf_distortions(ds, arrays[4])
    if leak is None:
        raise DataError("the target-PSF distortions psf_e1, psf_e2 (galaxy) are absent or do not vary "
                        "over the selected galaxies: no PSF leakage to show")
    psf_e, varies = leak
    extra = np.broadcast_to(np.isfinite(psf_e[:, varies]).all(axis=1)[:, None, None], arrays[4].shape)
    mode = result.attrs.get("weights", "paper")
    # the fit's own weights (recomputed: the same fixed point of weights and e_rms)
    inp = _fit_inputs(ds, noisy=noisy, cuts=cuts, kind=kind, weighted=bool(int(result.attrs.get("weighted", 1))),
                      weights="paper" if mode == "unweighted" else mode,
                      erms_shear=result.attrs.get("erms_shear", "kept"), arrays=arrays, mask_extra=extra)
    e1, e2, mask, g = inp.e1, inp.e2, inp.mask, inp.g
    num_g, den_g = _pair_terms(e1, e2, inp.weights, mask)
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
    import xarray as xr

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
        return _unsheared(e1, e2, g, kind, _response_arrays(ds, noisy) if kind == "metacal" else None)

    e1, e2, sig, w_cosmos, mask, g = _calibration_arrays(ds, False, Cuts.noiseless(
        **{k: v for k, v in cuts.to_dict().items() if k != "sigma_gamma_max"}), kind)
    e1, e2 = shapes(e1, e2, g, False)
    zero = np.zeros_like(sig)
    with np.errstate(all="ignore"):
        if has_noisy:
            n1, n2, nsig, _, nmask, _ = _calibration_arrays(ds, True, cuts, kind)
            if erms_shear == "removed" and kind != "metacal":  # the noise of the unsheared estimates
                nsig = np.nan_to_num(nsig * unsheared_noise_factor(n1, n2, g, kind))
            n1, n2 = shapes(n1, n2, g, True)
            # the same galaxies for all three curves: those passing on the noisy images
            mask = mask & nmask.any(axis=2, keepdims=True)
            nw, _ = _weights_and_erms(n1, n2, nsig, w_cosmos, nmask, nsig, kind=kind)
        w0, _ = _weights_and_erms(e1, e2, zero, w_cosmos, mask, None, kind=kind)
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


# ---------------------------------------------------------------------------
# the selection in words
# ---------------------------------------------------------------------------

#: fewer galaxies than this make a fit a demonstration, not a calibration statement: with
#: e_rms ~ 0.4 and 14 shears of |g| <= 0.05 the statistical error of m is then above ~0.5%
#: (the paper's 17,706 galaxies give ~0.1%)
MIN_CALIBRATION_GALAXIES = 100


#: (Cuts field, words) of each cut, in the order they are applied
_CUT_WORDS = (("galaxy_flags", "without a galaxy flag"), ("measurement_flags", "measured without a flag"),
              ("edge_ratio_max", "edge/peak flux <= {:g}"), ("r2_min", "resolution R2 > {:.3g}"),
              ("sigma_gamma_max", "sigma_gamma < {:g}"), ("e_tot_max", "|e| < {:g}"),
              ("mag_min", "mag >= {:g}"), ("mag_max", "mag < {:g}"))
#: the sigma_gamma cut in words, per estimate kind (section 9.3: sigma_gamma = sigma_e / 2 for distortions)
_SIGMA_GAMMA_WORDS = {"distortion": "sigma_gamma = sigma_e/2 < {:g}", "shear": "sigma_g = sigma_e < {:g}",
                      "metacal": "sigma_gamma = sigma_e/R < {:g} (R = (R11 + R22)/2 of the image)"}


def _cut_words(cuts: Cuts, kind: str = "distortion") -> list[tuple[str, dict]]:
    """(words, the cut's field value) of every active cut, in the order they are applied."""
    steps = []
    for name, words in _CUT_WORDS:
        value = getattr(cuts, name)
        if name == "sigma_gamma_max":
            words = _SIGMA_GAMMA_WORDS[kind]
        if value is not None and value is not False:
            steps.append((words.format(value), {name: value}))
    return steps


def describe_cuts(cuts: Cuts, kind: str = "distortion") -> str:
    """The selection in words, e.g. ``resolution R2 > 0.333, |e| < 2, ..., in every shear set``."""
    words = [w for w, _ in _cut_words(cuts, kind)]
    words.append("in every shear set" if cuts.all_shears else "per shear set")
    return ", ".join(words)


def selection_in_words(cuts: Cuts) -> str:
    """What the shear-set rule of the selection does to selection bias, in words."""
    if cuts.all_shears:
        return ("every shear set must pass (a galaxy is kept or dropped in all of them): the selection "
                "cannot depend on the applied shear, so there is no selection bias by construction; "
                "--selection per-shear measures it")
    return ("each shear set selects its own galaxies (the paper's way): m includes the selection bias, "
            "reported as m_selection = this m minus the every-shear-set m")


def cut_counts(ds, cuts: Cuts | None = None, *, noisy: bool = False, kind: str | None = None
               ) -> list[tuple[str, int]]:
    """Galaxies left after each cut, applied one after the other.

    Returns
    -------
    list of (words, count): first ``("measured", n)`` (completed galaxies with
    finite shapes), then one entry per active cut of ``cuts`` in the order of
    :func:`_cut_words`; the last count is the number of galaxies fitted.
    """
    cuts = cuts or (Cuts.noisy() if noisy else Cuts.noiseless())
    kind = estimate_kind(ds, kind)
    none = Cuts(r2_min=None, sigma_gamma_max=None, e_tot_max=None, edge_ratio_max=None,
                measurement_flags=False, galaxy_flags=False, all_shears=cuts.all_shears)
    dims = ("shear", "realization") if noisy else ("shear",)
    _check_dataset(ds, noisy, kind)
    response = [v + ("_noisy" if noisy else "") for v in RESPONSE_VARS] if kind == "metacal" else []
    ds = _loaded(ds, [*_names(noisy).values(), *response, "weight", "g1", "g2", "mag", "galaxy_flag",
                      "edge_ratio", "completed"])  # read once, not once per cut

    def count(c):
        return int(selection_mask(ds, c, noisy=noisy, kind=kind).any(dims).sum())

    out = [("with shapes", count(none))]
    active: dict = {}
    for words, fields_ in _cut_words(cuts, kind):
        active.update(fields_)
        out.append((words, count(dataclasses.replace(none, **active))))
    return out


def cut_counts_in_words(counts: list[tuple[str, int]]) -> str:
    """``107 galaxies with shapes; 105 without a galaxy flag; ...`` from :func:`cut_counts`."""
    return "; ".join(f"{n} {words}" if i else f"{n} galaxies {words}" for i, (words, n) in enumerate(counts))


def sample_size_note(n_galaxies: int) -> str | None:
    """A warning line when a fit rests on too few galaxies to be a calibration statement, else None."""
    if n_galaxies >= MIN_CALIBRATION_GALAXIES:
        return None
    count = "1 galaxy" if n_galaxies == 1 else f"{n_galaxies} galaxies"
    return (f"{count} is too small a sample to be a calibration statement (it shows that the "
            f"pipeline runs; fit at least {MIN_CALIBRATION_GALAXIES}: a larger catalogue, e.g. GalSim's COSMOS "
            "sample from `galsim_download_cosmos -s 25.2` run with `catalog: "
            "COSMOS_25.2_training_sample/real_galaxy_catalog_25.2.fits` (README: A real calibration), or a "
            "resolution cut that suits the target PSF)")
