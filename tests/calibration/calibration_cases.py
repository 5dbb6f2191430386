"""Shared cases of the calibration tests: the injected bias, random shapes, leaky synthetic Datasets."""

import numpy as np

from shera_dask.testing import synthetic_measurements

#: the multiplicative and additive bias injected into the synthetic measurements
M_TRUE, C_TRUE = -0.02, 3e-4
#: the PSF leakage injected into the leaky Datasets
ALPHA_TRUE = (0.08, -0.05)
#: per-galaxy target-PSF distortions: a few per cent around a non-zero mean, so that the
#: leakage's mean (alpha <e_PSF> ~ 1e-3) is many c errors away from c
PSF_E = dict(psf_e=0.03, psf_e_mean=(0.02, -0.01))


def random_shapes(rng, n, emax=0.95):
    """``n`` complex distortions uniform in the disc ``|e| < emax``."""
    return np.sqrt(rng.uniform(0, emax ** 2, n)) * np.exp(1j * rng.uniform(0, 2 * np.pi, n))


def leaky(n, alpha, seed, **kw):
    """Synthetic measurements with the bias M_TRUE, C_TRUE and the PSF leakage ``alpha`` (per-galaxy PSFs)."""
    return synthetic_measurements(n, m=(M_TRUE, M_TRUE), c=(C_TRUE, C_TRUE), alpha=alpha, seed=seed,
                                  **PSF_E, **kw)
