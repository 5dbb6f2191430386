"""Tests of shera_dask.noise.propagation: correlated noise through the kernel, its power and correlation.

Statistical tests compare against analytic expectations with errors that are
either analytic (Gaussian / Poisson moments, Bartlett's formula for correlation
estimates) or measured from the realisations themselves; each has a negative
control showing that the statistic does detect a wrong model.
"""

import numpy as np
import pytest
from propagated_noise import accept, binned_chi2, predictions, stamp_power, through_kernel
from scipy import stats

from shera_dask import noise as N
from shera_dask.errors import InputError


def test_correlation_power_triangle_weights_are_exact():
    """n_x n_y P_w(q) is exactly E|DTFT[N](q)|^2 = e^H C e for the stamp's covariance C."""
    xi = N.cosmos_correlation(1.0)
    ny, nx = 10, 14
    yy, xx = np.mgrid[:ny, :nx]
    yy, xx = yy.ravel() - ny // 2, xx.ravel() - nx // 2
    C = xi[40 + yy[:, None] - yy[None, :], 40 + xx[:, None] - xx[None, :]]
    rng = np.random.default_rng(0)
    qx, qy = rng.uniform(-np.pi, np.pi, (2, 7))
    e = np.exp(-1j * (qx[:, None] * xx[None, :] + qy[:, None] * yy[None, :]))
    exact = np.einsum("jp,pq,jq->j", e.conj(), C, e).real
    got = ny * nx * N.correlation_power(xi, qx, qy, (ny, nx))
    np.testing.assert_allclose(got, exact, rtol=1e-12, atol=1e-12 * exact.max())
    # the unweighted (infinite-stamp) version differs at this small size
    assert np.max(np.abs(ny * nx * N.correlation_power(xi, qx, qy) - exact) / exact) > 0.05


def test_cross_power_is_exact():
    """E[D(q_a) D(q_b)^*] = e_a^H C e_b for the stamp's covariance C, for q_a != q_b (aliases)."""
    xi = N.cosmos_correlation(1.0)
    ny, nx = 9, 12
    yy, xx = np.mgrid[:ny, :nx]
    yy, xx = yy.ravel() - ny // 2, xx.ravel() - nx // 2
    C = xi[40 + yy[:, None] - yy[None, :], 40 + xx[:, None] - xx[None, :]]
    rng = np.random.default_rng(1)
    qa = rng.uniform(-np.pi, np.pi, (2, 6))
    qb = qa + np.array([[2 * np.pi / 3, 0.0, 1e-12, 0.4, -2.0, 2 * np.pi]] * 2)
    ea = np.exp(-1j * (qa[0][:, None] * xx + qa[1][:, None] * yy))
    eb = np.exp(-1j * (qb[0][:, None] * xx + qb[1][:, None] * yy))
    exact = np.einsum("jp,pq,jq->j", ea, C, eb.conj())
    got = N.cross_power(xi, qa[0], qa[1], qb[0], qb[1], (ny, nx))
    np.testing.assert_allclose(got, exact, rtol=0, atol=1e-10 * np.abs(exact).max())
    same = N.cross_power(xi, qa[0], qa[1], qa[0], qa[1], (ny, nx))
    np.testing.assert_allclose(same.real, ny * nx * N.correlation_power(xi, qa[0], qa[1], (ny, nx)),
                               rtol=1e-10)


def test_propagation_through_aliased_kernel():
    """An undersampled analytic target: the kernel sums 25 aliases; the prediction includes them."""
    from shera_dask import kernel
    from shera_dask.psf import GaussianPSF

    y, x = np.mgrid[-15:16, -15:16]
    psf = np.exp(-(x * x + y * y) / 2.0)
    psf /= psf.sum()
    target = GaussianPSF(fwhm=0.1, scale=0.06)
    jac = kernel.jacobians([(0.3, 0.0)], [0.0, 30.0])
    M, n, R = 32, 128, 200
    T, qx, qy, _ = kernel.transfer_function(psf, target, jac, pixel_scale=0.03, size=M)
    assert T.shape[-3] > 1
    xi = N.cosmos_correlation(1.0)
    _, pred, _ = predictions(kernel, psf, target, jac, xi, M)
    # without the aliases (the first slice holds the unaliased frequencies)
    Tb, qxb, qyb, _ = kernel.transfer_function(psf, target, jac, pixel_scale=0.03, size=4 * M)
    big_u = N.propagated_noise_power(xi, Tb[..., :1, :, :], qxb[..., :1, :, :], qyb[..., :1, :, :])
    unaliased = N.cropped_noise_power(N.output_correlation(big_u, 4 * M), M)
    rng = np.random.default_rng(31)
    fields = np.stack([N.correlated_noise((n, n), xi, rng) for _ in range(R)])
    outs = through_kernel(kernel, psf, target, jac, fields, M)
    ref = kernel.reconvolve(fields[0], psf, target, jac, pixel_scale=0.03, size=M, band_limit_tol=1.0).images
    np.testing.assert_allclose(outs[0], ref, rtol=0, atol=1e-8 * np.abs(ref).max())
    pw = stamp_power(outs)
    for r in range(2):
        keep = pred[0, r] > 1e-6 * pred[0, r].max()
        chi2, nb = binned_chi2(pw[:, 0, r], pred[0, r], M, keep)
        assert chi2 < accept(nb, 2), (r, chi2, nb)
        # negative control: leaving the aliases out (up to 30% of the power near Nyquist) is rejected
        chi2_u, _ = binned_chi2(pw[:, 0, r], unaliased[0, r], M, keep)
        assert chi2_u > accept(nb, 2), (r, chi2_u)


def _quadrupole_terms(power, M, keep):
    """(cos 2phi, sin 2phi) moments of the power over the kept modes (..., 2), and its sum (...)."""
    ky = np.fft.fftfreq(M)[:, None] * np.ones((1, M // 2 + 1))
    kx = np.fft.rfftfreq(M)[None, :] * np.ones((M, 1))
    phi = np.arctan2(ky, kx)
    w = keep & (np.hypot(kx, ky) > 0)
    return (np.stack([(power * w * np.cos(2 * phi)).sum(axis=(-2, -1)),
                      (power * w * np.sin(2 * phi)).sum(axis=(-2, -1))], axis=-1),
            (power * w).sum(axis=(-2, -1)))


def _quadrupole(power, M, keep):
    """(cos 2phi, sin 2phi) moments of the power over the kept modes, normalised by its sum."""
    moments, total = _quadrupole_terms(power, M, keep)
    return moments / total[..., None]


def _quadrupole_of_mean(power_samples, M, keep):
    """The quadrupole of the mean power of R samples (R, M, M//2+1) and its standard error (2,).

    The ratio of the mean moments to the mean sum, not the mean of the per-sample ratios: that
    one is biased (measured: +1.4..+3.5 sigma on the cos 2phi component at 300 realisations, +4.6
    at 600, against -1.5..+1.5 for this one); the error is the delta method's.
    """
    moments, total = _quadrupole_terms(power_samples, M, keep)
    q = moments.mean(axis=0) / total.mean()
    linear = (moments - q * total[:, None]) / total.mean()
    return q, linear.std(axis=0, ddof=1) / np.sqrt(len(total))


def test_propagated_power_matches_kernel_output(propagated):
    """Binned power (annuli x orientation sectors) and its quadrupole vs the prediction, per variant."""
    P = propagated
    M = P["M"]
    pw = stamp_power(P["outs"])                         # (R, S, Rot, M, M//2+1)
    S, Rot = P["pred"].shape[:2]
    for s in range(S):
        for r in range(Rot):
            pred = P["pred"][s, r]
            keep = pred > 1e-6 * pred.max()
            chi2, nb = binned_chi2(pw[:, s, r], pred, M, keep)
            assert chi2 < accept(nb, S * Rot), (s, r, chi2, nb)
            # negative controls: a 5% amplitude error, and the periodic power without the cut-out's
            # Fejer smoothing, are rejected
            chi2_5, _ = binned_chi2(pw[:, s, r], 1.05 * pred, M, keep)
            assert chi2_5 > accept(nb, S * Rot), (s, r, chi2_5)
            chi2_p, _ = binned_chi2(pw[:, s, r], P["periodic"][s, r], M, keep)
            assert chi2_p > stats.chi2.ppf(1 - 1e-12, nb), (s, r, chi2_p)


def test_propagated_shear_is_seen_in_the_power(propagated_anisotropic):
    """The shear of the noise: with a correlation function whose spectrum falls steeply inside the
    pass band the power's quadrupole is predicted per variant and the shear-free prediction is
    excluded.  (For COSMOS noise the sheared and unsheared output powers differ by < 1% in the
    quadrupole, below this test's reach.)

    At 500 realisations (measured): shear-free chi^2 >= 249 (bound: the 1 - 1e-12 quantile, 96),
    quadrupole |z| <= 1.35 (bound 4) and shear-free quadrupole |z| >= 12.8 in every variant (bound 8);
    at the former 300 realisations with the mean of per-realisation quadrupoles they were 171, 3.5
    (that estimator's bias) and 8.0; at 150, 90 and 4.35."""
    P = propagated_anisotropic
    M = P["M"]
    pw = stamp_power(P["outs"])
    S, Rot = P["pred"].shape[:2]
    for s in range(S):
        for r in range(Rot):
            pred = P["pred"][s, r]
            keep = pred > 1e-6 * pred.max()
            chi2, nb = binned_chi2(pw[:, s, r], pred, M, keep)
            assert chi2 < accept(nb, S * Rot), (s, r, chi2, nb)
            chi2_0, _ = binned_chi2(pw[:, s, r], P["pred0"], M, keep)
            assert chi2_0 > stats.chi2.ppf(1 - 1e-12, nb), (s, r, chi2_0)
            q, err = _quadrupole_of_mean(pw[:, s, r], M, keep)
            z = (q - _quadrupole(pred, M, keep)) / err
            z0 = (q - _quadrupole(P["pred0"], M, keep)) / err
            assert np.all(np.abs(z) < 4), (s, r, z)
            assert np.max(np.abs(z0)) > 8, (s, r, z0)


def test_propagated_variance_and_correlation(propagated):
    P = propagated
    M = P["M"]
    summ = N.noise_summary(P["periodic"])
    outs = P["outs"]
    # per-pixel variance (zero-mean noise: mean of squares), error from the realisation scatter
    per_real = np.mean(outs ** 2, axis=(-2, -1))          # (R, S, Rot)
    meas = per_real.mean(axis=0)
    err = per_real.std(axis=0, ddof=1) / np.sqrt(per_real.shape[0])
    assert np.all(np.abs(meas - summ["noise_variance"]) < 4 * err), (meas, summ["noise_variance"], err)
    # the periodic M grid samples the same P_out as the 4M grid: its correlation function is the
    # 4M one wrapped onto M (the COSMOS tail reaches beyond M/2 at the 1e-3 level)
    xi_out = N.output_correlation(P["periodic"])
    xi_big = np.fft.ifftshift(N.output_correlation(P["big"], 4 * M), axes=(-2, -1))
    wrapped = np.fft.fftshift(xi_big.reshape(xi_big.shape[:-2] + (4, M, 4, M)).sum(axis=(-4, -2)), axes=(-2, -1))
    np.testing.assert_allclose(xi_out, wrapped, rtol=0, atol=1e-9 * summ["noise_variance"].max())
    np.testing.assert_allclose(xi_out[..., M // 2, M // 2], summ["noise_variance"], rtol=1e-12)
    # lag (0, 1), averaged over the pixel pairs inside the stamp
    lag = np.mean(outs[..., :, :-1] * outs[..., :, 1:], axis=(-2, -1))
    assert np.all(np.abs(lag.mean(0) - xi_out[..., M // 2, M // 2 + 1])
                  < 4 * lag.std(0, ddof=1) / np.sqrt(lag.shape[0]))
    assert np.all(summ["noise_power_max"] >= summ["noise_variance"])


def test_cropped_noise_power_is_exact():
    """cropped_noise_power = e^H C e for the cut-out's covariance, at every DFT frequency."""
    L, size = 21, 6
    c = L // 2
    xi = np.zeros((L, L))
    for dy in range(-3, 4):
        for dx in range(-3, 4):
            xi[c + dy, c + dx] = np.exp(-(dx * dx + 0.5 * dy * dy + 0.3 * dx * dy) / 3)
    yy, xx = np.mgrid[:size, :size]
    yy, xx = yy.ravel(), xx.ravel()
    C = xi[c + yy[:, None] - yy[None, :], c + xx[:, None] - xx[None, :]]
    ky = 2 * np.pi * np.fft.fftfreq(size)
    kx = 2 * np.pi * np.fft.rfftfreq(size)
    e = np.exp(-1j * (kx[None, :, None] * xx + ky[:, None, None] * yy))      # (size, size//2+1, pix)
    exact = np.einsum("ijp,pq,ijq->ij", e.conj(), C, e).real
    np.testing.assert_allclose(N.cropped_noise_power(xi, size), exact, rtol=0, atol=1e-12 * exact.max())
    with pytest.raises(InputError, match="side >= 11"):
        N.cropped_noise_power(xi[6:-6, 6:-6], size)


def test_transfer_application_matches_reconvolve(propagated):
    P = propagated
    kernel = P["kernel"]
    mine = through_kernel(kernel, P["psf"], P["target"], P["jac"], P["field"], P["M"], eps=1e-13)
    ref = kernel.reconvolve(P["field"], P["psf"], P["target"], P["jac"], pixel_scale=0.03, size=P["M"]).images
    # both are finufft type-2 transforms at requested accuracy 1e-13, an error relative to the
    # norm of all output modes; measured agreement ~5e-10 of the peak for these noise stamps
    np.testing.assert_allclose(mine, ref, rtol=0, atol=1e-8 * np.abs(ref).max())
    # and the transform at q = 0 is the stamp's sum
    np.testing.assert_allclose(
        N.noise_field_through_transfer(P["field"], np.ones((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)),
                                       aliased=False)[0, 0], P["field"].sum(), rtol=1e-12)


@pytest.mark.parametrize("M", [16, 17])
def test_summary_and_output_correlation_of_known_spectra(M):
    """White power M^2 s2 -> variance s2, delta correlation; a circulant field's power -> its variance."""
    white = np.full((M, M // 2 + 1), M ** 2 * 2.5)
    summ = N.noise_summary(white, M)
    assert summ["noise_variance"] == pytest.approx(2.5, rel=1e-12)
    assert summ["noise_power_max"] == pytest.approx(2.5) and summ["noise_power_min"] == pytest.approx(2.5)
    xi = N.output_correlation(white, M)
    expect = np.zeros((M, M))
    expect[M // 2, M // 2] = 2.5
    np.testing.assert_allclose(xi, expect, atol=1e-12)
    # a field that is a circular convolution of white noise: exact power |K|^2 M^2
    k = np.zeros((M, M))
    k[M // 2, M // 2], k[M // 2, M // 2 + 1], k[M // 2 + 1, M // 2] = 1.0, 0.5, -0.25
    K = np.fft.rfft2(np.fft.ifftshift(k))
    power = np.abs(K) ** 2 * M ** 2
    assert N.noise_summary(power, M)["noise_variance"] == pytest.approx(np.sum(k ** 2), rel=1e-12)
    xi = N.output_correlation(power, M)
    assert xi[M // 2, M // 2 + 1] == pytest.approx(0.5 * 1.0, rel=1e-12)       # lag (0, 1)
    assert xi[M // 2 + 1, M // 2] == pytest.approx(-0.25 * 1.0, rel=1e-12)     # lag (1, 0)
