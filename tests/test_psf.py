"""Target PSFs: analytic transforms against GalSim's, stamps' exact DTFT, images, configuration."""

import numpy as np
import pytest
from extras import require

from shera_dask import psf as P
from shera_dask.config import target_psf_from_config
from shera_dask.errors import ConfigError, InputError
from shera_dask.fourier import output_frequencies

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
    kxg, kyg = output_frequencies(9, 0.3)
    np.testing.assert_allclose(psf.fourier_grid(9), psf.fourier(kxg, kyg), atol=1e-9)


@pytest.mark.parametrize("make", [lambda: P.StampPSF(np.outer([1.0, 3.0, 1.0], [1.0, 2.0, 1.0]), 0.3),
                                  lambda: P.KolmogorovPSF(0.7, 0.2)])
def test_a_grid_transform_can_be_released_from_the_psf_cache(make):
    psf = make()
    assert not psf.holds_grid(11)
    first = psf.aliased_fourier_grid(11)[0]
    assert psf.holds_grid(11) and not psf.holds_grid(13)
    psf.aliased_fourier_grid(13)
    psf.release_grid(11)
    assert not psf.holds_grid(11) and psf.holds_grid(13)
    psf.release_grid(11)  # not there: nothing to do
    np.testing.assert_array_equal(psf.aliased_fourier_grid(11)[0], first)  # recomputed, the same


def test_a_psf_without_a_cache_holds_no_grid():
    class Unit(P.TargetPSF):
        scale = 1.0

        def fourier(self, kx, ky):
            return np.ones(np.broadcast(np.asarray(kx), np.asarray(ky)).shape, complex)

    unit = Unit()
    assert not unit.holds_grid(5)
    unit.release_grid(5)
    assert unit.image(5)[2, 2] == pytest.approx(1.0)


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
    ({"kind": "gaussian", "fwhm": 1.0, "scale": 0.2, "beta": 3}, "unknown key 'beta'"),
    ({"kind": "kolmogorov", "fhwm": 1.0, "scale": 0.2}, r"unknown key 'fhwm' \(did you mean 'fwhm'\?\)"),
    ({"fhwm": 1.0}, r"unknown key 'fhwm' \(did you mean 'fwhm'\?\)"),   # before the missing kind and scale
    ({"kind": "stamp", "scale": 0.2, "pth": "x.fits"}, r"unknown key 'pth' \(did you mean 'path'\?\)"),
    ({"kind": "stamp", "scale": 0.2}, "path"),
])
def test_config_errors_are_specific(spec, message):
    with pytest.raises(ConfigError, match=message):
        target_psf_from_config(spec)


def test_config_builds_stamp_and_analytic_psfs():
    from shera_dask.catalog import bundled_path

    path = bundled_path("shera/147246.0_150.416558_1.998697.sdsspsf.fits")
    stamp = target_psf_from_config({"kind": "stamp", "path": f"{path}:0", "scale": 0.396, "bias": 1000})
    assert isinstance(stamp, P.StampPSF) and stamp.array.shape == (51, 51)
    assert 1.0 < stamp.fwhm < 1.6  # SDSS i-band seeing at this position
    bundled = target_psf_from_config({"kind": "stamp", "path": "bundled:" + str(path.relative_to(bundled_path())),
                                        "scale": 0.396, "bias": 1000})
    np.testing.assert_array_equal(bundled.array, stamp.array)
    kol = target_psf_from_config({"kind": "kolmogorov", "fwhm": 0.7, "scale": 0.2})
    assert isinstance(kol, P.KolmogorovPSF) and kol.describe() == {"kind": "kolmogorov", "fwhm": 0.7, "scale": 0.2}


def test_bad_psf_stamps():
    with pytest.raises(InputError, match="positive total"):
        P.StampPSF(np.zeros((5, 5)), 0.2)
    with pytest.raises(InputError, match="non-finite"):
        P.StampPSF(np.array([[1.0, np.inf]]), 0.2)
    with pytest.raises(InputError, match="beta"):
        P.MoffatPSF(1.0, 0.2, beta=1.0)


SHEARED = [
    (lambda: P.MoffatPSF(0.7, 0.2, beta=3, g1=0.03, g2=-0.02),
     lambda: galsim.Moffat(beta=3, fwhm=0.7).shear(g1=0.03, g2=-0.02)),
    (lambda: P.KolmogorovPSF(0.6, 0.2, g1=-0.05, g2=0.04), lambda: galsim.Kolmogorov(fwhm=0.6).shear(g1=-0.05, g2=0.04)),
    (lambda: P.GaussianPSF(0.8, 0.2, g1=0.1, g2=0.05), lambda: galsim.Gaussian(fwhm=0.8).shear(g1=0.1, g2=0.05)),
]


@pytest.mark.parametrize("make, reference", SHEARED)
def test_sheared_transforms_and_images_match_galsim(make, reference):
    # GalSim's drawKImage sets the transform to 0 beyond its maxk: push that beyond the folded grid
    precise = galsim.GSParams(kvalue_accuracy=1e-14, maxk_threshold=1e-14)
    ours, ref = make(), galsim.Convolve(reference(), galsim.Pixel(0.2), gsparams=precise)
    rng = np.random.default_rng(2)
    kx, ky = rng.uniform(-15, 15, (2, 200))
    theirs = np.array([ref.kValue(a, b) for a, b in zip(kx, ky)])
    np.testing.assert_allclose(ours.fourier(kx, ky), theirs, rtol=1e-7, atol=1e-10)
    from galsim_truth import periodic_truth

    truth = periodic_truth(ref, 31, 0.2, rings=4)
    np.testing.assert_allclose(ours.image(31), truth / truth.sum(), atol=1e-9 * truth.max() / truth.sum())


@pytest.mark.parametrize("make, reference", SHEARED)
def test_sheared_psf_adaptive_moments_match_galsim_drawing(make, reference):
    ours = make()
    img = ours.image(65)
    drawn = reference().drawImage(nx=65, ny=65, scale=0.2).array  # pixel included (method 'auto')
    mine = galsim.hsm.FindAdaptiveMom(galsim.Image(img)).observed_shape
    theirs = galsim.hsm.FindAdaptiveMom(galsim.Image(drawn / drawn.sum())).observed_shape
    assert mine.e1 == pytest.approx(theirs.e1, abs=1e-5) and mine.e2 == pytest.approx(theirs.e2, abs=1e-5)
    # the distortion of a sheared round profile is 2 g / (1 + |g|^2), diluted a little by the round pixel
    g2sum = ours.g1 ** 2 + ours.g2 ** 2
    for e, g in ((mine.e1, ours.g1), (mine.e2, ours.g2)):
        assert 0.9 * abs(2 * g / (1 + g2sum)) < abs(e) < abs(2 * g / (1 + g2sum)) and np.sign(e) == np.sign(g)


def test_positive_g1_stretches_along_x():
    img = P.GaussianPSF(0.8, 0.2, g1=0.2).image(31)
    assert img[15, 18] > img[18, 15] and np.allclose(img, img[::-1, ::-1])
    assert P.GaussianPSF(0.8, 0.2).fourier(3.0, 0.0) == pytest.approx(P.GaussianPSF(0.8, 0.2).fourier(0.0, 3.0))


def test_sheared_config_and_description():
    spec = {"kind": "moffat", "fwhm": 0.7, "beta": 3, "g1": 0.03, "g2": -0.02, "scale": 0.2}
    psf = target_psf_from_config(spec)
    assert isinstance(psf, P.MoffatPSF) and (psf.beta, psf.g1, psf.g2) == (3.0, 0.03, -0.02)
    assert psf.describe() == {"kind": "moffat", "fwhm": 0.7, "scale": 0.2, "g1": 0.03, "g2": -0.02, "beta": 3.0}
    again = target_psf_from_config(psf.describe())
    np.testing.assert_array_equal(again.image(21), psf.image(21))
    with pytest.raises(ConfigError, match=r"\|g\| < 1"):
        target_psf_from_config({**spec, "g1": 0.9, "g2": 0.5})
    with pytest.raises(ConfigError, match="'g1' must be a number"):
        target_psf_from_config({**spec, "g1": "x"})


@pytest.mark.parametrize("text, expected", [
    ("moffat:0.7:beta=3:g1=0.03:g2=-0.02", ("moffat", 0.7, 3.0, 0.03, -0.02)),
    ("moffat:0.7:3", ("moffat", 0.7, 3.0, 0.0, 0.0)),
    ("moffat:0.7", ("moffat", 0.7, 3.5, 0.0, 0.0)),
    ("kolmogorov:0.6:g2=0.01", ("kolmogorov", 0.6, None, 0.0, 0.01)),
    ("Gaussian:0.9", ("gaussian", 0.9, None, 0.0, 0.0)),
])
def test_command_line_form(text, expected):
    psf = P.analytic_psf_from_string(text, 0.2)
    kind, fwhm, beta, g1, g2 = expected
    assert (psf.kind, psf.fwhm, getattr(psf, "beta", None), psf.g1, psf.g2, psf.scale) == (kind, fwhm, beta, g1, g2, 0.2)


@pytest.mark.parametrize("text, message", [
    ("moffat", "give the FWHM"),
    ("kolmogorov:0.6:beta=3", "unknown or repeated key"),
    ("moffat:0.7:g1=0.1:g1=0.2", "unknown or repeated key"),
    ("moffat:0.7:3:beta=3", "beta given twice"),
    ("gaussian:0.7:0.1", "unexpected item"),
    ("moffat:0.7:g1=x", "not a number"),
])
def test_command_line_form_errors(text, message):
    with pytest.raises(InputError, match=message):
        P.analytic_psf_from_string(text, 0.2)
    assert P.analytic_psf_from_string("psf.fits:1", 0.2) is None


@pytest.mark.parametrize("sampling", [0.5, 1.0 / 3.0, 0.7, 1.25])
@pytest.mark.parametrize("size", [40, 41, 61])
def test_super_sampled_stamp_transform_is_the_band_limited_dtft(sampling, size):
    """StampPSF(sampling != 1): at each target-grid frequency and alias k + 2 pi m / scale, the samples' DTFT
    at spacing h = sampling * scale, weighted 1 inside |kx h|, |ky h| < pi, 1/2 on the edge, 0 outside --
    written out from the definition here (the FFT shortcut for 1/sampling integer must give the same)."""
    rng = np.random.default_rng(int(size * 7 + 100 * sampling))
    arr = rng.uniform(0.0, 1.0, (23, 19)) + 2.0
    psf = P.StampPSF(arr, 0.2, sampling=sampling)
    gt, offsets = psf.aliased_fourier_grid(size)
    assert np.array_equal(offsets[0], [0.0, 0.0]) and gt.shape[1:] == (size, size // 2 + 1)
    h = sampling * 0.2
    ys, xs = np.indices(arr.shape)
    xs, ys = xs - arr.shape[1] // 2, ys - arr.shape[0] // 2
    a = arr / arr.sum()
    jy = np.fft.fftfreq(size) * size
    rng_points = rng.integers(0, [len(offsets), size, size // 2 + 1], (40, 3))
    for alias, r, c in rng_points:
        kx = 2 * np.pi * c / (size * 0.2) + offsets[alias, 0]
        ky = 2 * np.pi * jy[r] / (size * 0.2) + offsets[alias, 1]
        weight = 1.0
        for q in (abs(kx * h), abs(ky * h)):
            weight *= 0.5 if abs(q - np.pi) < 1e-9 else float(q < np.pi)
        want = weight * (a * np.exp(-1j * (kx * xs + ky * ys) * h)).sum()
        assert abs(gt[alias, r, c] - want) < 1e-12, (alias, r, c, gt[alias, r, c], want)
    # every frequency of the band is counted once: the aliases' weights add up to one period of the DTFT
    kx_all = (2 * np.pi * np.arange(size // 2 + 1) / (size * 0.2))[None, None, :] + offsets[:, 0, None, None]
    ky_all = (2 * np.pi * jy / (size * 0.2))[None, :, None] + offsets[:, 1, None, None]
    inside = (np.abs(kx_all * h) <= np.pi + 1e-9) & (np.abs(ky_all * h) <= np.pi + 1e-9)
    assert np.all(gt[~np.broadcast_to(inside, gt.shape)] == 0)


def test_super_sampled_image_is_every_kth_sample():
    rng = np.random.default_rng(9)
    arr = rng.uniform(0.0, 1.0, (31, 31)) + 1.0
    psf = P.StampPSF(arr, 0.2, sampling=1.0 / 3.0)
    want = np.zeros((21, 21))
    want[5:16, 5:16] = arr[::3, ::3][:, :]  # samples 0, 3, ..., 30 through the centre (15)
    np.testing.assert_allclose(psf.image(21), want / want.sum(), rtol=0, atol=1e-14)
    assert psf.fwhm == pytest.approx(P.StampPSF(arr, 0.2 / 3.0).fwhm)
    with pytest.raises(InputError, match="sample spacing must be a positive number"):
        P.StampPSF(arr, 0.2, sampling=0.0)
    assert P.StampPSF(arr, 0.2, sampling=0.5).describe()["sampling"] == 0.5
