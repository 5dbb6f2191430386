"""Shear calibration from the measurement Dataset (paper section 9).

The measurement Dataset (``docs/interfaces.md``, "Store layout") holds, for every galaxy, shear
set and rotation, the PSF-corrected distortions ``e1_corr, e2_corr`` and the diagnostics the
selection needs.  This package turns it into what the paper reports.

Conventions: distortions ``e = (Mxx - Myy, 2 Mxy) / (Mxx + Myy)`` are handled as complex numbers
``e1 + i e2``; reduced shears likewise ``g1 + i g2`` (GalSim sign convention); a
counter-clockwise rotation by theta of the intrinsic galaxy multiplies its distortion by
``exp(2 i theta)`` (90 degrees: ``e -> -e``).  The numerical core works on numpy arrays; the
xarray layer only selects the (small) measurement variables from a possibly Dask-backed store
and loads them, so opening a store with images never reads the pixels.

Modules
-------
selection
    Selection cuts (:class:`Cuts`, :func:`selection_mask`, sections 9.1 / 9.3), the estimate
    kinds, the paper's ``sigma_gamma``, the Dataset checks and loaders.
ensemble
    The exact shear transformation of distortions (Bernstein & Jarvis 2002, eq. 2-13), weights
    (``E:weightfunc``), e_rms (``E:erms-nonoise`` / ``E:erms-noisy``), the responsivity, the pair
    estimator ``E:shearest`` and the linear fit ``gamma_hat - gamma = m gamma + c``.
metacal
    The response-calibrated ensemble estimate ``g_hat = <R>^-1 <e>`` (Sheldon & Huff 2017).
weighting
    The fit's inputs: arrays from the Dataset, self-consistent weights and e_rms.
leakage
    PSF leakage: per-galaxy target-PSF distortions and the regression on them.
estimator
    The estimator on per-galaxy sums, for the point estimate, bootstrap resamples and bins.
bins
    ``fit --by``: bin specifications and per-galaxy bin values.
fit
    :func:`fit_shear_bias` (``E:calibbias``) with bootstrap errors and the bias budget; the
    result's JSON form (:func:`shear_bias_dict`, :func:`result_json`).
per_galaxy
    Per-galaxy shears from the original/rotated pair, solved exactly (section 9.2).
trends
    Binned trends: bias against R2, |e|, Sersic n and the PSF distortion, e_rms against magnitude.
words
    The selection, cut counts and sample size in words for the CLI and the run summary.
"""

from .bins import BIN_VARIABLES, galaxy_bin_values, parse_bins
from .ensemble import (
                       distortion_of_shear,
                       ensemble_shear,
                       linear_fit,
                       pair_weights,
                       responsivity,
                       rms_distortion,
                       rotated_distortion,
                       sheared_distortion,
                       unsheared_estimates,
                       unsheared_noise_factor,
)
from .fit import (
                       EXTRA_KEYS,
                       LEAKAGE_KEYS,
                       RESULT_KEYS,
                       SELECTION_CHOICES,
                       fit_shear_bias,
                       result_json,
                       shear_bias_dict,
                       sigma_e_scatter_ratio,
)
from .leakage import PSF_E_CONSTANT, PSF_E_VARS
from .metacal import inverse_2x2, metacal_ensemble_shear, unsheared_metacal
from .per_galaxy import per_galaxy_bias, per_galaxy_shears, solve_pair_shears
from .selection import (
                       ESTIMATE_KINDS,
                       RESPONSE_VARS,
                       Cuts,
                       estimate_kind,
                       rotation_pair_problem,
                       selection_mask,
                       sigma_gamma,
)
from .trends import (
                       additive_bias_vs_psf,
                       binned_statistics,
                       erms_vs_magnitude,
                       shear_bias_trends,
)
from .weighting import ERMS_SHEAR_CHOICES, WEIGHT_CHOICES
from .words import (
                       MIN_CALIBRATION_GALAXIES,
                       cut_counts,
                       cut_counts_in_words,
                       describe_cuts,
                       sample_size_note,
                       selection_in_words,
)

__all__ = [
    # selection
    "Cuts", "selection_mask", "estimate_kind", "sigma_gamma", "rotation_pair_problem", "ESTIMATE_KINDS",
    "RESPONSE_VARS",
    # ensemble
    "sheared_distortion", "distortion_of_shear", "rotated_distortion", "pair_weights", "rms_distortion",
    "responsivity", "ensemble_shear", "linear_fit", "unsheared_estimates", "unsheared_noise_factor",
    # metacal
    "metacal_ensemble_shear", "unsheared_metacal", "inverse_2x2",
    # weighting, leakage, bins
    "WEIGHT_CHOICES", "ERMS_SHEAR_CHOICES", "PSF_E_VARS", "PSF_E_CONSTANT", "BIN_VARIABLES", "parse_bins",
    "galaxy_bin_values",
    # fit
    "fit_shear_bias", "sigma_e_scatter_ratio", "shear_bias_dict", "result_json", "RESULT_KEYS", "LEAKAGE_KEYS",
    "EXTRA_KEYS", "SELECTION_CHOICES",
    # per_galaxy, trends
    "solve_pair_shears", "per_galaxy_shears", "per_galaxy_bias", "binned_statistics", "shear_bias_trends",
    "additive_bias_vs_psf", "erms_vs_magnitude",
    # words
    "describe_cuts", "selection_in_words", "cut_counts", "cut_counts_in_words", "sample_size_note",
    "MIN_CALIBRATION_GALAXIES",
]
