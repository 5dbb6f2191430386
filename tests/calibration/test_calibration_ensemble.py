"""shera_dask.calibration.ensemble: the exact shear transformation, the linear fit, the noise-subtracted e_rms."""

import numpy as np
import pytest

from shera_dask import calibration as cal
from shera_dask.calibration import weighting
from shera_dask.config import default_shears
from shera_dask.errors import InputError

from calibration_cases import random_shapes
from paper_calibration import moment_distortion as _moment_distortion


def test_sheared_distortion_equals_moment_matrix_shear():
    rng = np.random.default_rng(1)
    e = random_shapes(rng, 2000)
    g = random_shapes(rng, 2000, emax=0.4)
    got = cal.sheared_distortion(e, g)
    assert np.abs(got - _moment_distortion(e, g)).max() < 1e-13
    # positive g1 stretches along x: a round galaxy gets e1 = 2g/(1+g^2) > 0
    assert cal.sheared_distortion(0, 0.05) == pytest.approx(2 * 0.05 / (1 + 0.05 ** 2), abs=1e-15)
    # zero shear is the identity; the inverse shear undoes a shear
    assert np.abs(cal.sheared_distortion(e, 0) - e).max() == 0
    assert np.abs(cal.sheared_distortion(got, -g) - e).max() < 1e-13
    # a 90-degree rotation flips the distortion
    assert np.abs(cal.rotated_distortion(e, 90) + e).max() < 1e-15


def test_linear_and_quadratic_fit_are_exact():
    g = np.asarray(default_shears())[:, 0]
    m, c, q = -0.03, 2e-4, 0.7
    assert cal.linear_fit(g, g + m * g + c) == pytest.approx([m, c], abs=1e-14)
    assert cal.linear_fit(g, g + m * g + c + q * g ** 2, quadratic=True) == pytest.approx([m, c, q], abs=1e-11)
    with pytest.raises(InputError):
        cal.linear_fit(np.full(5, 0.01), np.zeros(5))


def test_noise_subtracted_erms_is_unbiased(noisy_ds):
    e1, e2, sig, w_cosmos, mask, _ = weighting.calibration_arrays(noisy_ds, True, cal.Cuts.noisy())
    t1 = np.broadcast_to(noisy_ds["e1_corr"].values[..., None], e1.shape)
    t2 = np.broadcast_to(noisy_ds["e2_corr"].values[..., None], e2.shape)
    w = cal.pair_weights(w_cosmos, sig, 0.3)
    truth = cal.rms_distortion(t1, t2, w, mask) ** 2
    sub = cal.rms_distortion(e1, e2, w, mask, sig) ** 2
    raw = cal.rms_distortion(e1, e2, w, mask) ** 2
    # per image: (e+n)^2 - 2 s^2 - e^2 = 2 e.n + |n|^2 - 2 s^2, variance 4|e|^2 s^2 + 4 s^4
    wi = np.where(mask, w, 0)[:, :, None, :] * np.ones(e1.shape)
    var = 4 * (t1 ** 2 + t2 ** 2) * sig ** 2 + 4 * sig ** 4
    sd = 0.5 * np.sqrt(np.sum(wi ** 2 * var)) / wi.sum()
    assert abs(sub - truth) < 3 * sd, (sub, truth, sd)
    assert raw - truth > 20 * sd  # without the subtraction the noise inflates e_rms
