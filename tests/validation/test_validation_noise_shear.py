"""Tests of shera_dask.validation.noise_shear: the paper's section 8.5 statistic on a controlled example."""

import numpy as np
import pytest

from shera_dask import noise as N
from shera_dask.errors import InputError
from shera_dask.streams import rng_for
from shera_dask.validation import cosmos_noise_shear_test


def _sheared_gaussian(M, sigma, g1=0.0, flux=1.0):
    yy, xx = np.mgrid[:M, :M] - M // 2
    norm = np.sqrt(1 - g1 ** 2)
    im = np.exp(-(((1 - g1) * xx / norm) ** 2 + ((1 + g1) * yy / norm) ** 2) / (2 * sigma ** 2))
    return flux * im / im.sum()


def test_cosmos_noise_shear_statistic_sees_and_whitening_removes_coherent_noise():
    """Round galaxies + noise correlated along a +/-0.3 shear: a coherent shear shift is measured;
    topped up to white noise (with the exact power of the correlated fields) it is gone."""
    M, G, K, gam = 24, 12, 4, 0.3
    rng = np.random.default_rng(0)
    psf = _sheared_gaussian(M, 1.5)
    noiseless = [np.stack([_sheared_gaussian(M, np.hypot(s, 1.5), 0.0, 1000.0)] * 2)
                 for s in rng.uniform(2.0, 3.5, G)]
    # S/N ~20: at 15, galsim.hsm's iteration does not converge on 21 of the 408 whitened images
    # (the native backend, which flags exactly those since its convergence-rate check, too),
    # leaving 4 of 12 galaxies; at 20 all 12 are used and the raw shift is still 10.6 sigma
    amp = 2.5 * 1000 / (2 * np.pi * 4 * (2.5 ** 2 + 1.5 ** 2)) ** 0.5 / 20
    kern = {sg: np.fft.rfft2(np.fft.ifftshift(_sheared_gaussian(M, 1.2, sg * gam))) for sg in (1, -1)}
    power = {sg: np.abs(kern[sg]) ** 2 * M * M * amp ** 2 for sg in (1, -1)}   # exact (circulant)
    level = 1.001 * max(p.max() for p in power.values()) / M ** 2
    fields = {1: [], -1: []}
    white = {1: [], -1: []}
    for g in range(G):
        W = np.fft.rfft2(rng.standard_normal((K, 2, M, M)))   # the same input noise for both signs
        for sg in (1, -1):
            f = amp * np.fft.irfft2(kern[sg] * W, s=(M, M))
            top = np.stack([[N.whitening_noise(power[sg], level, rng_for(0, g, r, k)) for r in range(2)]
                            for k in range(K)])
            fields[sg].append(f)
            white[sg].append(f + top)
    raw = cosmos_noise_shear_test(noiseless, fields[1], psf, gamma_input=gam, noise_fields_opposite=fields[-1])
    wht = cosmos_noise_shear_test(noiseless, white[1], psf, gamma_input=gam, noise_fields_opposite=white[-1])
    assert raw["n_used"] >= G - 2 and wht["n_used"] >= G // 2
    assert raw["dgamma1_over_gamma"] > 5 * raw["dgamma1_over_gamma_err"]        # coherent, along +g1
    assert abs(raw["dgamma2_over_gamma"]) < 4 * raw["dgamma2_over_gamma_err"]
    for a in (1, 2):
        assert abs(wht[f"dgamma{a}_over_gamma"]) < 4 * wht[f"dgamma{a}_over_gamma_err"]
    with pytest.raises(InputError, match="must be"):
        cosmos_noise_shear_test(noiseless, [f[:, :1] for f in fields[1]], psf, gamma_input=gam)
