"""The Fourier kernel against direct sums, analytic truth and its own invariances."""

import numpy as np
import pytest

from shera_dask import kernel
from shera_dask.psf import GaussianPSF, StampPSF

from analytic import gaussian_stamp


def wrapped_back(res, target, size):
    """What ``reconvolve`` subtracted from the central ``size`` x ``size`` stamp of its periodic grid."""
    terms = kernel.wrap_correction_terms(target, res.grid_size, size)
    return np.einsum("...t,tyx->...yx", res.wrap_coefficients, terms)


def direct_dtft(array, qx, qy):
    ny, nx = array.shape
    ys, xs = np.indices(array.shape)
    phase = np.exp(-1j * (np.multiply.outer(qx, xs - nx // 2) + np.multiply.outer(qy, ys - ny // 2)))
    return (phase * array).sum(axis=(-2, -1))


@pytest.mark.parametrize("shape", [(17, 17), (16, 23), (65, 51)])
def test_dtft_matches_direct_sum(shape):
    rng = np.random.default_rng(1)
    arr = rng.normal(size=shape)
    qx = rng.uniform(-4, 4, 50)  # outside [-pi, pi) too: the DTFT is periodic
    qy = rng.uniform(-4, 4, 50)
    exact = direct_dtft(arr, qx, qy)
    got = kernel.dtft(arr, qx, qy)
    assert np.abs(got - exact).max() <= 1e-8 * np.abs(arr).sum()


def test_jacobians_shear_and_rotation_conventions():
    g = (0.03, -0.04)
    jac = kernel.jacobians([g], [0.0, 90.0, 30.0])
    assert jac.shape == (1, 3, 2, 2)
    # pure shear is symmetric, area preserving, and maps x to (1 - g1) x - g2 y, scaled
    s = jac[0, 0]
    norm = 1 / np.sqrt(1 - g[0] ** 2 - g[1] ** 2)
    np.testing.assert_allclose(s, norm * np.array([[1 - g[0], -g[1]], [-g[1], 1 + g[0]]]), rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.linalg.det(jac[0]), 1.0, rtol=1e-14)
    # 90 degrees is exact: R(-90) has exact zeros and ones
    rot90 = kernel.jacobians([(0, 0)], [90.0])[0, 0]
    assert np.array_equal(rot90, np.array([[0.0, 1.0], [-1.0, 0.0]]))
    # rotating the galaxy counter-clockwise by 90 deg: observed (0, 1) comes from intrinsic (1, 0)
    assert np.array_equal(rot90 @ np.array([0.0, 1.0]), np.array([1.0, 0.0]))
    # convergence scales the whole map
    np.testing.assert_allclose(kernel.jacobians([g], [0.0], kappa=0.1)[0, 0], 0.9 * s, rtol=1e-15)


@pytest.mark.parametrize("bad", [[(0.7, 0.8)], [(np.nan, 0.0)], [0.1, 0.2, 0.3]])
def test_jacobians_reject_bad_shears(bad):
    from shera_dask.errors import InputError

    with pytest.raises(InputError):
        kernel.jacobians(bad, [0.0])


def test_transfer_function_is_the_kernel():
    """reconvolve = irfft of (transfer function x input DTFT), summed over aliases."""
    rng = np.random.default_rng(3)
    image = gaussian_stamp(41, 0.03, np.diag([0.1, 0.06]) ** 2) + 1e-3 * rng.normal(size=(41, 41))
    psf = gaussian_stamp(31, 0.03, 0.05**2 * np.eye(2))
    psf /= psf.sum()
    target = GaussianPSF(0.9, 0.2)
    jac = kernel.jacobians([(0.02, 0.01), (-0.05, 0.0)], [0.0, 90.0])
    grid = kernel.internal_grid_size(image.shape, jac, pixel_scale=0.03, target=target, size=15)
    res = kernel.reconvolve(image, psf, target, jac, pixel_scale=0.03, size=grid)
    assert res.grid_size == grid  # the stamp is the whole internal grid here
    tf, qx, qy, _ = kernel.transfer_function(psf, target, jac, pixel_scale=0.03, size=grid)
    periodic = res.images + wrapped_back(res, target, grid)
    rfft = np.fft.rfft2(np.fft.ifftshift(periodic, axes=(-2, -1)))
    predicted = (tf * kernel.dtft(image, qx, qy)).sum(axis=-3)
    # (the kernel skips frequencies where |G_T| < GT_NEGLIGIBLE, and so does the transfer function):
    # measured 5.6e-10 of the largest coefficient, bound ~3.6x that
    worst = np.abs(rfft - predicted).max() / np.abs(predicted).max()
    assert worst < 2e-9, f"max |rfft - predicted| = {worst:.2e} of the largest coefficient (measured 5.6e-10)"


def test_quarter_turn_classes_and_turned_stamps():
    jac = kernel.jacobians([(0.02, 0.01), (0.0, -0.03)], [0.0, 90.0, 180.0, 33.0]).reshape(-1, 2, 2)
    reps, rep_of, turns = kernel.quarter_turn_classes(jac)
    assert len(reps) == 4  # two shears x (0 and 33 degrees); 90 and 180 are turns of the 0-degree ones
    np.testing.assert_array_equal(turns.reshape(2, 4), [[0, 1, 2, 0], [0, 1, 2, 0]])
    for v in range(len(jac)):
        np.testing.assert_array_equal(jac[v], np.linalg.matrix_power(kernel._QUARTER_TURNS[3], turns[v])
                                      @ jac[reps[rep_of[v]]])
    rng = np.random.default_rng(2)
    stamp = rng.normal(size=(6, 9))
    q = rng.uniform(-1, 1, (2, 30))
    for t in range(4):
        turned = kernel.quarter_turned(stamp, t)
        assert t == 0 or (turned.shape[0] % 2 == 1 and turned.shape[1] % 2 == 1)
        # turning the stamp by 90 t turns its transform: DTFT_t(q) = DTFT(R(-90 t) q)
        rq = np.linalg.matrix_power(kernel._QUARTER_TURNS[3], t) @ q
        np.testing.assert_allclose(kernel.dtft(turned, *q), direct_dtft(stamp, rq[0], rq[1]), atol=1e-9)


def test_quarter_turn_path_equals_the_general_jacobian_path():
    rng = np.random.default_rng(4)
    image = gaussian_stamp((40, 33), 0.03, np.diag([0.12, 0.07]) ** 2) + 1e-3 * rng.normal(size=(40, 33))
    psf = gaussian_stamp((30, 26), 0.03, np.diag([0.05, 0.045]) ** 2)
    psf /= psf.sum()
    target = GaussianPSF(0.9, 0.2)
    jac = kernel.jacobians([(0.02, 0.01)], [0.0, 90.0, 270.0])[0]
    turned = kernel.reconvolve(image, psf, target, jac, pixel_scale=0.03, size=21).images
    # perturbing the Jacobians by 1e-10 defeats the grouping (which matches them to 1e-12)
    perturbed = jac * (1 + np.array([0, 1e-10, 3e-10]))[:, None, None]
    assert len(kernel.quarter_turn_classes(perturbed)[0]) == 3
    assert len(kernel.rotation_classes(perturbed)[0]) == 3
    general = kernel.reconvolve(image, psf, target, perturbed, pixel_scale=0.03, size=21).images
    assert np.abs(turned - general).max() <= 1e-9 * general.max()


def test_rotation_classes_pair_opposite_shears_through_turned_frequencies():
    from shera_dask.config import default_shears

    jac = kernel.jacobians(default_shears(), [0.0, 90.0]).reshape(-1, 2, 2)
    reps, rep_of, turns, frame = kernel.rotation_classes(jac)
    assert len(reps) == 7  # 14 shears in +/- pairs x 2 rotations
    qt = kernel._QUARTER_TURNS
    for v in range(len(jac)):
        np.testing.assert_allclose(qt[turns[v]] @ jac[v] @ qt[frame[v]].T, jac[reps[rep_of[v]]], atol=1e-12)
    # without 90-degree partners nothing is grouped
    assert len(kernel.rotation_classes(kernel.jacobians([(0.02, 0.01), (0.03, 0.0)], [0.0, 33.0]).reshape(-1, 2, 2))[0]) == 4


def test_frame_turn_lookup_finds_turned_frequencies_or_refuses():
    k = np.array([[u, v] for u in range(0, 4) for v in range(-3, 4) if u > 0 or v >= 0])  # a half plane
    lookup = kernel._frame_turn_lookup(k, [0, 1, 2, 3])
    for s, (index, conj) in lookup.items():
        turned = k @ kernel._QUARTER_TURNS[s].astype(int).T
        np.testing.assert_array_equal(np.where(conj[:, None], -k[index], k[index]), turned)
    assert kernel._frame_turn_lookup(k[k[:, 1] < 3], [1]) is None  # not closed under the turn
    assert kernel._frame_turn_lookup(k[k[:, 1] < 3], [0]) is not None


@pytest.mark.parametrize("frame_turns", [True, False])
def test_opposite_shear_path_equals_the_general_jacobian_path(frame_turns, monkeypatch):
    """Variants read at turned output frequencies equal the same variants computed on their own."""
    rng = np.random.default_rng(8)
    image = gaussian_stamp((37, 44), 0.03, np.diag([0.12, 0.07]) ** 2) + 1e-3 * rng.normal(size=(37, 44))
    psf = gaussian_stamp((30, 26), 0.03, np.diag([0.05, 0.045]) ** 2)
    psf /= psf.sum()
    tpsf = GaussianPSF(0.9, 0.2)
    if not frame_turns:  # as for a target whose |G_T| lacks the 90-degree symmetry: galaxy turns only
        monkeypatch.setattr(kernel, "_frame_turn_lookup", lambda k, turns: None)
    shears = [(0.03, -0.02), (-0.03, 0.02), (0.0, 0.04), (0.0, -0.04)]
    jac = kernel.jacobians(shears, [0.0, 90.0])
    grouped = kernel.reconvolve(image, psf, tpsf, jac, pixel_scale=0.03, size=25)
    for s in range(len(shears)):
        for r in range(2):
            alone = kernel.reconvolve(image, psf, tpsf, jac[s, r], pixel_scale=0.03, size=25)
            assert np.abs(grouped.images[s, r] - alone.images).max() <= 1e-9 * alone.images.max()
            np.testing.assert_allclose(grouped.band_limit_excess[s, r], alone.band_limit_excess, rtol=1e-6,
                                       atol=1e-12)
            np.testing.assert_allclose(grouped.total_flux[s, r], alone.total_flux, rtol=1e-12)


def test_ninety_degree_rotation_is_an_index_permutation():
    from shera_dask.catalog import open_catalog

    gal = open_catalog("cosmos26").galaxy(7)
    target = GaussianPSF(1.0, 0.2)
    jac = kernel.jacobians([(0.0, 0.0)], [0.0, 90.0, 180.0, 270.0])
    img = kernel.reconvolve(gal.image, gal.psf, target, jac, pixel_scale=0.03, size=21).images[0]
    peak = img[0].max()
    for r in range(1, 4):
        # arrays are [y, x] with y up (FITS): turning the sky counter-clockwise by 90 degrees takes
        # the pixel at (x, y) to (-y, x), which is numpy's rot90 with k = -1 (about the odd centre)
        assert np.abs(img[r] - np.rot90(img[0], k=-r)).max() <= 1e-9 * peak


def test_band_limit_flags_a_target_sharper_than_the_hst_psf():
    image = gaussian_stamp(61, 0.03, 0.15**2 * np.eye(2))
    psf = gaussian_stamp(41, 0.03, 0.06**2 * np.eye(2))
    psf /= psf.sum()
    jac = kernel.jacobians([(0.0, 0.0), (0.05, 0.0)], [0.0])
    broad = kernel.reconvolve(image, psf, GaussianPSF(1.0, 0.2), jac, pixel_scale=0.03, size=15)
    assert broad.band_limited.all() and (broad.band_limit_excess < 1e-6).all()
    sharp = kernel.reconvolve(image, psf, GaussianPSF(0.1, 0.04), jac, pixel_scale=0.03, size=31)
    assert not sharp.band_limited.any()
    # the bound on the pixel error (fraction of the flux) and the noise gain |G_T / G_C|
    assert (sharp.band_limit_excess > 1e-2).all() and (sharp.noise_gain > 2.0).all()
    assert np.isfinite(sharp.worst_wavenumber).all()
    nopd = kernel.reconvolve(image, psf, GaussianPSF(0.1, 0.04), jac, pixel_scale=0.03, size=31,
                             pseudo_deconvolve=False)
    assert np.isnan(nopd.band_limit_excess).all()


def test_output_flux_is_exact_whatever_the_truncation():
    rng = np.random.default_rng(5)
    image = rng.uniform(0, 1, size=(30, 44))  # flux everywhere, up to the edges
    psf = gaussian_stamp(25, 0.03, 0.05**2 * np.eye(2))
    psf /= psf.sum()
    target = StampPSF(gaussian_stamp(21, 0.25, 0.4**2 * np.eye(2)), 0.25)
    jac = kernel.jacobians([(0.04, -0.02)], [0.0, 37.0], kappa=0.05)
    res = kernel.reconvolve(image, psf, target, jac, pixel_scale=0.03, size=9)
    np.testing.assert_allclose(res.total_flux, image.sum() / 0.95**2, rtol=1e-12)
    assert (res.images.sum(axis=(-2, -1)) < res.total_flux).all()  # a 9-pixel stamp misses the wings


@pytest.mark.parametrize("grid, size", [(43, 29), (43, 43), (45, 31), (121, 81), (37, 1), (44, 30), (22, 21)])
def test_stamps_from_spectra_are_the_centre_of_the_inverse_fft(grid, size):
    """Both inversion paths (FFT on smooth sides, direct sums at the stamp's pixels on others) agree."""
    rng = np.random.default_rng(grid + size)
    images = rng.normal(size=(3, 2, grid, grid))
    spectra = np.fft.rfft2(np.fft.ifftshift(images, axes=(-2, -1)))
    start = grid // 2 - size // 2
    expected = images[..., start:start + size, start:start + size]
    got = kernel._stamps_from_spectra(spectra, grid, size)
    assert got.shape == (3, 2, size, size)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12 * np.abs(images).max())
    assert kernel._largest_prime_factor(grid) == {43: 43, 45: 5, 121: 11, 37: 37, 44: 11, 22: 11}[grid]


def test_internal_grid_holds_the_sheared_input_and_the_psf():
    target = GaussianPSF(1.0, 0.2)
    jac = kernel.jacobians([(0.05, 0.0)], [0.0, 45.0])
    n = kernel.internal_grid_size((543, 301), jac, pixel_scale=0.03, target=target, size=11)
    stretch = np.linalg.norm(np.linalg.inv(jac[0, 0]), 2)
    assert n % 2 == 1
    assert n * 0.2 >= 543 * 0.03 * stretch + 2 * kernel.WRAP_MARGIN_FWHM * 1.0
    assert kernel.internal_grid_size((21, 21), jac, pixel_scale=0.03, target=target, size=61) == 61


def test_big_input_does_not_wrap_into_a_small_stamp():
    """A stamp cut from a big input equals the same region of a big output: no periodic wrap-around."""
    rng = np.random.default_rng(11)
    image = gaussian_stamp(301, 0.03, 0.3**2 * np.eye(2)) + 0.002 * rng.uniform(size=(301, 301))
    psf = gaussian_stamp(41, 0.03, 0.05**2 * np.eye(2))
    psf /= psf.sum()
    target = GaussianPSF(0.8, 0.2)
    jac = kernel.jacobians([(0.03, -0.02)], [0.0])
    small = kernel.reconvolve(image, psf, target, jac, pixel_scale=0.03, size=15).images
    big = kernel.reconvolve(image, psf, target, jac, pixel_scale=0.03, size=101).images
    cut = slice(50 - 7, 50 + 8)
    assert np.abs(small - big[..., cut, cut]).max() <= 1e-9 * big.max()


def test_wrap_correction_removes_the_far_wings_that_fold_back():
    """At the 3-FWHM margin the Kolmogorov wings of the periodic copies still reach the stamp (~2e-4 of
    the peak); the second-order far-field correction leaves <1e-6, the first-order one (W times the flux
    alone) several times more (measured vs a 14-FWHM margin: 7.4e-7 and 6.2e-7 corrected, 5.4e-6 and
    2.0e-6 to first order, 2.5e-4 and 2.1e-4 without; bounds 2x)."""
    from shera_dask.catalog import open_catalog
    from shera_dask.psf import KolmogorovPSF

    target = KolmogorovPSF(0.8, 0.2)
    jac = kernel.jacobians([(0.05, 0.0), (0.0, 0.05)], [0.0, 90.0])
    cat = open_catalog("cosmos26")
    for i, bound in ((1, 1.5e-6), (3, 1.25e-6)):
        gal = cat.galaxy(i)
        kw = dict(pixel_scale=0.03, size=23)
        res = kernel.reconvolve(gal.image, gal.psf, target, jac, **kw)
        far = kernel.reconvolve(gal.image, gal.psf, target, jac, wrap_margin=14.0, **kw).images
        uncorrected = res.images + wrapped_back(res, target, 23)
        first_order = uncorrected - res.total_flux[..., None, None] * kernel.wrap_correction(target, res.grid_size, 23)
        peak = far.max()
        assert np.abs(res.images - far).max() <= bound * peak
        assert np.abs(first_order - far).max() > 1.5 * bound * peak
        assert np.abs(uncorrected - far).max() > 1e-4 * peak
    # nothing wraps for a target stamp smaller than the grid, and the correction is then exactly 0
    stamp = StampPSF(gaussian_stamp(21, 0.2, 0.4**2 * np.eye(2)), 0.2)
    np.testing.assert_allclose(kernel.wrap_correction(stamp, 41, 23), 0.0, atol=1e-15)
    # a stamp target wider than the grid folds back exactly by its own pixels
    wide = StampPSF(gaussian_stamp(61, 0.2, 1.5**2 * np.eye(2)), 0.2)
    folded = np.zeros((41, 41))
    for y in range(61):
        for x in range(61):
            folded[(y - 30 + 20) % 41, (x - 30 + 20) % 41] += wide.array[y, x]
    np.testing.assert_allclose(kernel.wrap_correction(wide, 41, 23), (folded - wide.array[10:51, 10:51])[9:32, 9:32],
                               rtol=0, atol=1e-12)


def test_wrap_correction_follows_the_galaxy_centroid_and_size():
    """The wrapped light of an off-centre elliptical galaxy, rotated by quarter and non-quarter turns and
    sheared: the centroid and second-moment terms take the error from ~4e-6 (first order) to ~2.5e-7 of
    the peak, for Kolmogorov and Moffat wings (measured vs a 14-FWHM margin: 2.6e-7 / 3.8e-6 Kolmogorov,
    2.3e-7 / 3.9e-6 Moffat; bound 2x)."""
    from shera_dask.psf import KolmogorovPSF, MoffatPSF

    image = gaussian_stamp(101, 0.03, np.array([[0.35, 0.1], [0.1, 0.2]]) ** 2, centre=(0.25, -0.15))
    psf = gaussian_stamp(41, 0.03, 0.05**2 * np.eye(2))
    psf /= psf.sum()
    jac = kernel.jacobians([(0.05, 0.0), (-0.03, 0.04)], [0.0, 90.0, 30.0])
    kw = dict(pixel_scale=0.03, size=25)
    for target in (KolmogorovPSF(0.8, 0.2), MoffatPSF(0.7, 0.2, beta=2.5)):
        res = kernel.reconvolve(image, psf, target, jac, **kw)
        far = kernel.reconvolve(image, psf, target, jac, wrap_margin=14.0, **kw).images
        first_order = (res.images + wrapped_back(res, target, 25)
                       - res.total_flux[..., None, None] * kernel.wrap_correction(target, res.grid_size, 25))
        peak = far.max()
        assert np.abs(res.images - far).max() <= 5e-7 * peak
        assert np.abs(first_order - far).max() > 2e-6 * peak
    with pytest.raises(ValueError, match="stamp side must be in 1..grid"):
        kernel.wrap_correction_terms(target, 41, 43)
    # the weights are the sheared deconvolved galaxy's moments (flux, centroid, raw second moments, output
    # pixels): analytic for a stamp wide enough that its truncation is negligible
    wide = gaussian_stamp(241, 0.03, np.array([[0.35, 0.1], [0.1, 0.2]]) ** 2, centre=(0.25, -0.15))
    res = kernel.reconvolve(wide, psf, target, jac, **kw)
    flux = res.total_flux.reshape(-1)
    coef = res.wrap_coefficients.reshape(-1, 6)
    inv = np.linalg.inv(jac.reshape(-1, 2, 2))
    centre = np.einsum("vij,j->vi", inv, [0.25, -0.15]) / 0.2
    np.testing.assert_allclose(-coef[:, 1:3] / flux[:, None], centre, rtol=0, atol=1e-9)
    cov = np.einsum("vij,jk,vlk->vil", inv, np.array([[0.35, 0.1], [0.1, 0.2]]) ** 2 - 0.05**2 * np.eye(2), inv) / 0.04
    np.testing.assert_allclose(2 * coef[:, 3] / flux - centre[:, 0] ** 2, cov[:, 0, 0], rtol=1e-9)
    np.testing.assert_allclose(coef[:, 4] / flux - centre[:, 0] * centre[:, 1], cov[:, 0, 1], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(2 * coef[:, 5] / flux - centre[:, 1] ** 2, cov[:, 1, 1], rtol=1e-9)


# --------------------------------------------------------------------------------------------
# The band-limit check of this kernel (issue 11): what it bounds, and that the bound is attained.

def test_band_limit_bound_is_attained_by_a_point_source():
    """A point source seen through the HST PSF: the output must be the target PSF itself.

    Its transform is 1 at every frequency, so the kernel's only error is the factor Y where the
    division by Y is not undone; at the centre pixel it sums to the bound ``band_limit_excess``.
    """
    psf = gaussian_stamp(41, 0.03, 0.06**2 * np.eye(2))
    psf /= psf.sum()
    target = StampPSF(gaussian_stamp(31, 0.04, 0.04**2 * np.eye(2)), 0.04)  # sharper than the HST PSF
    jac = kernel.jacobians([(0.0, 0.0), (0.05, -0.02)], [0.0, 33.0])
    res = kernel.reconvolve(psf, psf, target, jac, pixel_scale=0.03, size=31, band_limit_tol=np.inf)
    truth = target.array  # a sheared point is a point
    error = np.abs(res.images - truth).max(axis=(-2, -1))
    assert (res.band_limit_excess > 1e-3).all() and not res.band_limited.any()  # via the noise gain
    np.testing.assert_allclose(error, res.band_limit_excess, rtol=1e-3)
    # the largest term sits where |G_C(A^-T k)| < 0.2 (Y < Y_FLOOR), far out
    q = np.einsum("srji,srj->sri", np.linalg.inv(jac), res.worst_wavenumber)
    assert (np.exp(-0.5 * (0.06 * np.hypot(q[..., 0], q[..., 1])) ** 2) < 0.2).all()


def test_band_limit_bound_without_undivided_frequencies_is_zero():
    """Where Y >= Y_FLOOR everywhere the target has power, the division is exact: no band-limit error."""
    psf = gaussian_stamp(41, 0.03, 0.06**2 * np.eye(2))
    psf /= psf.sum()
    target = StampPSF(gaussian_stamp(31, 0.2, 0.3**2 * np.eye(2)), 0.2)
    jac = kernel.jacobians([(0.05, -0.02)], [0.0])
    res = kernel.reconvolve(psf, psf, target, jac, pixel_scale=0.03, size=31)
    assert (res.band_limit_excess == 0).all() and np.isnan(res.worst_wavenumber).all()
    assert res.band_limited.all() and (res.noise_gain <= 1 + 1e-9).all()
    # exact up to the frequencies with |G_T| < GT_NEGLIGIBLE, which the kernel does not evaluate
    assert np.abs(res.images - target.array).max() <= 1e-9 * target.array.max() + res.truncation_bound


def test_noise_gain_is_the_largest_ratio_of_target_to_hst_transform():
    """noise_gain = max |G_T(k) / G_C(A^-T k)| (independent direct sums), flagged above 1."""
    psf = gaussian_stamp(41, 0.03, np.diag([0.06, 0.05]) ** 2)
    psf /= psf.sum()
    jac = kernel.jacobians([(0.04, 0.0)], [0.0])[0, 0]
    for sigma, flagged in ((0.3, False), (0.045, True)):
        target = StampPSF(gaussian_stamp(41, 0.04, sigma**2 * np.eye(2)), 0.04)
        res = kernel.reconvolve(psf, psf, target, jac, pixel_scale=0.03, size=41, band_limit_tol=np.inf)
        n = res.grid_size
        kx = 2 * np.pi * np.fft.rfftfreq(n) / 0.04
        ky = 2 * np.pi * np.fft.fftfreq(n) / 0.04
        kxx, kyy = np.meshgrid(kx, ky)
        inv_t = np.linalg.inv(jac).T
        qx = (inv_t[0, 0] * kxx + inv_t[0, 1] * kyy) * 0.03
        qy = (inv_t[1, 0] * kxx + inv_t[1, 1] * kyy) * 0.03
        gc = direct_dtft(psf, qx, qy)
        gt = direct_dtft(target.array, kxx * 0.04, kyy * 0.04)
        y = 1 / (1 + np.abs(0.5 / gc) ** 20)
        ratio = np.where(y >= kernel.Y_FLOOR, np.abs(gt / gc), np.abs(gt) * y / np.abs(gc))
        np.testing.assert_allclose(res.noise_gain, ratio.max(), rtol=1e-7)
        assert bool(res.band_limited) is not flagged


# --------------------------------------------------------------------------------------------
# Per-call overheads (issue 13): the plan and the target's moments are cached by content.

def test_frequency_plans_are_cached_by_target_content(monkeypatch):
    from shera_dask.psf import KolmogorovPSF

    builds = []
    original = kernel._output_frequencies_with_aliases
    monkeypatch.setattr(kernel, "_output_frequencies_with_aliases",
                        lambda target, size: builds.append(size) or original(target, size))
    rng = np.random.default_rng(12)
    image = gaussian_stamp(33, 0.03, 0.1**2 * np.eye(2)) + 1e-3 * rng.normal(size=(33, 33))
    psf = gaussian_stamp(25, 0.03, 0.05**2 * np.eye(2))
    psf /= psf.sum()
    jac = kernel.jacobians([(0.02, 0.01)], [0.0, 90.0])
    stamp = gaussian_stamp(25, 0.25, 0.5**2 * np.eye(2)) + 1e-4 * rng.uniform(size=(25, 25))
    first = kernel.reconvolve(image, psf, StampPSF(stamp, 0.25), jac, pixel_scale=0.03, size=15)
    n = len(builds)
    assert n == 1
    again = kernel.reconvolve(image, psf, StampPSF(stamp.copy(), 0.25), jac, pixel_scale=0.03, size=15)
    assert len(builds) == n  # a new object with the same pixels: the same plan
    assert np.array_equal(first.images, again.images)
    changed = stamp.copy()
    changed[3, 4] += 1e-12
    kernel.reconvolve(image, psf, StampPSF(changed, 0.25), jac, pixel_scale=0.03, size=15)
    assert len(builds) == n + 1  # other pixels: another plan
    for target, new in ((KolmogorovPSF(0.7, 0.2), 1), (KolmogorovPSF(0.7, 0.2), 0),
                        (KolmogorovPSF(0.7, 0.2, g1=0.01), 1), (KolmogorovPSF(0.71, 0.2), 1)):
        before = len(builds)
        kernel.reconvolve(image, psf, target, jac, pixel_scale=0.03, size=15)
        assert len(builds) - before == new, target.describe()
    assert kernel.canonical_target(StampPSF(stamp, 0.25)) is kernel.canonical_target(StampPSF(stamp, 0.25))


def test_truncation_bound_bounds_the_frequencies_not_evaluated(monkeypatch):
    """Dropping |G_T| < GT_NEGLIGIBLE changes any pixel by at most truncation_bound of the flux."""
    psf = gaussian_stamp(41, 0.03, 0.06**2 * np.eye(2))
    psf /= psf.sum()
    jac = kernel.jacobians([(0.05, -0.02)], [0.0, 33.0])
    for target in (GaussianPSF(0.6, 0.2), StampPSF(gaussian_stamp(31, 0.2, 0.3**2 * np.eye(2)), 0.2)):
        # a point source: its transform is 1 everywhere, the worst case for the bound
        res = kernel.reconvolve(psf, psf, target, jac, pixel_scale=0.03, size=31)
        monkeypatch.setattr(kernel, "GT_NEGLIGIBLE", 1e-15)
        kernel._PLANS_BY_TARGET.clear()
        full = kernel.reconvolve(psf, psf, target, jac, pixel_scale=0.03, size=31)
        monkeypatch.undo()
        kernel._PLANS_BY_TARGET.clear()
        assert 0 < res.truncation_bound <= kernel.GT_NEGLIGIBLE  # each dropped mode < GT_NEGLIGIBLE
        assert full.truncation_bound < 1e-14
        change = np.abs(res.images - full.images).max()
        assert 0 < change <= res.truncation_bound + 1e-12


def test_kernel_equals_its_plain_per_variant_form():
    """Grouped classes, frame turns, conjugation and the compiled assembly equal a plain evaluation."""
    from shera_dask.catalog import open_catalog
    from shera_dask.psf import KolmogorovPSF

    from kernel_reference import reference_reconvolve

    gal = open_catalog("cosmos26").galaxy(3)
    jac = kernel.jacobians([(0.05, 0.0), (-0.05, 0.0), (0.02, -0.04)], [0.0, 90.0, 33.0])
    for target in (KolmogorovPSF(0.8, 0.2), KolmogorovPSF(0.6, 0.2, g1=0.03)):
        ours = kernel.reconvolve(gal.image, gal.psf, target, jac, pixel_scale=0.03, size=31).images
        ref = reference_reconvolve(gal.image, gal.psf, target, jac, pixel_scale=0.03, size=31)
        assert np.abs(ours - ref).max() <= 1e-9 * np.abs(ref).max()


def test_dtft_stack_matches_direct_sums_of_each_stamp():
    """Stamps of different (odd and even) shapes in one NUFFT: each one's own DTFT, centre at n//2."""
    rng = np.random.default_rng(8)
    stamps = [rng.normal(size=shape) for shape in ((17, 17), (16, 23), (9, 30), (31, 12))]
    qx, qy = rng.uniform(-4, 4, 60), rng.uniform(-4, 4, 60)
    got = kernel.dtft_stack(stamps, qx, qy)
    assert got.shape == (4, 60)
    for stamp, row in zip(stamps, got):
        assert np.abs(row - direct_dtft(stamp, qx, qy)).max() <= 1e-9 * np.abs(stamp).sum()


@pytest.mark.parametrize("threshold, exponent", [(0.3, 8.0), (0.7, 40.0)])
def test_threshold_and_exponent_reach_the_filter_and_the_kernel(threshold, exponent):
    """Y = 1 / (1 + |threshold / G_C|^exponent) with the given parameters, and reconvolve uses them."""
    rng = np.random.default_rng(3)
    gc = rng.uniform(0.0, 1.0, 200) * np.exp(1j * rng.uniform(0, 2 * np.pi, 200))
    y = kernel.pseudo_deconvolution_filter(gc, threshold=threshold, exponent=exponent)
    np.testing.assert_allclose(y, 1 / (1 + np.abs(threshold / gc) ** exponent), rtol=1e-12, atol=1e-300)
    image = gaussian_stamp(41, 0.03, np.diag([0.1, 0.06]) ** 2) + 1e-3 * rng.normal(size=(41, 41))
    psf = gaussian_stamp(61, 0.03, 0.2**2 * np.eye(2))    # broad: Y < 1 inside the target band
    psf /= psf.sum()
    target = GaussianPSF(0.9, 0.2)
    jac = kernel.jacobians([(0.02, 0.01)], [0.0, 90.0])
    grid = kernel.internal_grid_size(image.shape, jac, pixel_scale=0.03, target=target, size=15)
    kw = dict(pixel_scale=0.03, size=grid, band_limit_tol=1.0, noise_gain_tol=np.inf)
    res = kernel.reconvolve(image, psf, target, jac, threshold=threshold, exponent=exponent, **kw)
    tf, qx, qy, _ = kernel.transfer_function(psf, target, jac, pixel_scale=0.03, size=grid, threshold=threshold,
                                             exponent=exponent)
    periodic = res.images + wrapped_back(res, target, grid)
    rfft = np.fft.rfft2(np.fft.ifftshift(periodic, axes=(-2, -1)))
    predicted = (tf * kernel.dtft(image, qx, qy)).sum(axis=-3)
    assert np.abs(rfft - predicted).max() < 2e-9 * np.abs(predicted).max()
    default = kernel.reconvolve(image, psf, target, jac, **kw)
    assert np.abs(default.images - res.images).max() > 1e-4 * np.abs(res.images).max()


@pytest.mark.parametrize("size", [15, 16])
def test_wrap_margin_none_is_the_periodic_stamp(size):
    """wrap_margin=None: the stamp itself is the periodic grid (SHERA's and GalSim's convention): the
    closed-form Gaussian summed over the stamp's periods, to 3e-9 of the peak (measured 6.8e-10),
    and 5.7e-3 away from the sky's cut-out that the default margin gives."""
    p_c, p_t, sig_t = 0.03, 0.2, 0.35
    cov_f = np.diag([0.35**2, 0.2**2])
    image = gaussian_stamp((128, 140), p_c, cov_f + 0.05**2 * np.eye(2), flux=1000.0)
    psf = gaussian_stamp((65, 51), p_c, 0.05**2 * np.eye(2))
    psf /= psf.sum()
    target = StampPSF(gaussian_stamp(41, p_t, sig_t**2 * np.eye(2)), p_t)
    jac = kernel.jacobians([(0.05, 0.0), (0.03, 0.03)], [0.0, 33.0])
    periodic = kernel.reconvolve(image, psf, target, jac, pixel_scale=p_c, size=size, wrap_margin=None).images
    sky = kernel.reconvolve(image, psf, target, jac, pixel_scale=p_c, size=size).images
    period = size * p_t
    for v, a in enumerate(jac.reshape(-1, 2, 2)):
        inv = np.linalg.inv(a)
        cov = inv @ cov_f @ inv.T + sig_t**2 * np.eye(2)
        truth = sum(gaussian_stamp(size, p_t, cov, flux=1000.0, centre=(i * period, j * period))
                    for i in range(-3, 4) for j in range(-3, 4))
        got = periodic.reshape(-1, size, size)[v]
        assert np.abs(got - truth).max() <= 3e-9 * truth.max()
        assert np.abs(sky.reshape(-1, size, size)[v] - truth).max() > 1e-3 * truth.max()


def test_psf_factor_cache_follows_the_psf_content():
    # the deconvolution factors of a PSF are kept between calls (images sharing a PSF): a PSF changed in
    # place, or another PSF, must not reuse them; the cached result is the uncached one
    image = gaussian_stamp(31, 0.03, np.diag([0.05, 0.03]), 100.0)
    psf = gaussian_stamp(31, 0.03, 0.003 * np.eye(2))
    psf /= psf.sum()
    target = GaussianPSF(0.8, 0.2)
    jac = kernel.jacobians([(0.02, 0.0), (0.0, -0.02)], (0.0, 90.0))
    args = dict(pixel_scale=0.03, size=15)
    kernel._PSF_FACTORS.clear()
    first = kernel.reconvolve(image, psf, target, jac, **args).images
    again = kernel.reconvolve(image, psf, target, jac, **args).images
    np.testing.assert_array_equal(again, first)
    wider = gaussian_stamp(31, 0.03, 0.004 * np.eye(2))
    psf[:] = wider / wider.sum()                       # same array object, new content
    changed = kernel.reconvolve(image, psf, target, jac, **args).images
    kernel._PSF_FACTORS.clear()
    fresh = kernel.reconvolve(image, psf, target, jac, **args).images
    np.testing.assert_array_equal(changed, fresh)
    assert np.abs(changed - first).max() > 1e-4 * first.max()
