"""What each store variable is: CF-style ``long_name``, ``units`` and ``description`` attributes.

The store writes these on every array it creates (:func:`attributes`), so that
``xarray.open_zarr(STORE)[name].attrs`` says what a variable is without the docs.
Per-image measurements take their units and words from
:data:`MEASUREMENT_VARIABLES` (also those of ``measure()``'s output), so that a measurement is
described once; a name with the suffix ``_noisy`` is that of its noiseless twin, measured on
the noisy realisations.  Units follow the UDUNITS spelling that CF uses
(``1`` for a dimensionless number, ``arcsec``, ``count``).
"""

from __future__ import annotations

__all__ = ["MEASUREMENT_VARIABLES", "STORE_VARIABLES", "attributes", "estimate_keys", "current_group_names"]

#: name -> (units, description) of every per-image measurement (those of measure() and of the store)
MEASUREMENT_VARIABLES = {
    "flux": ("counts", "adaptive-moment flux 2*sum(I w) (GalSim moments_amp of FindAdaptiveMom)"),
    "x0": ("pixel", "adaptive centroid x, 0-based array column (GalSim moments_centroid.x - 1)"),
    "y0": ("pixel", "adaptive centroid y, 0-based array row (GalSim moments_centroid.y - 1)"),
    "Mxx": ("pixel^2", "adaptive second moment xx"),
    "Myy": ("pixel^2", "adaptive second moment yy"),
    "Mxy": ("pixel^2", "adaptive second moment xy"),
    "sigma": ("pixel", "det(M)^(1/4)"),
    "e1": ("1", "observed distortion (Mxx-Myy)/(Mxx+Myy)"),
    "e2": ("1", "observed distortion 2 Mxy/(Mxx+Myy)"),
    "e1_corr": ("1", "PSF-corrected distortion e1 (GalSim corrected_e1)"),
    "e2_corr": ("1", "PSF-corrected distortion e2 (GalSim corrected_e2)"),
    "g1_corr": ("1", "KSB PSF-corrected shear estimate g1 (GalSim corrected_g1)"),
    "g2_corr": ("1", "KSB PSF-corrected shear estimate g2 (GalSim corrected_g2)"),
    "R2": ("1", "resolution factor (GalSim resolution_factor)"),
    "sigma_e": ("1", "per-component error of the corrected estimate beside it for white sky noise: "
                     "for distortions (REGAUSS, BJ, LINEAR) 2 x GalSim corrected_shape_err, for KSB's "
                     "shear GalSim corrected_shape_err itself"),
    "R11": ("1", "metacal response d e1 / d g1 (finite difference of the 1p and 1m images)"),
    "R12": ("1", "metacal response d e1 / d g2 (finite difference of the 2p and 2m images)"),
    "R21": ("1", "metacal response d e2 / d g1 (finite difference of the 1p and 1m images)"),
    "R22": ("1", "metacal response d e2 / d g2 (finite difference of the 2p and 2m images)"),
    "snr": ("1", "S/N of the adaptive amplitude, flux/(sigma sqrt(4 pi sky_variance)); inf if no noise"),
    "flag": ("bit field", "0 = all valid; bits in attrs flag_<name>"),
}

#: what a ``weight`` is inside a ``measurements/<name>`` group (at the top level: the catalogue's)
GROUP_WEIGHT = ("estimator weight", "1", "the plugin's own per-image weight")
#: name -> (long_name, units, description) of the store's variables that are not per-image measurements
STORE_VARIABLES = {
    "noiseless": ("noiseless image", "count",
                  "the galaxy sheared, rotated, reconvolved to the target PSF and sampled on the target grid"),
    "noisy": ("noisy image", "count", "the noiseless image plus one noise realisation"),
    "band_limit_excess": ("band-limit excess", "1",
                          "bound on the largest pixel error from the HST PSF's band limit, over the flux"),
    "noise_gain": ("noise gain", "1", "max |G_target / G_HST| over the sampled frequencies"),
    "edge_ratio": ("edge ratio", "1", "largest |pixel| on the output stamp's edge over its peak"),
    "propagated_noise_variance": ("propagated COSMOS noise variance", "count2",
                                  "mean per-pixel variance of the input (COSMOS) noise through the kernel"),
    "propagated_noise_power_max": ("whitening floor", "count2",
                                   "the least white per-pixel variance the propagated noise can be whitened to"),
    "symmetrized_noise_variance": ("symmetrized noise variance", "count2",
                                   "per-pixel variance of the N-fold symmetrized propagated noise"),
    "target_psf": ("target PSF image", "1",
                   "the galaxy's target PSF on the output grid, pixel included, sum 1"),
    "psf_fwhm": ("target PSF FWHM", "arcsec", "2 sqrt(2 ln 2) psf_sigma x pixel scale"),
    "psf_e1": ("target PSF distortion e1", "1", "adaptive-moment distortion of target_psf, on the sky"),
    "psf_e2": ("target PSF distortion e2", "1", "adaptive-moment distortion of target_psf, on the sky"),
    "psf_sigma": ("target PSF size", "pixel", "det(M)^(1/4) of target_psf's adaptive moments"),
    "sky_variance": ("sky variance", "count2",
                     "background variance per pixel of the galaxy's noise and of its measurement (0: no noise)"),
    "wcs_jacobian": ("local WCS Jacobian", "arcsec/pixel", "[[dudx, dudy], [dvdx, dvdy]] of the galaxy's pixels"),
    "position_x": ("position x on the PSF model's chip", "pixel", "in the PSF model's own coordinates"),
    "position_y": ("position y on the PSF model's chip", "pixel", "in the PSF model's own coordinates"),
    "r_half": ("half-light radius", "pixel", "of the input HST stamp, in its pixels"),
    "counts": ("total output counts", "count", "the galaxy's flux on the output grid"),
    "ideal_size": ("ideal stamp size", "pixel", "the stamp side the galaxy needs (paper section 4.1 rule)"),
    "galaxy_flag": ("galaxy flag", "1", "bit field, bits in the root attribute galaxy_flag_bits; 0 = fine"),
    "completed": ("completed", "1", "the galaxy's batch wrote all its chunks (written last)"),
    "mag": ("magnitude", "1", "catalogue F814W magnitude (AB)"),
    "weight": ("catalogue weight", "1", "w_COSMOS, the catalogue's weight of the galaxy"),
    "noise_variance": ("COSMOS noise variance", "count2", "per-pixel variance of the input stamp's noise"),
    "sersic_n": ("Sersic index", "1", "from the catalogue's parametric fits (NaN without a viable fit)"),
    "plugin_flag": ("plugin flag", "1", "the plugin's own flag value, unchanged"),
}

_MEASUREMENT_LONG_NAMES = {
    "flux": "adaptive-moment flux", "x0": "centroid x", "y0": "centroid y", "Mxx": "second moment xx",
    "Myy": "second moment yy", "Mxy": "second moment xy", "sigma": "size", "e1": "observed distortion e1",
    "e2": "observed distortion e2", "e1_corr": "PSF-corrected e1", "e2_corr": "PSF-corrected e2",
    "g1_corr": "PSF-corrected shear g1", "g2_corr": "PSF-corrected shear g2", "R2": "resolution factor",
    "sigma_e": "shape error", "snr": "signal-to-noise ratio", "flag": "measurement flag",
    "R11": "metacal response R11", "R12": "metacal response R12", "R21": "metacal response R21",
    "R22": "metacal response R22",
}
_UNITS = {"pixel^2": "pixel2", "counts": "count", "bit field": "1"}


def attributes(name: str, *, in_group: bool = False) -> dict:
    """``{"long_name", "units", "description"}`` of store variable ``name`` (``{}`` if unknown).

    Parameters
    ----------
    name : str
        A store variable, top level or of a ``measurements/<name>`` group; a ``_noisy``
        suffix gives its noiseless twin's attributes, said of the noisy realisations.
    in_group : bool
        ``name`` is a variable of a ``measurements/<name>`` group (where ``weight`` is the estimator's).

    Returns
    -------
    dict of str
    """
    base, noisy = (name[:-6], True) if name.endswith("_noisy") and name not in STORE_VARIABLES else (name, False)
    if in_group and base == "weight":
        long_name, units, description = GROUP_WEIGHT
    elif base in STORE_VARIABLES:
        long_name, units, description = STORE_VARIABLES[base]
    elif base in MEASUREMENT_VARIABLES:
        units, description = MEASUREMENT_VARIABLES[base]
        units = _UNITS.get(units, units)
        long_name = _MEASUREMENT_LONG_NAMES.get(base, base)
    else:
        return {}
    if noisy:
        long_name, description = f"{long_name} (noisy)", f"{description}; of each noisy realisation"
    return {"long_name": long_name, "units": units, "description": description}


def estimate_keys(kind: str) -> tuple[str, str]:
    """Names of an estimator's estimate in its group: ``("g1_corr", "g2_corr")`` for kind ``shear``,
    else ``("e1_corr", "e2_corr")`` (distortions, metacal)."""
    return ("g1_corr", "g2_corr") if kind == "shear" else ("e1_corr", "e2_corr")


def current_group_names(names, kind: str) -> dict:
    """``{stored name: current name}`` for the variables of a group written before results revision 5.

    Such a group has ``e1, e2`` (its estimate) and, for built-ins, ``e1_observed, e2_observed``;
    a current group has the estimate under :func:`estimate_keys` and is returned unchanged (``{}``).
    ``names`` are the group's variable names (``_noisy`` twins included).
    """
    c1, c2 = estimate_keys(kind)
    if c1 in names or "e1" not in names:
        return {}
    rename = {"e1": c1, "e2": c2, "e1_observed": "e1", "e2_observed": "e2"}
    out = {}
    for name in names:
        base, suffix = (name[:-6], "_noisy") if name.endswith("_noisy") else (name, "")
        if base in rename:
            out[name] = rename[base] + suffix
    return out
