"""The Fourier kernel (shera_dask.kernel.reconvolution) against direct sums, analytic truth and its own invariances."""

import numpy as np
import pytest

from shera_dask import kernel
from shera_dask.fourier import dtft
from shera_dask.kernel import reconvolution
from shera_dask.psf import GaussianPSF, StampPSF

from analytic import gaussian_stamp
from kernel_reference import direct_dtft, wrapped_back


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
    predicted = (tf * dtft(image, qx, qy)).sum(axis=-3)
    # (the kernel skips frequencies where |G_T| < GT_NEGLIGIBLE, and so does the transfer function):
    # measured 5.6e-10 of the largest coefficient, bound ~3.6x that
    worst = np.abs(rfft - predicted).max() / np.abs(predicted).max()
    assert worst < 2e-9, f"max |rfft - predicted| = {worst:.2e} of the largest coefficient (measured 5.6e-10)"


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


@pytest.mark.parametrize("frame_turns", [True, False])
def test_opposite_shear_path_equals_the_general_jacobian_path(frame_turns, monkeypatch):
    """Variants read at turned output frequencies equal the same variants computed on their own."""
    rng = np.random.default_rng(8)
    image = gaussian_stamp((37, 44), 0.03, np.diag([0.12, 0.07]) ** 2) + 1e-3 * rng.normal(size=(37, 44))
    psf = gaussian_stamp((30, 26), 0.03, np.diag([0.05, 0.045]) ** 2)
    psf /= psf.sum()
    tpsf = GaussianPSF(0.9, 0.2)
    if not frame_turns:  # as for a target whose |G_T| lacks the 90-degree symmetry: galaxy turns only
        monkeypatch.setattr(reconvolution, "frame_turn_lookup", lambda k, turns: None)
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

# --------------------------------------------------------------------------------------------
# The band-limit check of this kernel: what it bounds, and that the bound is attained.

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
# Per-call overheads: the plan and the target's moments are cached by content.

def test_frequency_plans_are_cached_by_target_content(monkeypatch):
    from shera_dask.psf import KolmogorovPSF

    builds = []
    original = reconvolution.output_frequencies_with_aliases
    monkeypatch.setattr(reconvolution, "output_frequencies_with_aliases",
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
        monkeypatch.setattr(reconvolution, "GT_NEGLIGIBLE", 1e-15)
        reconvolution._PLANS_BY_TARGET.clear()
        full = kernel.reconvolve(psf, psf, target, jac, pixel_scale=0.03, size=31)
        monkeypatch.undo()
        reconvolution._PLANS_BY_TARGET.clear()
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


def test_psf_factor_cache_follows_the_psf_content():
    # the deconvolution factors of a PSF are kept between calls (images sharing a PSF): a PSF changed in
    # place, or another PSF, must not reuse them; the cached result is the uncached one
    image = gaussian_stamp(31, 0.03, np.diag([0.05, 0.03]), 100.0)
    psf = gaussian_stamp(31, 0.03, 0.003 * np.eye(2))
    psf /= psf.sum()
    target = GaussianPSF(0.8, 0.2)
    jac = kernel.jacobians([(0.02, 0.0), (0.0, -0.02)], (0.0, 90.0))
    args = dict(pixel_scale=0.03, size=15)
    reconvolution._PSF_FACTORS.clear()
    first = kernel.reconvolve(image, psf, target, jac, **args).images
    again = kernel.reconvolve(image, psf, target, jac, **args).images
    np.testing.assert_array_equal(again, first)
    wider = gaussian_stamp(31, 0.03, 0.004 * np.eye(2))
    psf[:] = wider / wider.sum()                       # same array object, new content
    changed = kernel.reconvolve(image, psf, target, jac, **args).images
    reconvolution._PSF_FACTORS.clear()
    fresh = kernel.reconvolve(image, psf, target, jac, **args).images
    np.testing.assert_array_equal(changed, fresh)
    assert np.abs(changed - first).max() > 1e-4 * first.max()
