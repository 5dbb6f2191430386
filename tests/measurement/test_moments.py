"""Tests of shera_dask.measurement (adaptive moments, REGAUSS): against analytic Gaussians and against galsim.hsm.

The full >= 500-image comparison is ``python benchmarks/moments_vs_galsim.py
--accuracy 600``; here a smaller fixed-seed sample keeps the file well inside
its time budget.
"""

import numpy as np
import pytest

from shera_dask.errors import InputError
from shera_dask.measurement import FLAGS, FLAG_DOC, KEYS, measure, measure_arrays

from extras import require
from hsm_samples import low_snr_sample, sersic_sample

galsim = require("galsim")


def _draw(obj, size, method="auto"):
    return obj.drawImage(nx=size, ny=size, scale=1.0, method=method).array


def _sersic_sample(seed, n_per_size, sizes=(24, 32, 48)):
    """:func:`hsm_samples.sersic_sample` (centres within 1 px of the stamp centre) without the true
    centres: a list of (images, psfs, sky_variance) per stamp size."""
    return [group[:3] for group in sersic_sample(galsim, seed, n_per_size, sizes, offset=1.0)]


def _gaussian_pair(sigma_gal=2.5, e=(0.3, -0.2), sigma_psf=1.8, e_psf=(0.05, 0.02), size=48, flux=1e3):
    gal = galsim.Gaussian(sigma=sigma_gal, flux=flux).shear(e1=e[0], e2=e[1])
    psf = galsim.Gaussian(sigma=sigma_psf).shear(e1=e_psf[0], e2=e_psf[1])
    image = _draw(galsim.Convolve(gal, psf), size, method="no_pixel")
    return image, _draw(psf, size, method="no_pixel")


# --------------------------------------------------------------------------- reference


def _check_against_galsim(groups):
    """Native vs galsim.hsm on a sample; bounds ~2x the worst measured on the 600-image sample.

    README: ~1e-7 in e and sigma, ~1e-5 in e_corr.  Measured (seed 2024, 600 images; the 90-image
    samples are 2-5x better): |de| 9.0e-7, |dx0|, |dy0| 1.4e-6, sigma and flux 8.3e-7 relative,
    |de_corr| max 2.5e-5 (99th percentile 1.2e-6), |dR2| 2.1e-7, sigma_e 8.9e-7 relative.
    """
    nat_all, ref_all = [], []
    for imgs, psfs, sky in groups:
        nat_all.append(measure_arrays(imgs, psfs, sky_variance=sky))
        ref_all.append(measure_arrays(imgs, psfs, sky_variance=sky, method="galsim"))
    nat = {k: np.concatenate([r[k] for r in nat_all]) for k in KEYS}
    ref = {k: np.concatenate([r[k] for r in ref_all]) for k in KEYS}
    g_ok = ref["flag"] == 0
    assert g_ok.sum() >= 80
    # flagged exactly where galsim.hsm fails, for the same reason (the failure modes themselves are
    # exercised by test_every_failure_mode_is_flagged_like_galsim)
    np.testing.assert_array_equal(nat["flag"], ref["flag"])
    both = g_ok
    for k, tol in (("e1", 2e-6), ("e2", 2e-6), ("x0", 3e-6), ("y0", 3e-6)):
        d = np.max(np.abs(nat[k][both] - ref[k][both]))
        assert d < tol, (k, d)
    for k in ("sigma", "flux"):
        d = np.max(np.abs(nat[k][both] / ref[k][both] - 1))
        assert d < 2e-6, (k, d)
    for k in ("e1_corr", "e2_corr"):
        d = np.abs(nat[k][both] - ref[k][both])
        assert d.max() < 5e-5 and np.percentile(d, 99) < 3e-6, (k, np.sort(d)[-5:])
    d = np.abs(nat["R2"][both] - ref["R2"][both])
    assert d.max() < 5e-7, ("R2", d.max())
    noisy = both & (ref["sigma_e"] > 0)
    assert noisy.sum() > 30
    d = np.abs(nat["sigma_e"][noisy] / ref["sigma_e"][noisy] - 1)
    assert d.max() < 2e-6, ("sigma_e", d.max())
    # the sample covers what it claims
    assert ref["R2"][g_ok].min() < 0.3 and ref["R2"][g_ok].max() > 0.85
    assert np.hypot(ref["e1"], ref["e2"])[g_ok].max() > 0.5


def _failure_sample():
    """Images (32 px unless stated) that make HSM fail in each of its ways, with their PSFs.

    Returns (images, psfs, labels), one label per image naming how it was built.
    """
    rng = np.random.default_rng(7)
    psf = _draw(galsim.Gaussian(sigma=1.5).shear(e1=0.03, e2=-0.02), 32, method="no_pixel")
    gal = _draw(galsim.Gaussian(sigma=2.5, flux=1e3), 32, method="no_pixel")
    cases = []
    for s in (0.5, 0.7, 0.9, 1.1):             # narrower than the PSF: R2 <= 0
        cases.append((f"smaller than PSF {s}", _draw(galsim.Gaussian(sigma=s, flux=1e3).shear(e1=0.1), 32,
                                                       method="no_pixel"), psf))
    cases.append(("PSF wider than galaxy", _draw(galsim.Gaussian(sigma=2.0, flux=1e3), 32, method="no_pixel"),
                  _draw(galsim.Gaussian(sigma=3.0), 32, method="no_pixel")))
    # pure noise: the adaptive moments wander (non-convergent, diverging) or end unresolved; on the
    # 7th draw only REGAUSS's second pass fails in HSM (test_flags_like_galsim_where_hsms_own_iteration_fails)
    for i, img in enumerate(rng.normal(size=(8, 32, 32))):
        cases.append((f"noise {i}", img, psf))
    for i in range(3):                          # one-pixel-wide lines: singular moments
        line = np.zeros((32, 32))
        line[10 + 5 * i, :] = 1.0
        cases.append((f"row {i}", line, psf))
        cases.append((f"column {i}", line.T * 2.0, psf))
    for d in (6, 8):                            # two stars: REGAUSS fails, or the moments oscillate
        pair = galsim.Gaussian(sigma=1.0, flux=1e3).shift(-d, 0) + galsim.Gaussian(sigma=1.0, flux=1e3).shift(d, 0)
        cases.append((f"two stars {d}", _draw(pair, 32, method="no_pixel"), psf))
    cases.append(("e = 0.99", _draw(galsim.Gaussian(sigma=3, flux=1e3).shear(e1=0.99), 32, method="no_pixel"), psf))
    for f in (1e2, 1e3):                        # negative flux: HSM measures it (negative amplitude)
        neg = -_draw(galsim.Gaussian(sigma=2.5, flux=f).shear(e1=0.2), 32, method="no_pixel")
        cases.append((f"negative flux {f:g}", neg, psf))
        cases.append((f"negative flux {f:g} noisy", neg + rng.normal(0, 0.1, neg.shape), psf))
    for i in range(3):                          # PSF without adaptive moments
        cases.append((f"noise PSF {i}", gal, rng.normal(size=(32, 32)) + 0.1))
    point = np.zeros((32, 32))
    point[16, 16] = 1.0
    cases.append(("point PSF", gal, point))
    cases.append(("line PSF", gal, np.where(np.arange(32)[:, None] == 16, 1.0, np.zeros((32, 32)))))
    nan = gal.copy()
    nan[3, 4] = np.nan
    cases += [("NaN pixel", nan, psf), ("all zero", np.zeros((32, 32)), psf),
              ("NaN PSF", gal, np.full((32, 32), np.nan)), ("negative PSF", gal, -psf)]
    imgs, psfs, labels = [], [], []
    for label, img, p in cases:
        imgs.append(img), psfs.append(p), labels.append(label)
    # far off the stamp centre (64 px stamps): HSM's 15-pixel centroid-shift limit, or no convergence
    for shift in (20, 25, 28):
        imgs.append(_draw(galsim.Gaussian(sigma=2.0, flux=1e3).shift(shift, 3), 64, method="no_pixel"))
        psfs.append(_draw(galsim.Gaussian(sigma=1.5), 64, method="no_pixel"))
        labels.append(f"{shift} px off centre")
    return imgs, psfs, labels


def test_every_failure_mode_is_flagged_like_galsim():
    """Each HSM failure mode is in the sample, and native and galsim.hsm flag the same images, for
    the same reason, with the same numbers where they measure."""
    imgs, psfs, labels = _failure_sample()
    names = {bit: name for name, bit in FLAGS.items()}
    seen = set()
    for size in (32, 64):   # one stack per stamp size, per-image PSFs (a NaN PSF flags its image only)
        idx = [i for i, im in enumerate(imgs) if im.shape[0] == size]
        stack, psf_stack = np.array([imgs[i] for i in idx]), np.array([psfs[i] for i in idx])
        nat = measure_arrays(stack, psf_stack)
        ref = measure_arrays(stack, psf_stack, method="galsim")
        for j, i in enumerate(idx):
            nf, rf = int(nat["flag"][j]), int(ref["flag"][j])
            assert nf == rf, (labels[i], [names[b] for b in names if nf & b], [names[b] for b in names if rf & b])
            seen.add(rf)
        for k in KEYS[:-1]:
            np.testing.assert_array_equal(np.isnan(nat[k]), np.isnan(ref[k]), err_msg=k)
        ok = ref["flag"] == 0
        for k in ("e1", "e2", "e1_corr", "e2_corr", "R2"):
            np.testing.assert_allclose(nat[k][ok], ref[k][ok], rtol=0, atol=3e-6, err_msg=k)
    # every bit REGAUSS can report occurs (GALSIM_ERROR is for unclassified galsim messages; the
    # other estimators' bits are tested in tests/measurement)
    assert {names[f] for f in seen if f} == {"NAN_INPUT", "NO_FLUX", "NOT_CONVERGED", "NON_POSITIVE_DEFINITE",
                                              "MOMENTS_FAILED", "BAD_PSF", "PSF_MOMENTS_FAILED", "REGAUSS_FAILED",
                                              "SMALLER_THAN_PSF"}
    assert 0 in seen  # and measured negative-flux images


@pytest.mark.parametrize("case", ["noise", "point", "sigma 0.3"])
def test_flags_like_galsim_where_hsms_own_iteration_fails(case):
    """Images on which an accelerated iteration converges but HSM's bounded steps do not (once known
    disagreements): a noise stamp whose second REGAUSS pass does not converge in HSM (the first
    does, in 127 iterations), an unresolved Gaussian on which HSM oscillates (NOT_CONVERGED), and a
    single bright pixel on which HSM's weight collapses (NON_POSITIVE_DEFINITE)."""
    psf = _draw(galsim.Gaussian(sigma=1.5).shear(e1=0.03, e2=-0.02), 32, method="no_pixel")
    if case == "noise":
        img = np.random.default_rng(7).normal(size=(8, 32, 32))[6]
        expected = "REGAUSS_FAILED"
    elif case == "point":
        img = np.zeros((32, 32))
        img[16, 16] = 100.0
        expected = "NON_POSITIVE_DEFINITE"
    else:
        img = _draw(galsim.Gaussian(sigma=0.3, flux=1e3), 32)
        expected = "NOT_CONVERGED"
    ref = measure_arrays(img, psf, method="galsim")
    nat = measure_arrays(img, psf)
    assert ref["flag"] == FLAGS[expected]
    assert nat["flag"] == ref["flag"]
    for k in KEYS[:-1]:
        assert np.isnan(nat[k]) == np.isnan(ref[k]), k
    if case == "noise":   # the adaptive moments themselves are measured, as in galsim.hsm
        for k in ("e1", "e2", "sigma"):
            np.testing.assert_allclose(nat[k], ref[k], rtol=0, atol=1e-7, err_msg=k)


def test_low_snr_and_tiny_images_fail_exactly_where_galsim_does():
    """The failure set of native and galsim.hsm is the same, image by image, where failures are
    common (measured: 54 of these 80 fail in galsim.hsm; before the native backend checked HSM's
    convergence rate at its accelerated result and detected collapsed weights, 15 differed)."""
    imgs, psf, labels = low_snr_sample(galsim)
    ref = measure_arrays(imgs, psf, sky_variance=1.0, method="galsim")
    nat = measure_arrays(imgs, psf, sky_variance=1.0)
    names = {bit: name for name, bit in FLAGS.items()}
    bad = [(labels[i], names.get(int(nat["flag"][i]), int(nat["flag"][i])), names.get(int(ref["flag"][i]), int(ref["flag"][i])))
           for i in np.flatnonzero(nat["flag"] != ref["flag"])]
    assert not bad, bad
    # the sample holds each way of failing and enough measured images
    seen = {names[int(f)] for f in ref["flag"] if f}
    assert {"NOT_CONVERGED", "NON_POSITIVE_DEFINITE", "MOMENTS_FAILED", "SMALLER_THAN_PSF"} <= seen, seen
    ok = ref["flag"] == 0
    assert ok.sum() >= 20
    for k in KEYS[:-1]:
        np.testing.assert_array_equal(np.isnan(nat[k]), np.isnan(ref[k]), err_msg=k)
    # measured: e 2.7e-8, e_corr 1.1e-7, R2 2.9e-8 (bounds ~4x)
    for k, tol in (("e1", 1e-7), ("e2", 1e-7), ("e1_corr", 5e-7), ("e2_corr", 5e-7), ("R2", 1e-7)):
        np.testing.assert_allclose(nat[k][ok], ref[k][ok], rtol=0, atol=tol, err_msg=k)


def test_matches_galsim_hsm_on_sersic_sample():
    """e, sigma to 2e-6 and e_corr to 5e-5 (99%: 3e-6) of galsim.hsm; the same images fail."""
    _check_against_galsim(_sersic_sample(seed=11, n_per_size=30))


@pytest.mark.slow
def test_matches_galsim_hsm_on_600_images():
    """The issue's full comparison: >= 500 images, stamps of 24-64 pixels."""
    _check_against_galsim(_sersic_sample(seed=2024, n_per_size=150, sizes=(24, 32, 48, 64)))


def test_odd_stamp_sizes_match_galsim_hsm():
    """The workflow's target stamps are often odd-sized (25-45 px)."""
    _check_against_galsim(_sersic_sample(seed=12, n_per_size=30, sizes=(25, 33, 45)))


def test_zero_padded_stamps_match_galsim_hsm():
    """HSM works on the non-zero bounding box: stamps padded with zero rows and columns."""
    groups = _sersic_sample(seed=13, n_per_size=16, sizes=(28,))
    imgs, psfs, sky = groups[0]
    padded = np.zeros((len(imgs), 44, 40))
    padded[:, 3:31, 9:37] = imgs                       # off-centre, unequal margins
    pad_psf = np.zeros((len(imgs), 44, 40))
    pad_psf[:, 8:36, 6:34] = psfs
    nat = measure_arrays(padded, pad_psf, sky_variance=sky)
    ref = measure_arrays(padded, pad_psf, sky_variance=sky, method="galsim")
    ok = ref["flag"] == 0
    assert ok.sum() >= 12
    np.testing.assert_array_equal(nat["flag"], ref["flag"])
    for k in ("e1", "e2", "x0", "y0"):
        np.testing.assert_allclose(nat[k][ok], ref[k][ok], rtol=0, atol=1e-5, err_msg=k)
    np.testing.assert_allclose(nat["sigma"][ok], ref["sigma"][ok], rtol=1e-5)
    # Tighter than the 1e-4: measuring on the whole stamp instead of the
    # bounding box moves e_corr by ~5e-6 and R2 by ~1e-6 on this sample.
    for k, tol in (("e1_corr", 2e-6), ("e2_corr", 2e-6), ("R2", 5e-7)):
        np.testing.assert_allclose(nat[k][ok], ref[k][ok], rtol=0, atol=tol, err_msg=k)


def test_shortened_transforms_equal_hsm_length(monkeypatch):
    """Where HSM's circular convolution does not wrap, shorter transforms give the same I'."""
    from shera_dask.measurement import regauss

    groups = _sersic_sample(seed=14, n_per_size=10, sizes=(24, 48))
    short = [measure_arrays(i, p, sky_variance=s) for i, p, s in groups]
    monkeypatch.setattr(regauss, "_SHORTEN_LINEAR_AXES", False)
    full = [measure_arrays(i, p, sky_variance=s) for i, p, s in groups]
    for a, b in zip(short, full):
        np.testing.assert_array_equal(a["flag"], b["flag"])
        for k in ("e1_corr", "e2_corr", "R2", "sigma_e"):
            np.testing.assert_allclose(a[k], b[k], rtol=1e-9, atol=1e-11, err_msg=k)


def test_nonzero_bounds():
    from shera_dask.measurement.regauss import _nonzero_bounds

    rng = np.random.default_rng(4)
    imgs = np.zeros((300, 9, 13))
    for im in imgs:
        for _ in range(rng.integers(0, 4)):
            im[rng.integers(9), rng.integers(13)] = rng.normal()
    bounds = np.empty((len(imgs), 4), dtype=np.int64)
    _nonzero_bounds(imgs, bounds)
    for im, b in zip(imgs, bounds):
        y, x = np.nonzero(im)
        assert tuple(b) == ((y.min(), y.max(), x.min(), x.max()) if y.size else (0, -1, 0, -1))


def test_shared_psf_matches_galsim_and_per_image_path():
    imgs, psfs, _ = _sersic_sample(seed=5, n_per_size=12, sizes=(40,))[0]
    psf = psfs[0]
    nat = measure_arrays(imgs, psf)
    ref = measure_arrays(imgs, psf, method="galsim")
    per = measure_arrays(imgs, np.broadcast_to(psf, imgs.shape))
    ok = ref["flag"] == 0
    assert np.array_equal(ok, nat["flag"] == 0)
    for k in ("e1_corr", "e2_corr", "R2"):
        assert np.max(np.abs(nat[k][ok] - ref[k][ok])) < 1e-4
        np.testing.assert_allclose(per[k], nat[k], rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- analytic


def test_gaussian_moments_and_correction_are_exact():
    """For Gaussians the adaptive moments are the covariance and REGAUSS is exact."""
    sg, (e1, e2), sp = 2.5, (0.3, -0.2), 1.8
    image, psf_image = _gaussian_pair(sg, (e1, e2), sp)
    r = measure_arrays(image, psf_image)
    assert r["flag"] == 0
    # covariance of the convolved Gaussian = galaxy + PSF covariances
    def cov(sigma, e1, e2):
        s = galsim.Shear(e1=e1, e2=e2)
        m = s.getMatrix()
        return sigma ** 2 * m @ m.T
    c = cov(sg, e1, e2) + cov(sp, 0.05, 0.02)
    # HSM stops when the update is below 1e-6 of the weight's minor-axis variance,
    # so the moments are defined to a few 1e-6 relative.
    np.testing.assert_allclose([r["Mxx"], r["Myy"]], [c[0, 0], c[1, 1]], rtol=3e-6)
    np.testing.assert_allclose(r["Mxy"], c[0, 1], atol=3e-6 * np.trace(c))
    np.testing.assert_allclose(r["sigma"], np.linalg.det(c) ** 0.25, rtol=3e-6)
    t = c[0, 0] + c[1, 1]
    # e is a ratio of moments: its convergence error cancels (measured 3e-8; bound 5x)
    np.testing.assert_allclose([r["e1"], r["e2"]], [(c[0, 0] - c[1, 1]) / t, 2 * c[0, 1] / t], atol=1.5e-7)
    np.testing.assert_allclose(r["flux"], 1e3, rtol=3e-6)
    np.testing.assert_allclose([r["x0"], r["y0"]], [23.5, 23.5], atol=1e-7)   # true centre of 48 px
    # PSF correction recovers the intrinsic distortion and the resolution (measured 6.2e-8 in e_corr
    # and 3.9e-7 in R2, a convergence-level error; bounds 5x)
    np.testing.assert_allclose([r["e1_corr"], r["e2_corr"]], [e1, e2], atol=3e-7)
    tp = np.trace(cov(sp, 0.05, 0.02))
    np.testing.assert_allclose(r["R2"], 1 - tp / t, atol=2e-6)


def test_noise_quantities():
    image, psf_image = _gaussian_pair()
    sky = np.array([0.0, 4.0, 16.0])
    r = measure_arrays(np.stack([image] * 3), psf_image, sky_variance=sky)
    assert r["sigma_e"][0] == 0 and np.isinf(r["snr"][0])
    np.testing.assert_allclose(r["sigma_e"][2] / r["sigma_e"][1], 2.0, rtol=1e-12)
    np.testing.assert_allclose(r["snr"][1], r["flux"][1] / (r["sigma"][1] * np.sqrt(4 * np.pi * 4.0)))
    ref = measure_arrays(image, psf_image, sky_variance=4.0, method="galsim")
    np.testing.assert_allclose(r["sigma_e"][1], ref["sigma_e"], rtol=1e-5)


def test_snr_against_the_scatter_of_flux_over_noise_realisations():
    """snr = flux / (sigma sqrt(4 pi v)) is the S/N of the amplitude at fixed size; the adaptive fit
    also fits the size, which doubles the flux variance for a Gaussian (Fisher matrix of amplitude
    and size): over noise realisations mean(flux) / std(flux) = snr / sqrt(2)."""
    image, psf_image = _gaussian_pair(size=48)
    n = 1000
    for sky in (4.0, 25.0):
        rng = np.random.default_rng(int(sky))
        r = measure_arrays(image + rng.normal(0.0, np.sqrt(sky), (n,) + image.shape), psf_image, sky_variance=sky)
        assert np.all(r["flag"] == 0)
        measured = r["flux"].mean() / r["flux"].std(ddof=1)
        snr = measure_arrays(image, psf_image, sky_variance=sky)["snr"]
        tol = 4 / np.sqrt(2 * n)    # 4 sigma of a standard deviation from n samples
        assert abs(measured / (snr / np.sqrt(2)) - 1) < tol, (sky, measured, snr)
        assert abs(measured / snr - 1) > 2 * tol   # the fixed-size S/N (29% off) is excluded
        assert abs(np.median(r["snr"]) / snr - 1) < 0.02


def test_stack_equals_images_one_by_one():
    imgs, psfs, sky = _sersic_sample(seed=3, n_per_size=6, sizes=(32,))[0]
    stack = measure_arrays(imgs, psfs, sky_variance=sky)
    for i in range(len(imgs)):
        one = measure_arrays(imgs[i], psfs[i], sky_variance=sky[i])
        assert one["flag"] == stack["flag"][i]
        # the same arithmetic per image: measured 8e-16 apart (rounding of the batched sums)
        for k in ("e1", "e2", "sigma", "e1_corr", "e2_corr", "R2"):
            np.testing.assert_allclose(one[k], stack[k][i], rtol=0, atol=1e-14, err_msg=k)


# --------------------------------------------------------------------------- interface


def test_outputs_shapes_dtypes_and_dataset():
    image, psf_image = _gaussian_pair(size=32)
    imgs = np.broadcast_to(image, (2, 3, 32, 32))
    r = measure_arrays(imgs, psf_image)
    assert set(r) == set(KEYS)
    for k in KEYS:
        assert r[k].shape == (2, 3)
        assert r[k].dtype == (np.uint32 if k == "flag" else np.float64)
    ds = measure(imgs, psf_image)
    assert ds.sizes == {"image_0": 2, "image_1": 3}
    assert set(ds.data_vars) == set(KEYS)
    assert ds["Mxx"].attrs["units"] == "pixel^2"
    assert all(ds.attrs[f"flag_{name}"] == bit for name, bit in FLAGS.items())
    np.testing.assert_array_equal(ds["e1"].values, r["e1"])

    import xarray as xr
    da = xr.DataArray(imgs, dims=("shear", "rotation", "y", "x"),
                      coords={"shear": [0, 1], "rotation": [0.0, 90.0, 180.0]})
    ds2 = measure(da, psf_image)
    assert ds2["e1"].dims == ("shear", "rotation")
    np.testing.assert_array_equal(ds2["rotation"].values, [0.0, 90.0, 180.0])


def test_flags_are_distinct_documented_bits():
    bits = list(FLAGS.values())
    assert len(set(bits)) == len(bits)
    assert all(b > 0 and b & (b - 1) == 0 for b in bits)
    assert set(FLAG_DOC) == set(FLAGS)


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("method", ["native", "galsim"])
def test_nan_and_empty_images_are_flagged(method):
    image, psf_image = _gaussian_pair(size=32)
    bad = image.copy()
    bad[3, 4] = np.nan
    stack = np.stack([image, bad, np.zeros_like(image)])
    r = measure_arrays(stack, psf_image, method=method)
    alone = measure_arrays(image, psf_image, method=method)
    assert r["flag"][0] == 0
    assert r["flag"][1] == FLAGS["NAN_INPUT"]
    assert r["flag"][2] & FLAGS["NO_FLUX"]
    for k in ("e1", "e1_corr", "R2", "flux"):
        assert np.isnan(r[k][1]) and np.isnan(r[k][2])
        np.testing.assert_allclose(r[k][0], alone[k], rtol=0, atol=1e-7)


def test_psf_with_non_positive_sum():
    image, psf_image = _gaussian_pair(size=32)
    with pytest.raises(InputError, match="positive sum"):
        measure_arrays(image, -psf_image)
    with pytest.raises(InputError, match="positive sum"):
        measure_arrays(image, np.zeros_like(psf_image))
    with pytest.raises(InputError, match="NaN"):
        measure_arrays(image, np.full_like(psf_image, np.nan))
    # per-image PSFs: only the image with the bad PSF loses its PSF correction
    psfs = np.stack([psf_image, -psf_image])
    r = measure_arrays(np.stack([image, image]), psfs)
    assert r["flag"][0] == 0 and r["flag"][1] == FLAGS["BAD_PSF"]
    assert np.isfinite(r["e1"][1]) and np.isnan(r["e1_corr"][1])
    g = measure_arrays(np.stack([image, image]), psfs, method="galsim")
    np.testing.assert_array_equal(g["flag"], r["flag"])


def test_shape_and_argument_errors():
    image, psf_image = _gaussian_pair(size=32)
    stack = np.stack([image] * 3)
    with pytest.raises(InputError, match="leading shape"):
        measure_arrays(stack, np.stack([psf_image] * 2))
    with pytest.raises(InputError, match="at least 2"):
        measure_arrays(image[0], psf_image)
    with pytest.raises(InputError, match="sky_variance"):
        measure_arrays(stack, psf_image, sky_variance=[1.0, 2.0])
    with pytest.raises(InputError, match="sky_variance"):
        measure_arrays(stack, psf_image, sky_variance=-1.0)
    with pytest.raises(InputError, match="method"):
        measure_arrays(stack, psf_image, method="ksb")


@pytest.mark.parametrize("method", ["native", "galsim"])
def test_galaxy_smaller_than_psf_is_flagged(method):
    """An image narrower than the PSF it is corrected for has R2 <= 0."""
    star = _draw(galsim.Gaussian(sigma=1.5), 32, method="no_pixel") * 1e3
    wide_psf = _draw(galsim.Gaussian(sigma=2.5), 32, method="no_pixel")
    r = measure_arrays(star, wide_psf, method=method)
    assert r["flag"] == FLAGS["SMALLER_THAN_PSF"]
    assert np.isfinite(r["e1"]) and np.isnan(r["e1_corr"]) and np.isnan(r["R2"])


def test_diverging_moments_are_flagged_like_galsim():
    """A galaxy far off the stamp centre: HSM's 15-pixel centroid-shift limit."""
    gal = galsim.Gaussian(sigma=2.0, flux=1e3).shift(25.0, 0.0)
    image = _draw(gal, 64, method="no_pixel")
    psf_image = _draw(galsim.Gaussian(sigma=1.0), 64, method="no_pixel")
    r = measure_arrays(image, psf_image)
    g = measure_arrays(image, psf_image, method="galsim")
    assert g["flag"] != 0
    assert r["flag"] == g["flag"] == FLAGS["MOMENTS_FAILED"]
    assert np.isnan(r["e1"])
