"""PSFEx models read natively: term order, evaluation against GalSim's DES_PSFEx, bad files, and the
super-sampled (PSF_SAMP = 0.5) model in the kernel against GalSim's InterpolatedImage of the same model."""

from __future__ import annotations

import numpy as np
import pytest
from astropy.io import fits

from shera_dask import kernel
from shera_dask.errors import DataError
from shera_dask.psf import StampPSF
from shera_dask.psfex import read_psfex, term_exponents, write_psfex

from extras import require

galsim = require("galsim")
import galsim.des  # noqa: E402, F811 - the submodule, on the name require() bound

import galsim_truth as gt  # noqa: E402
import psfex_files  # noqa: E402


def test_term_order_is_psfex_s_odometer():
    # one group of degree 3: for each power j of y, the powers 0..3-j of x
    want = [(i, j) for j in range(4) for i in range(4 - j)]
    assert [tuple(t) for t in term_exponents((1, 1), (3,))] == want
    # x and y in groups of their own (degrees 2 and 1): x^i y^j with x turning fastest
    assert [tuple(t) for t in term_exponents((1, 2), (2, 1))] == [(i, j) for j in range(2) for i in range(3)]
    assert [tuple(t) for t in term_exponents((1, 1), (0,))] == [(0, 0)]


@pytest.fixture(scope="module")
def varying_model(tmp_path_factory):
    return psfex_files.write_varying_model(tmp_path_factory.mktemp("psfex") / "varying.psf")


def test_model_equals_galsim_des_psfex_everywhere_on_the_chip(varying_model):
    model = read_psfex(varying_model)
    des = galsim.des.DES_PSFEx(varying_model)
    assert model.sampling == des.getSampleScale() == 1.0
    rng = np.random.default_rng(5)
    xs = np.concatenate([[1.0, 2048.0, 1.0, 2048.0], rng.uniform(1, 2048, 20)])
    ys = np.concatenate([[1.0, 4096.0, 4096.0, 1.0], rng.uniform(1, 4096, 20)])
    ours = model.arrays_at(xs, ys)
    worst = 0.0
    for k, (x, y) in enumerate(zip(xs, ys)):
        theirs = des.getPSFArray(galsim.PositionD(x, y)).astype(np.float64)
        theirs /= theirs.sum()
        a = ours[k] / ours[k].sum()
        worst = max(worst, np.abs(a - theirs).max() / theirs.max())
    # GalSim returns float32: its rounding (6e-8 relative) is the difference (measured 4e-8)
    assert worst <= 1e-6, worst
    # the model does vary across the chip, in size and in shape
    e = [gt.adaptive_moments(a) for a in ours[:4]]
    assert np.ptp([s for _, _, s in e]) > 0.3 and np.ptp([e1 for e1, _, _ in e]) > 0.05


def test_axis_order_and_two_groups_in_the_file(tmp_path):
    # a model with Y_IMAGE first, and one with x and y in groups of their own, both read by position
    rng = np.random.default_rng(2)
    basis = rng.normal(size=(6, 9, 9))
    basis[0] += 5.0
    path = write_psfex(tmp_path / "yx.psf", basis, degree=2, zero=(300.0, 100.0), scale=(500.0, 200.0),
                       names=("Y_IMAGE", "X_IMAGE"))
    model = read_psfex(path)
    x, y = 140.0, 410.0           # file variable 1 is y: (410 - 300) / 500, variable 2 is x: (140 - 100) / 200
    v1, v2 = (y - 300.0) / 500.0, (x - 100.0) / 200.0
    want = sum(v1 ** i * v2 ** j * basis[t] for t, (i, j) in enumerate([(i, j) for j in range(3) for i in range(3 - j)]))
    np.testing.assert_allclose(model.arrays_at([x], [y])[0], want, rtol=1e-6)
    grouped = rng.normal(size=(6, 9, 9))
    path2 = write_psfex(tmp_path / "groups.psf", grouped, zero=(0.0, 0.0), scale=(10.0, 10.0), groups=(1, 2),
                        degrees=(2, 1))
    tx, ty = 0.3, -0.7
    want2 = sum(tx ** i * ty ** j * grouped[t] for t, (i, j) in enumerate([(i, j) for j in range(2) for i in range(3)]))
    np.testing.assert_allclose(read_psfex(path2).arrays_at([3.0], [-7.0])[0], want2, rtol=1e-6)


def _edit(path, out, **keys):
    with fits.open(path) as hdul:
        for k, v in keys.items():
            if v is None:
                del hdul[1].header[k]
            else:
                hdul[1].header[k] = v
        hdul.writeto(out, overwrite=True)
    return str(out)


@pytest.mark.parametrize("change, message", [
    ({"POLNAXIS": 3}, "POLNAXIS = 3; only models of the two image coordinates"),
    ({"POLNAME1": "MAG_AUTO"}, r"context variables \['MAG_AUTO', 'Y_IMAGE'\]"),
    ({"PSF_SAMP": 0.0}, "PSF_SAMP must be positive"),
    ({"POLSCAL1": -2.0}, "POLSCAL positive"),
    ({"PSFAXIS3": 10}, "PSF_MASK has shape"),
    ({"POLDEG1": 3}, "the polynomial has 10 terms"),
    ({"POLZERO2": None}, "no POLZERO2 keyword"),
])
def test_bad_models_are_refused_in_one_line(varying_model, tmp_path, change, message):
    path = _edit(varying_model, tmp_path / "bad.psf", **change)
    with pytest.raises(DataError, match=message) as info:
        read_psfex(path)
    assert "\n" not in str(info.value)


def test_files_that_are_not_psfex_models(tmp_path):
    text = tmp_path / "notes.psf"
    text.write_text("not a FITS file at all\n" * 40)
    image = tmp_path / "image.fits"
    fits.HDUList([fits.PrimaryHDU(np.ones((5, 5))), fits.ImageHDU(np.ones((3, 3)))]).writeto(image)
    table = tmp_path / "table.fits"
    fits.HDUList([fits.PrimaryHDU(), fits.BinTableHDU.from_columns([fits.Column("A", "E", array=[1.0])])]).writeto(table)
    for path, message in ((text, "not a FITS file"), (image, "HDU 1 is not a binary table"),
                          (table, "no PSF_MASK column"), (tmp_path / "missing.psf", "cannot read PSFEx model")):
        with pytest.raises(DataError, match=f"is not a PSFEx model: {message}|{message}"):
            read_psfex(path)


# ------------------------------------------------------------------ PSF_SAMP = 0.5 in the kernel

def test_super_sampled_model_simulates_what_galsim_draws_from_it(tmp_path):
    """A PSF_SAMP = 0.5 model taken exactly (its samples' DTFT, aliased onto the 0.2" grid) against
    GalSim drawing the same model as an InterpolatedImage (Lanczos-3, as DES_PSFEx does) convolved
    with the same sheared galaxy, and against the analytic effective PSF the samples were taken from.

    Measured (2 shears): ours vs the analytic truth 4e-7 - 6e-7 of the peak (|de| <= 9e-8); GalSim's
    Lanczos-3 InterpolatedImage vs the same truth 2.8e-4 of the peak (|de| ~ 9e-5): the difference
    between ours and GalSim's drawing (2.8e-4) is GalSim's interpolant error."""
    psf = galsim.Gaussian(fwhm=0.75).shear(g1=0.03, g2=-0.02)   # contained in the model: no truncation
    effective = galsim.Convolve(psf, galsim.Pixel(0.2))
    samples = gt.periodic_truth(effective, 51, 0.1, rings=3)
    path = write_psfex(tmp_path / "fine.psf", samples[None], degree=0, sampling=0.5)
    model = read_psfex(path)
    assert model.sampling == 0.5
    stored = model.arrays_at([1.0], [1.0])[0]   # the samples as the file holds them (float32)
    target = StampPSF(stored, 0.2, sampling=0.5)
    # the image on the 0.2" grid is every second sample through the centre (to round-off)
    every_other = np.zeros((41, 41))
    every_other[8:33, 8:33] = stored[1::2, 1::2]
    np.testing.assert_allclose(target.image(41), every_other / every_other.sum(), rtol=0, atol=1e-15)

    shears = [(0.03, -0.02), (-0.04, 0.01)]
    ident, gal, hst = gt.tiny_tim_sample(1)[0]
    image = gt.discretely_observed(gal, hst)
    rec = kernel.reconvolve(image, hst / hst.sum(), target, kernel.jacobians(shears, [0.0]),
                            pixel_scale=gt.PIXEL_SCALE, size=41)
    lanczos3 = galsim.InterpolatedImage(galsim.Image(samples.astype(np.float64), scale=0.1),
                                        x_interpolant=galsim.Lanczos(3),
                                        gsparams=galsim.GSParams(kvalue_accuracy=1e-8, maximum_fft_size=16384))
    for s, (g1, g2) in enumerate(shears):
        sheared = gt.pixel_convolved(gal).shear(g1=g1, g2=g2)
        truth = gt.sky_truth(galsim.Convolve(sheared, effective), 41, 0.2)
        drawn = gt.sky_truth(galsim.Convolve(sheared, lanczos3), 41, 0.2)
        ours = rec.images[s, 0]
        peak = truth.max()
        ours_err = np.abs(ours - truth).max() / peak
        galsim_err = np.abs(drawn - truth).max() / peak
        vs_galsim = np.abs(ours - drawn).max() / peak
        assert ours_err <= 2e-6, ours_err
        assert 1e-4 < galsim_err < 1e-3, galsim_err       # Lanczos-3's own error on this model
        # ours and GalSim's drawing differ by GalSim's interpolant error, no more
        assert vs_galsim <= galsim_err + ours_err, (vs_galsim, galsim_err)
        de = np.subtract(gt.adaptive_moments(ours)[:2], gt.adaptive_moments(truth)[:2])
        assert np.abs(de).max() <= 5e-7, de
