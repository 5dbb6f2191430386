"""Target PSFs: analytic transforms against GalSim's, stamps' exact DTFT, images, configuration."""

import numpy as np
import pytest

from shera_dask import psf as P
from shera_dask.errors import ConfigError, InputError

from extras import require

galsim = require("galsim")


@pytest.mark.parametrize("make, reference", [
    (lambda: P.GaussianPSF(0.9, 0.2), lambda: galsim.Gaussian(fwhm=0.9)),
    (lambda: P.KolmogorovPSF(0.7, 0.2), lambda: galsim.Kolmogorov(fwhm=0.7)),
    (lambda: P.KolmogorovPSF(1.2, 0.396), lambda: galsim.Kolmogorov(fwhm=1.2)),
    (lambda: P.MoffatPSF(1.0, 0.25, beta=3.5), lambda: galsim.Moffat(beta=3.5, fwhm=1.0)),
    (lambda: P.MoffatPSF(0.8, 0.2, beta=2.5), lambda: galsim.Moffat(beta=2.5, fwhm=0.8)),
])
def test_analytic_transforms_match_galsim(make, reference):
    ours, ref = make(), galsim.Convolve(reference(), galsim.Pixel(make().scale))
    rng = np.random.default_rng(0)
    kx, ky = rng.uniform(-15, 15, (2, 200))
    theirs = np.array([ref.kValue(a, b) for a, b in zip(kx, ky)])
    np.testing.assert_allclose(ours.fourier(kx, ky), theirs, rtol=1e-7, atol=1e-10)
    assert ours.fourier(0.0, 0.0) == pytest.approx(1.0, abs=1e-15)


def test_stamp_transform_is_its_exact_dtft():
    rng = np.random.default_rng(1)
    arr = rng.uniform(0, 1, (15, 12))
    psf = P.StampPSF(arr, 0.3)
    kx, ky = rng.uniform(-10, 10, (2, 50))
    ys, xs = np.indices(arr.shape)
    direct = np.array([(arr / arr.sum() * np.exp(-1j * 0.3 * (a * (xs - 6) + b * (ys - 7)))).sum()
                       for a, b in zip(kx, ky)])
    np.testing.assert_allclose(psf.fourier(kx, ky), direct, atol=1e-9)
    kxg, kyg = P.output_frequencies(9, 0.3)
    np.testing.assert_allclose(psf.fourier_grid(9), psf.fourier(kxg, kyg), atol=1e-9)


def test_stamp_soft_bias_and_integer_wraparound():
    raw = np.full((5, 5), 1000, np.uint16)
    raw[2, 2] = 1900
    raw[0, 0] = 990  # below the bias: must become negative, not wrap to ~65000
    psf = P.StampPSF(raw, 0.396, bias=1000)
    assert psf.array[0, 0] < 0 and psf.original_sum == pytest.approx(900 - 10)


def test_images_are_centred_normalised_and_round_trip():
    g = P.GaussianPSF(1.0, 0.2)
    img = g.image(31)
    assert img.sum() == pytest.approx(1.0) and np.unravel_index(img.argmax(), img.shape) == (15, 15)
    np.testing.assert_allclose(img, img[::-1, ::-1], atol=1e-15)
    again = P.StampPSF(img, 0.2)
    np.testing.assert_allclose(again.image(31), img)
    assert again.fwhm == pytest.approx(np.hypot(1.0, 0.2 / np.sqrt(6) * 2.3548), rel=0.02)


def test_aliases_of_an_undersampled_analytic_psf():
    sampled = P.KolmogorovPSF(0.6, 0.396)
    gt, offsets = sampled.aliased_fourier_grid(15)
    assert len(offsets) > 1 and np.array_equal(offsets[0], [0.0, 0.0])
    # the sum over aliases is the transform of the sampled PSF: its inverse FFT is the point-sampled profile
    ref = galsim.Convolve(galsim.Kolmogorov(fwhm=0.6), galsim.Pixel(0.396))
    # image() samples the profile on its periodic 15-pixel grid: GalSim's transform, folded the same way
    from galsim_truth import periodic_truth

    truth = periodic_truth(ref, 15, 0.396, rings=4)
    np.testing.assert_allclose(sampled.image(15), truth / truth.sum(), atol=1e-9 * truth.max() / truth.sum())
    wide = P.KolmogorovPSF(1.2, 0.2)
    assert len(wide.aliased_fourier_grid(15)[1]) == 9  # only the first ring has power


@pytest.mark.parametrize("spec, message", [
    ({"kind": "gaussian", "fwhm": 1.0}, "scale"),
    ({"kind": "airy", "fwhm": 1.0, "scale": 0.2}, "unknown kind"),
    ({"kind": "kolmogorov", "scale": 0.2}, "fwhm"),
    ({"kind": "gaussian", "fwhm": -1.0, "scale": 0.2}, "positive"),
    ({"kind": "gaussian", "fwhm": 1.0, "scale": 0.2, "beta": 3}, "unknown keys"),
    ({"kind": "stamp", "scale": 0.2}, "path"),
])
def test_config_errors_are_specific(spec, message):
    with pytest.raises(ConfigError, match=message):
        P.target_psf_from_config(spec)


def test_config_builds_stamp_and_analytic_psfs():
    from shera_dask.catalog import bundled_path

    path = bundled_path("shera/147246.0_150.416558_1.998697.sdsspsf.fits")
    stamp = P.target_psf_from_config({"kind": "stamp", "path": f"{path}:0", "scale": 0.396, "bias": 1000})
    assert isinstance(stamp, P.StampPSF) and stamp.array.shape == (51, 51)
    assert 1.0 < stamp.fwhm < 1.6  # SDSS i-band seeing at this position
    bundled = P.target_psf_from_config({"kind": "stamp", "path": "bundled:" + str(path.relative_to(bundled_path())),
                                        "scale": 0.396, "bias": 1000})
    np.testing.assert_array_equal(bundled.array, stamp.array)
    kol = P.target_psf_from_config({"kind": "kolmogorov", "fwhm": 0.7, "scale": 0.2})
    assert isinstance(kol, P.KolmogorovPSF) and kol.describe() == {"kind": "kolmogorov", "fwhm": 0.7, "scale": 0.2}


def test_bad_psf_stamps():
    with pytest.raises(InputError, match="positive total"):
        P.StampPSF(np.zeros((5, 5)), 0.2)
    with pytest.raises(InputError, match="non-finite"):
        P.StampPSF(np.array([[1.0, np.inf]]), 0.2)
    with pytest.raises(InputError, match="beta"):
        P.MoffatPSF(1.0, 0.2, beta=1.0)
