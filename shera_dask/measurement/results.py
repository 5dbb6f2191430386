"""What every estimator stores: the variables of the store group ``measurements/<name>``.

In a group ``e1, e2`` are always the estimator's PSF-corrected estimate
(distortions, or KSB's shears) and ``flag`` its per-image bit field
(:data:`~shera_dask.measurement.flags.FLAGS`).  Built-ins add their adaptive
moments (the observed distortions as ``e1_observed, e2_observed``), ``R2,
sigma_e, snr``; metacal adds ``R2, sigma_e, snr`` and its response ``R11, R12,
R21, R22``; plugins add ``weight, sigma_e, R2, plugin_flag`` and whatever
else they return.  The top-level variables of a store
(:data:`TOP_LEVEL_KEYS`, today's layout) hold the first estimator's results.
Pure functions of arrays: no I/O.
"""

from __future__ import annotations

import numpy as np

from .estimators import PLUGIN_STANDARD_KEYS, Estimator, run_plugin
from .hsm import MOMENT_KEYS, corrected_keys
from .metacal import METACAL_KEYS

__all__ = ["TOP_LEVEL_KEYS", "group_keys", "measure_for_store", "top_level_values"]

#: the run store's top-level per-image variables (the first estimator's results)
TOP_LEVEL_KEYS = ("flux", "x0", "y0", "Mxx", "Myy", "Mxy", "sigma", "e1", "e2", "e1_corr", "e2_corr",
                  "R2", "sigma_e", "snr", "flag")
_OBSERVED = {"e1": "e1_observed", "e2": "e2_observed"}


def group_keys(estimator: Estimator, extra=()) -> tuple:
    """Variables of ``measurements/<name>`` for one image set (noiseless; ``<key>_noisy`` likewise).

    ``extra``: a plugin's non-standard outputs (:func:`~.estimators.plugin_keys`).
    """
    if estimator.builtin_name == "metacal":
        return ("e1", "e2", "flag", "R2", "sigma_e", "snr") + METACAL_KEYS[2:6]
    if estimator.builtin:
        moments = tuple(_OBSERVED.get(k, k) for k in MOMENT_KEYS)
        return ("e1", "e2", "flag", "R2", "sigma_e", "snr") + moments
    return ("e1", "e2", "flag") + tuple(k for k in PLUGIN_STANDARD_KEYS if k not in ("e1", "e2")) \
        + ("plugin_flag",) + tuple(extra)


def _as_group(estimator: Estimator, res: dict) -> dict:
    if not estimator.builtin:
        return res
    c1, c2 = corrected_keys(estimator.builtin_name)
    out = {"e1": res[c1], "e2": res[c2]}
    for k, v in res.items():
        if k not in (c1, c2):
            out[_OBSERVED.get(k, k)] = v
    return out


def measure_for_store(estimator: Estimator, images, psf, sky_variance, *, method="native", extra=(), seed=0,
                      galaxy_id=0, noiseless=None):
    """One estimator on a stack, as the store group's variables.

    Parameters
    ----------
    estimator : Estimator
    images : ndarray (..., ny, nx)
        Images in counts (all images of one galaxy: the numbers must not
        depend on which galaxies share a call).
    psf : ndarray (py, px) or (..., py, px)
        Their PSF (one, or one per image).
    sky_variance : float or ndarray
        Sky variance per pixel, counts^2.
    method : {"native", "galsim"}
        Backend of the built-ins.
    extra : tuple of str
        A plugin's extra keys that the group stores.
    seed, galaxy_id : int
        The run's seed and the galaxy's IDENT: the key of metacal's fixnoise fields (its
        ``seed`` option, where given, replaces the run's); the other estimators draw nothing.
    noiseless : bool array_like broadcastable to ``images.shape[:-2]``, optional
        The images without noise (a run's noiseless column), which metacal measures with
        zero sky variance (no fixnoise, ``sigma_e`` 0); the other estimators use
        ``sky_variance`` as given.

    Returns
    -------
    dict
        :func:`group_keys` -> arrays of shape ``images.shape[:-2]``.
    """
    from .api import _prepare, measure_arrays

    if estimator.builtin_name == "metacal":
        from .metacal import measure_metacal

        stack, lead, psfs, psf_index, sky, _, _ = _prepare(images, psf, sky_variance)
        options = dict(estimator.options)
        if options.get("seed") is None:
            options["seed"] = int(seed)
        mask = None if noiseless is None else np.broadcast_to(np.asarray(noiseless, bool), lead).reshape(-1)
        res = measure_metacal(stack, psfs, psf_index, sky, galaxy_id=int(galaxy_id), noiseless=mask, **options)
        return {k: v.reshape(lead) for k, v in _as_group(estimator, res).items()}
    if estimator.builtin:
        res = measure_arrays(images, psf, sky_variance=sky_variance, method=method, estimator=estimator)
        return _as_group(estimator, res)
    stack, lead, psfs, psf_index, sky, _, _ = _prepare(images, psf, sky_variance)
    res = run_plugin(estimator, stack, psfs[psf_index], sky, extra_keys=tuple(extra))
    return {k: res[k].reshape(lead) for k in group_keys(estimator, extra)}


def top_level_values(estimator: Estimator, group: dict) -> dict:
    """The top-level (:data:`TOP_LEVEL_KEYS`) variables from the first estimator's group values:
    ``e1_corr, e2_corr`` its estimate, ``e1, e2`` the observed distortions (NaN for a plugin)."""
    shape = np.shape(group["e1"])
    out = {}
    for k in TOP_LEVEL_KEYS:
        src = {"e1_corr": "e1", "e2_corr": "e2", "e1": "e1_observed", "e2": "e2_observed"}.get(k, k)
        if src in group:
            out[k] = group[src]
        else:
            out[k] = np.full(shape, np.nan)
    return out
