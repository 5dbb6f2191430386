"""The fit's inputs: the arrays read from the Dataset, the weights and e_rms (self-consistent).

:func:`calibration_arrays` (estimates, sigma_e, catalogue weights, selection, shears as numpy),
:func:`fit_inputs` (``E:weightfunc`` weights and ``E:erms-nonoise`` / ``E:erms-noisy`` e_rms at
their fixed point, :func:`weights_and_erms`) in a :class:`FitInputs`; the weight and e_rms
choices :data:`WEIGHT_CHOICES`, :data:`ERMS_SHEAR_CHOICES`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import DataError
from .ensemble import (
    pair_weights,
    rms_distortion,
    unsheared_estimates,
    unsheared_noise_factor,
)
from .metacal import unsheared_metacal
from .selection import (
    RESPONSE_VARS,
    Cuts,
    as_gsrn,
    loaded_variables,
    selection_mask,
    shape_names,
)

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


def calibration_arrays(ds, noisy: bool, cuts: Cuts, kind: str | None = None):
    """Numpy inputs of the estimator: e1, e2, sigma_e (G,S,R,N), w_cosmos (G,), mask (G,S,N), g (S,2)."""
    names = shape_names(noisy)
    mask = selection_mask(ds, cuts, noisy=noisy, kind=kind)
    small = loaded_variables(ds, [names["e1_corr"], names["e2_corr"], names["sigma_e"], "weight"])
    e1 = as_gsrn(small[names["e1_corr"]], noisy).astype(float)
    e2 = as_gsrn(small[names["e2_corr"]], noisy).astype(float)
    sig = as_gsrn(small[names["sigma_e"]], noisy).astype(float)
    sig = np.where(np.isfinite(sig), sig, 0.0)
    m = np.asarray(mask.values)
    if not noisy:
        m = m[..., None]
    w_cosmos = np.asarray(small["weight"].values, float)
    g = np.stack([np.asarray(ds["g1"].values, float), np.asarray(ds["g2"].values, float)], -1)
    return e1, e2, sig, w_cosmos, m, g


def response_arrays(ds, noisy: bool) -> np.ndarray:
    """The metacal responses ``R_ij`` of every image as numpy (G, S, R, N, 2, 2)."""
    sfx = "_noisy" if noisy else ""
    names = [v + sfx for v in RESPONSE_VARS]
    small = loaded_variables(ds, names)
    r = np.stack([as_gsrn(small[n], noisy).astype(float) for n in names], -1)
    return r.reshape(r.shape[:-1] + (2, 2))


@dataclasses.dataclass
class FitInputs:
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


def fit_inputs(ds, *, noisy: bool, cuts: Cuts, kind: str, weighted: bool = True, weights: str = "paper",
                erms_shear: str = "removed", arrays=None, mask_extra=None) -> FitInputs:
    """Selection, weights and e_rms (self-consistent) of one fit.

    ``arrays``: :func:`calibration_arrays` of ``ds`` if already read (its mask
    is the selection).  ``mask_extra`` (G, S, N) bool further restricts the
    selection (PSF leakage: galaxies without a PSF distortion).  Weights:
    :data:`WEIGHT_CHOICES`; with ``weighted=False`` all weights are equal (the
    noise is still subtracted from a noisy e_rms).
    """
    e1, e2, sig, w_cosmos, mask, g = arrays if arrays is not None else calibration_arrays(ds, noisy, cuts, kind)
    if mask_extra is not None:
        mask = mask & mask_extra
    response = response_arrays(ds, noisy) if kind == "metacal" else None
    r1, r2 = unsheared_for_kind(e1, e2, g, kind, response) if erms_shear == "removed" else (e1, e2)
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
        w, e_rms = weights_and_erms(r1, r2, sig_w, w_cosmos, mask, sig_sub, kind=kind)
        w_e_rms = e_rms
    else:  # the noisy fit's weights, averaged over its realisations
        if "e1_corr_noisy" not in ds.variables or ds.sizes.get("realization", 0) == 0:
            raise DataError("--weights noisy needs the noisy measurements, and this Dataset has none")
        noisy_cuts = cuts if cuts.sigma_gamma_max is not None else dataclasses.replace(
            cuts, sigma_gamma_max=Cuts.noisy().sigma_gamma_max)
        n = fit_inputs(ds, noisy=True, cuts=noisy_cuts, kind=kind, weighted=True, erms_shear=erms_shear)
        w = n.weights.mean(axis=2, keepdims=True)
        w_e_rms = n.e_rms
        e_rms = _rms(r1, r2, w, mask, None, kind)
    return FitInputs(e1, e2, r1, r2, sig_sub, w, e_rms, w_e_rms, mask, g, kind, w_cosmos, response)


def unsheared_for_kind(e1, e2, g, kind, response=None):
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


def weights_and_erms(e1, e2, sig, w_cosmos, mask, sig_sub=None, n_iter=20, tol=1e-12, kind="distortion"):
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
