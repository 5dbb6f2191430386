"""What every estimator stores: the variables of the store group ``measurements/<name>``.

A group names its variables as the store's top level does: ``e1_corr, e2_corr`` the
estimator's PSF-corrected estimate (``g1_corr, g2_corr`` where it is a shear: KSB, or a
plugin of kind ``shear``; :func:`shera_dask.variables.estimate_keys`), ``e1, e2`` the observed adaptive-moment
distortions (built-ins), and ``flag`` the per-image bit field
(:data:`~shera_dask.measurement.flags.FLAGS`).  Built-ins add their adaptive moments,
``R2, sigma_e, snr``; metacal adds ``R2, sigma_e, snr`` and its response ``R11, R12, R21,
R22``; plugins add ``weight, sigma_e, R2, plugin_flag`` and whatever else they return.  The
top-level variables of a store (:data:`TOP_LEVEL_KEYS`) hold the first estimator's results.
Groups written before results revision 5 named the estimate ``e1, e2`` and the observed
distortions ``e1_observed, e2_observed``: :func:`shera_dask.store.open_measurement_group` renames
them on reading (:func:`shera_dask.variables.current_group_names`).
Pure functions of arrays: no I/O.
"""

from __future__ import annotations

import numpy as np

from ..variables import estimate_keys
from .api import measure_arrays, prepare_stack
from .estimators import PLUGIN_STANDARD_KEYS, Estimator, run_plugin
from .hsm import MOMENT_KEYS
from .metacal import METACAL_KEYS, measure_metacal

__all__ = ["TOP_LEVEL_KEYS", "group_keys", "measure_for_store", "top_level_values"]

#: the run store's top-level per-image variables (the first estimator's results)
TOP_LEVEL_KEYS = ("flux", "x0", "y0", "Mxx", "Myy", "Mxy", "sigma", "e1", "e2", "e1_corr", "e2_corr",
                  "R2", "sigma_e", "snr", "flag")


def group_keys(estimator: Estimator, extra=()) -> tuple:
    """Variables of ``measurements/<name>`` for one image set (noiseless; ``<key>_noisy`` likewise).

    ``extra``: a plugin's non-standard outputs (:func:`~.estimators.plugin_keys`).
    """
    estimate = estimate_keys(estimator.kind)
    if estimator.builtin_name == "metacal":
        return estimate + ("flag", "R2", "sigma_e", "snr") + METACAL_KEYS[2:6]
    if estimator.builtin:
        return estimate + ("flag", "R2", "sigma_e", "snr") + MOMENT_KEYS
    return estimate + ("flag",) + tuple(k for k in PLUGIN_STANDARD_KEYS if k not in ("e1", "e2")) \
        + ("plugin_flag",) + tuple(extra)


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
    if estimator.builtin_name == "metacal":
        stack, lead, psfs, psf_index, sky, _, _ = prepare_stack(images, psf, sky_variance)
        options = dict(estimator.options)
        if options.get("seed") is None:
            options["seed"] = int(seed)
        mask = None if noiseless is None else np.broadcast_to(np.asarray(noiseless, bool), lead).reshape(-1)
        res = measure_metacal(stack, psfs, psf_index, sky, galaxy_id=int(galaxy_id), noiseless=mask, **options)
        return {k: v.reshape(lead) for k, v in res.items()}
    if estimator.builtin:
        # measure()'s names are the group's (KSB's estimate is g1_corr, g2_corr)
        return measure_arrays(images, psf, sky_variance=sky_variance, method=method, estimator=estimator)
    stack, lead, psfs, psf_index, sky, _, _ = prepare_stack(images, psf, sky_variance)
    res = run_plugin(estimator, stack, psfs[psf_index], sky, extra_keys=tuple(extra))
    c1, c2 = estimate_keys(estimator.kind)
    res[c1], res[c2] = res.pop("e1"), res.pop("e2")
    return {k: res[k].reshape(lead) for k in group_keys(estimator, extra)}


def top_level_values(estimator: Estimator, group: dict) -> dict:
    """The top-level (:data:`TOP_LEVEL_KEYS`) variables from the first estimator's group values:
    ``e1_corr, e2_corr`` its estimate (a shear estimator's ``g1_corr, g2_corr``), ``e1, e2`` the
    observed distortions (NaN for a plugin and for metacal)."""
    c1, c2 = estimate_keys(estimator.kind)
    shape = np.shape(group[c1])
    out = {}
    for k in TOP_LEVEL_KEYS:
        src = {"e1_corr": c1, "e2_corr": c2}.get(k, k)
        out[k] = group[src] if src in group else np.full(shape, np.nan)
    return out
