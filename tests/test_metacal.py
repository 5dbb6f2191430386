"""metacal_images: analytic truth, GalSim's recipe (ngmix's) as the reference, the reconvolution PSFs, errors.

The analytic case.  An effective PSF (the optical PSF convolved with the pixel: every
PSF of the package is one) is the function whose values at the pixel centres are the
image's pixels: an image of the galaxy f is ``I_n = (f * P)(x_n)``, point samples, with
no further pixel.  Take ``P`` a round Gaussian of variance ``sp^2`` (as an effective PSF)
and ``f`` a Gaussian of covariance ``C`` and flux F: then ``I_n = F N(x_n; C + sp^2 1)``
and the PSF stamp is ``N(x_n; sp^2 1)``.  Metacal deconvolves P, shears f by ``g``
(``x -> S x``, covariance ``S C S^T``) and convolves with the effective PSF dilated by
``s = 1 + 2 step`` about its centre, ``P(x / s) / s^2 = N(x; s^2 sp^2 1)``; the dilated
*effective* PSF already contains the (dilated) pixel, so the result is again sampled
without another pixel: ``O_n = F N(x_n; S C S^T + s^2 sp^2 1)`` (convolving with a pixel
once more would add 1/12 px^2 to the variance).  With sp = 2 px the stamps are well
sampled (the Gaussian's transform is 3e-9 at the Nyquist frequency), so their DTFTs are
the continuous transforms to that level.
"""

from __future__ import annotations

import numpy as np
import pytest

from analytic import gaussian_stamp
from extras import require
from shera_dask import metacal_images
from shera_dask.errors import BandLimitError, InputError
from shera_dask.metacal import METACAL_TYPES, THRESHOLD_LADDER, metacal_operation, metacal_shears
from shera_dask.psf import KolmogorovPSF

STEP = 0.01
SP = 2.0                                  # PSF sigma, pixels
COV = np.array([[5.0, 1.2], [1.2, 3.0]])  # galaxy covariance, pixels^2 (distortion (0.25, 0.3))
FLUX = 1000.0


def shear_map(g1, g2):
    """x -> S x of a shear (g1, g2), written out from the convention (positive g1 stretches along x)."""
    norm = 1.0 / np.sqrt(1.0 - g1 * g1 - g2 * g2)
    return norm * np.array([[1.0 + g1, g2], [g2, 1.0 - g1]])


def closed_form(shape, step=STEP, dilation=None, cov=COV, sp=SP):
    """The five metacal images of the analytic case (module docstring) and the dilated PSF."""
    s = 1.0 + 2.0 * step if dilation is None else dilation
    out = {}
    for name, (g1, g2) in zip(METACAL_TYPES, [(0, 0), (step, 0), (-step, 0), (0, step), (0, -step)]):
        S = shear_map(g1, g2)
        out[name] = gaussian_stamp(shape, 1.0, S @ cov @ S.T + (s * sp) ** 2 * np.eye(2), FLUX)
    out["psf"] = gaussian_stamp(shape, 1.0, (s * sp) ** 2 * np.eye(2))
    return out


def analytic_inputs(shape, cov=COV, sp=SP):
    image = gaussian_stamp(shape, 1.0, cov + sp ** 2 * np.eye(2), FLUX)
    psf = gaussian_stamp(shape, 1.0, sp ** 2 * np.eye(2))
    return image, psf / psf.sum()


def worst(images, truth, keys=METACAL_TYPES):
    return max(np.abs(images[k] - truth[k]).max() / truth[k].max() for k in keys)


@pytest.mark.parametrize("shape", [(41, 41), (40, 40), (37, 44)])
@pytest.mark.parametrize("kind", ["dilate", "array"])
def test_images_equal_the_closed_form(shape, kind):
    # odd, even and non-square stamps; the dilated PSF, and the same PSF given as an array
    image, psf = analytic_inputs(shape)
    truth = closed_form(shape)
    out = metacal_images(image, psf, step=STEP, psf_kind="dilate" if kind == "dilate" else truth["psf"])
    assert set(out) == set(METACAL_TYPES) | {"psf"}
    assert all(out[k].shape == shape for k in METACAL_TYPES) and out["psf"].shape == psf.shape
    assert worst(out, truth) < 1e-6                       # measured: 1.1e-8 to 1.3e-8
    # the psf output is the dilated PSF (for an array: the array, normalised)
    assert np.abs(out["psf"] - truth["psf"] / truth["psf"].sum()).max() / truth["psf"].max() < 1e-6


def test_the_dilation_is_one_plus_twice_the_step():
    # the closed form with another dilation (1 + step, or an extra pixel's 1/12 px^2) is far off,
    # so the test above would catch either mutation of the operation
    image, psf = analytic_inputs((41, 41))
    out = metacal_images(image, psf, step=STEP)
    assert worst(out, closed_form((41, 41), dilation=1.0 + STEP)) > 1e-3
    with_pixel = closed_form((41, 41), dilation=np.sqrt((1.0 + 2 * STEP) ** 2 + 1.0 / 12.0 / SP ** 2))
    assert worst(out, with_pixel) > 1e-3


def test_step_and_shear_signs():
    # a larger step, and each image against its own closed form: the shears' signs and order
    image, psf = analytic_inputs((41, 41))
    out = metacal_images(image, psf, step=0.05)
    truth = closed_form((41, 41), step=0.05)
    for k in METACAL_TYPES:
        assert np.abs(out[k] - truth[k]).max() / truth[k].max() < 1e-6
    swapped = dict(truth, **{"1p": truth["1m"], "1m": truth["1p"]})
    assert worst(out, swapped, ("1p", "1m")) > 1e-3


def test_gauss_is_the_narrowest_round_gaussian_below_the_sheared_psf():
    # an elliptical Gaussian PSF: the round Gaussian's variance is the largest of the sheared PSFs'
    # major-axis variances, lambda_max(S^-1 C_P S^-1) over the five images (|G_T| <= |G(S^-1 k)|)
    cp = np.array([[4.4, 0.5], [0.5, 3.6]])
    image = gaussian_stamp((41, 41), 1.0, COV + cp, FLUX)
    psf = gaussian_stamp((41, 41), 1.0, cp)
    psf /= psf.sum()
    op = metacal_operation(psf, STEP, "gauss")
    expected = max(np.linalg.eigvalsh(np.linalg.inv(shear_map(*g)) @ cp @ np.linalg.inv(shear_map(*g)))[-1]
                   for g in metacal_shears(STEP))
    # on a grid of frequencies the largest ratio is found to the grid's angular resolution
    assert expected * (1 - 2e-3) < op.target.sigma ** 2 <= expected * (1 + 1e-5)
    assert op.passed and op.noise_gain <= 1.0 + 1e-6
    out = metacal_images(image, psf, psf_kind="gauss")
    sig2 = op.target.sigma ** 2
    truth = {}
    for name, g in zip(METACAL_TYPES, metacal_shears(STEP)):
        S = shear_map(*g)
        truth[name] = gaussian_stamp((41, 41), 1.0, S @ COV @ S.T + sig2 * np.eye(2), FLUX)
    assert worst(out, truth) < 1e-6
    round_psf = gaussian_stamp((41, 41), 1.0, sig2 * np.eye(2))
    assert np.abs(out["psf"] - round_psf).max() / round_psf.max() < 1e-6


def test_a_sharper_user_psf_is_refused():
    image, psf = analytic_inputs((41, 41))
    sharper = gaussian_stamp((41, 41), 1.0, (0.97 * SP) ** 2 * np.eye(2))
    with pytest.raises(BandLimitError, match="sharper than the input PSF.*noise gain"):
        metacal_images(image, psf, psf_kind=sharper)
    # the undilated PSF itself is sharper than the sheared input PSF in some direction
    with pytest.raises(BandLimitError, match="sharper"):
        metacal_images(image, psf, psf_kind=psf)
    broader = gaussian_stamp((33, 33), 1.0, (1.1 * SP) ** 2 * np.eye(2))
    out = metacal_images(image, psf, psf_kind=broader)
    assert out["psf"].shape == psf.shape


@pytest.mark.parametrize("bad, message", [
    (dict(image=np.full((5, 5), np.nan)), "non-finite"),
    (dict(image=np.ones(5)), "2-D"),
    (dict(psf=np.zeros((9, 9))), "positive total flux"),
    (dict(step=0.0), "step"),
    (dict(step=0.7), "step"),
    (dict(step="a"), "step"),
    (dict(psf_kind="moffat"), "psf_kind"),
    (dict(psf_kind=np.zeros((5, 5))), "positive total flux"),
])
def test_bad_input_gets_a_clear_error(bad, message):
    image, psf = analytic_inputs((21, 21))
    args = {"image": image, "psf": psf, "step": STEP, "psf_kind": "dilate", **bad}
    with pytest.raises(InputError, match=message):
        metacal_images(args.pop("image"), args.pop("psf"), **args)


def test_a_truncated_stamp_gets_a_higher_threshold_and_keeps_the_noise_gain():
    # a 41 x 41 stamp of a Kolmogorov PSF: its DTFT is dominated by the wings' truncation ringing at
    # high frequencies, where dilating it would amplify the noise at the smallest thresholds
    psf = KolmogorovPSF(0.7, 0.2).image(41)
    psf /= psf.sum()
    for kind in ("dilate", "gauss"):
        op = metacal_operation(psf, STEP, kind)
        assert op.passed and op.noise_gain <= 1.0 + 1e-6 and op.band_limit_excess <= 1e-7
        assert op.threshold > THRESHOLD_LADDER[0]
    clean = metacal_operation(analytic_inputs((41, 41))[1], STEP, "dilate")
    assert clean.threshold == THRESHOLD_LADDER[0]


def test_flux_and_symmetry():
    # a pure shear and a unit-sum PSF keep the flux (up to what leaves the stamp); the 1p/1m and 2p/2m
    # images of a round galaxy are each other's quarter turns
    shape = (41, 41)
    image, psf = analytic_inputs(shape, cov=4.0 * np.eye(2))
    out = metacal_images(image, psf)
    for k in METACAL_TYPES:
        assert abs(out[k].sum() - image.sum()) < 1e-6 * image.sum()
    np.testing.assert_allclose(np.rot90(out["1p"]), out["1m"], atol=1e-9 * out["1p"].max())
    np.testing.assert_allclose(np.rot90(out["2p"]), out["2m"], atol=1e-9 * out["2p"].max())


# ------------------------------------------------------------------------------------ GalSim's recipe

def galsim_recipe(image, psf, step=STEP):
    """ngmix's metacal recipe on GalSim: lanczos15 InterpolatedImage of the image and the PSF,
    Deconvolve, shear, Convolve with the interpolated PSF dilated by 1 + 2 step, drawImage no_pixel
    (the profiles' origin on pixel N//2, as here).  ngmix removes and re-adds the pixel around the
    dilation; the dilated effective PSF here (the truth's definition) keeps it."""
    galsim = require("galsim")

    def interpolated(a):
        return galsim.InterpolatedImage(galsim.Image(a, scale=1.0), x_interpolant="lanczos15",
                                        use_true_center=False)

    deconvolved = galsim.Convolve(interpolated(image), galsim.Deconvolve(interpolated(psf)))
    target = interpolated(psf).dilate(1.0 + 2.0 * step)
    out = {}
    for name, (g1, g2) in zip(METACAL_TYPES, metacal_shears(step)):
        drawn = galsim.Image(image.shape[1], image.shape[0], scale=1.0)
        galsim.Convolve(deconvolved.shear(g1=g1, g2=g2), target).drawImage(drawn, method="no_pixel",
                                                                            use_true_center=False)
        out[name] = drawn.array
    return out


def distortions(images):
    galsim = require("galsim")
    out = []
    for k in METACAL_TYPES:
        shape = galsim.hsm.FindAdaptiveMom(galsim.Image(np.ascontiguousarray(images[k]))).observed_shape
        out.append((shape.e1, shape.e2))
    return np.array(out)


def test_against_galsims_recipe():
    # agreement at GalSim's interpolation level (measured: 4.6e-5 of the peak, the recipe against the
    # closed form), this package's images 4000x closer to the truth (1.2e-8); the same for the shapes
    # and the response (GalSim's own adaptive moments of all three)
    shape = (41, 41)
    image, psf = analytic_inputs(shape)
    truth = closed_form(shape)
    ours = metacal_images(image, psf)
    theirs = galsim_recipe(image, psf)
    err_ours, err_theirs = worst(ours, truth), worst(theirs, truth)
    assert worst(ours, theirs) < 1e-4
    assert 1e-5 < err_theirs < 1e-4
    assert err_ours < 1e-3 * err_theirs
    e_true, e_ours, e_theirs = distortions(truth), distortions(ours), distortions(theirs)
    response = lambda e: (e[1, 0] - e[2, 0]) / (2 * STEP)  # noqa: E731
    assert np.abs(e_ours - e_true).max() < 1e-7 < np.abs(e_theirs - e_true).max()
    assert abs(response(e_ours) - response(e_true)) < 1e-5 < abs(response(e_theirs) - response(e_true))
