"""Fits in bins of a galaxy quantity (``fit --by``): the bin specification and the per-galaxy values.

:data:`BIN_VARIABLES`, :func:`parse_bins` (``"snr:5"``, ``"mag:20,22,24"``),
:func:`galaxy_bin_values`, :func:`bin_edges`.
"""

from __future__ import annotations

import warnings

import numpy as np

from ..errors import DataError, InputError
from .selection import as_gsrn, loaded_variables

#: galaxy quantities ``fit --by`` bins in: the median S/N of the fit's images, the mean resolution
#: R2 of the fit's images, the catalogue magnitude
BIN_VARIABLES = ("snr", "r2", "mag")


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
    v = as_gsrn(loaded_variables(ds, [name])[name], noisy).astype(float)            # (G, S, R, N)
    v = np.where(sel[:, :, None, :] & np.isfinite(v), v, np.nan)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)       # galaxies without images: NaN
        flat = v.reshape(v.shape[0], -1)
        out = np.nanmedian(flat, axis=1) if variable == "snr" else np.nanmean(flat, axis=1)
    return out


def bin_edges(values, bins) -> np.ndarray:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        raise DataError("no selected galaxy has a finite value of the bin variable")
    if np.ndim(bins) == 0:  # equal numbers of galaxies per bin
        edges = np.quantile(finite, np.linspace(0.0, 1.0, int(bins) + 1))
        edges[-1] = np.nextafter(edges[-1], np.inf)
        return edges
    return np.asarray(bins, float)
