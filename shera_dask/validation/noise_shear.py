"""Section 8.5: the shear carried by sheared COSMOS noise, on a validation catalogue."""

from __future__ import annotations

import warnings

from ..noise import cosmos_noise_shear_validation
from .galaxies import as_catalog

__all__ = ["cosmos_noise_test"]


def cosmos_noise_test(catalog="bundled", *, gamma_input=0.1, realizations=4, seed=0, target=None):
    """Section 8.5 (via :func:`shera_dask.noise.cosmos_noise_shear_validation`)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # PSF renormalisation notes of the catalogue
        return cosmos_noise_shear_validation(as_catalog(catalog), target, gamma_input=gamma_input,
                                             realizations=realizations, seed=seed)
