"""Tests of shera_dask.noise: noise models, seeding, correlated COSMOS noise, propagation, whitening.

Statistical tests compare against analytic expectations with errors that are
either analytic (Gaussian / Poisson moments, Bartlett's formula for correlation
estimates) or measured from the realisations themselves; each has a negative
control showing that the statistic does detect a wrong model.
"""

import argparse

import numpy as np
import pytest
from scipy import stats

from shera_dask import noise as N
from shera_dask.errors import ConfigError, InputError


# ----------------------------------------------------------------------------- configuration


def test_config_from_dict_roundtrip_and_variance():
    cfg = N.NoiseConfig.from_dict({"kind": "sky", "sky": 100, "gain": 4.0, "dark_variance": 2.0,
                                   "realizations": 3, "whiten": True, "on_shortfall": "flag",
                                   "padding": "noise", "propagate": True})
    assert cfg.pixel_variance == pytest.approx(100 / 4.0 + 2.0)
    assert N.NoiseConfig.from_dict(cfg.to_dict()) == cfg
    assert N.NoiseConfig.from_dict(None).kind == "none"
    assert N.NoiseConfig.from_dict({"kind": "white", "variance": 0.5}).pixel_variance == 0.5


@pytest.mark.parametrize("bad, key", [
    ({"kind": "white", "variace": 1.0}, "noise.variace"),
    ({"kind": "gaussian"}, "noise.kind"),
    ({"kind": "white", "variance": 0.0}, "noise.variance"),
    ({"kind": "white", "variance": "lots"}, "noise.variance"),
    ({"kind": "sky", "sky": 10.0, "gain": -1.0}, "noise.gain"),
    ({"kind": "white", "variance": 1.0, "realizations": 0}, "noise.realizations"),
    ({"kind": "white", "variance": 1.0, "realizations": 2.5}, "noise.realizations"),
    ({"kind": "white", "variance": 1.0, "whiten": "maybe"}, "noise.whiten"),
    ({"kind": "none", "propagate": "yes"}, "noise.propagate"),
    ({"kind": "none", "whiten": True}, "noise.whiten"),
    ({"kind": "white", "variance": 1.0, "on_shortfall": "ignore"}, "noise.on_shortfall"),
    ({"kind": "white", "variance": 1.0, "padding": "mirror"}, "noise.padding"),
    ({"kind": "sky", "sky": float("nan")}, "noise.sky"),
])
def test_config_errors_name_the_key(bad, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        N.NoiseConfig.from_dict(bad)


def test_cli_flags():
    parser = argparse.ArgumentParser()
    N.add_noise_arguments(parser)
    args = parser.parse_args(["--noise", "sky", "--sky", "100", "--gain", "4", "--dark-variance", "2",
                              "--realizations", "3", "--whiten", "--seed", "7", "--padding", "noise"])
    cfg = N.noise_config_from_args(args)
    assert (cfg.kind, cfg.realizations, cfg.whiten, cfg.padding, args.seed) == ("sky", 3, True, "noise", 7)
    assert cfg.pixel_variance == pytest.approx(27.0)
    with pytest.raises(ConfigError, match="--noise-variance"):
        N.noise_config_from_args(parser.parse_args(["--noise", "white"]))
    # an existing --seed is left alone
    p2 = argparse.ArgumentParser()
    p2.add_argument("--seed", type=int, default=3)
    N.add_noise_arguments(p2)
    assert p2.parse_args([]).seed == 3


# ----------------------------------------------------------------------------- seeding and models


def test_rng_for_is_the_seed_sequence_stream():
    a = N.rng_for(11, 147246, 5, 2).standard_normal(4)
    b = np.random.default_rng(np.random.SeedSequence((11, 147246, 5, 2))).standard_normal(4)
    np.testing.assert_array_equal(a, b)
    with pytest.raises(InputError, match="galaxy_id"):
        N.rng_for(0, -1, 0, 0)


def _sample_variance_z(x, variance):
    """(sample variance - variance) / its standard error, the error from the sample's 4th moment."""
    x = x.ravel()
    c = x - x.mean()
    s2 = np.mean(c ** 2)
    err = np.sqrt((np.mean(c ** 4) - s2 ** 2) / x.size)
    return (s2 - variance) / err


@pytest.mark.parametrize("cfg", [N.NoiseConfig(kind="white", variance=2.5, realizations=2),
                                 N.NoiseConfig(kind="sky", sky=120.0, gain=4.0, dark_variance=3.0,
                                               realizations=2)])
def test_gaussian_noise_variance(cfg):
    images = np.full((2, 1, 500, 500), 7.0)   # 2 variants x 2 realisations x 250000 = 1e6 pixels
    noisy = N.noise_realizations(images, cfg, seed=1, galaxy_id=42)
    assert noisy.shape == (2, 1, 2, 500, 500)
    resid = noisy - 7.0
    n = resid.size
    assert n >= 1e6
    s2 = resid.var()
    sigma_s2 = cfg.pixel_variance * np.sqrt(2.0 / (n - 1))
    assert abs(s2 - cfg.pixel_variance) < 3 * sigma_s2
    assert abs(resid.mean()) < 3 * np.sqrt(cfg.pixel_variance / n)
    # negative control: the test would see a 1% error in the variance
    assert abs(s2 - 1.01 * cfg.pixel_variance) > 3 * sigma_s2


@pytest.mark.parametrize("dark", [0.0, 2.0])
def test_poisson_noise_mean_variance_with_gain(dark):
    obj, sky, gain = 30.0, 50.0, 4.0
    cfg = N.NoiseConfig(kind="poisson", sky=sky, gain=gain, dark_variance=dark, realizations=2)
    images = np.full((1, 2, 500, 500), obj)
    noisy = N.noise_realizations(images, cfg, seed=3, galaxy_id=9)
    n = noisy.size
    var = (obj + sky) / gain + dark
    assert abs(noisy.mean() - obj) < 3 * np.sqrt(var / n)
    assert abs(_sample_variance_z(noisy, var)) < 3
    # negative control: ignoring the gain (variance obj + sky) is excluded
    assert abs(_sample_variance_z(noisy, obj + sky + dark)) > 30
    if dark == 0:
        electrons = (noisy + sky) * gain
        np.testing.assert_allclose(electrons, np.round(electrons), atol=1e-9)


def test_realisations_differ_and_reproduce():
    cfg = N.NoiseConfig(kind="white", variance=1.0, realizations=3)
    images = np.zeros((2, 2, 16, 16))
    a = N.noise_realizations(images, cfg, seed=5, galaxy_id=100)
    b = N.noise_realizations(images, cfg, seed=5, galaxy_id=100)
    np.testing.assert_array_equal(a, b)
    flat = a.reshape(12, -1)
    corr = np.corrcoef(flat)
    off = corr[~np.eye(12, dtype=bool)]
    assert np.all(np.abs(off) < 5 / np.sqrt(256))        # independent streams
    assert not np.array_equal(a, N.noise_realizations(images, cfg, seed=6, galaxy_id=100))
    assert not np.array_equal(a, N.noise_realizations(images, cfg, seed=5, galaxy_id=101))
    none = N.noise_realizations(images + 1.0, N.NoiseConfig(kind="none", realizations=2), seed=0, galaxy_id=0)
    np.testing.assert_array_equal(none, 1.0)


def test_independent_of_batching_and_order():
    cfg = N.NoiseConfig(kind="poisson", sky=20.0, gain=2.0, dark_variance=1.0, realizations=2)
    rng = np.random.default_rng(0)
    ids = [3, 147246, 100533, 7]
    imgs = {i: rng.uniform(0, 50, (3, 2, 12, 12)) for i in ids}
    one_batch = {i: N.noise_realizations(imgs[i], cfg, seed=21, galaxy_id=i) for i in ids}
    # another "worker" doing the galaxies in reverse order, reseeding and drawing numpy's global
    # generator in between (a stream drawn from global state would change)
    for i in reversed(ids):
        np.random.seed(i)
        np.random.standard_normal(1000)
        np.testing.assert_array_equal(N.noise_realizations(imgs[i], cfg, seed=21, galaxy_id=i), one_batch[i])
    # a worker's threads drawing at the same time (thread switches forced every microsecond): any
    # state shared between calls (a global or cached generator) would interleave the draws
    import sys
    from concurrent.futures import ThreadPoolExecutor

    big = {i: rng.uniform(0, 50, (3, 2, 48, 48)) for i in ids}
    serial = {i: N.noise_realizations(big[i], cfg, seed=21, galaxy_id=i) for i in ids}
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        with ThreadPoolExecutor(8) as pool:
            got = list(pool.map(lambda i: (i, N.noise_realizations(big[i], cfg, seed=21, galaxy_id=i)), ids * 6))
    finally:
        sys.setswitchinterval(interval)
    for i, noisy in got:
        np.testing.assert_array_equal(noisy, serial[i])
    # more realisations extend, never reshuffle, the first ones
    more = N.noise_realizations(imgs[7], N.NoiseConfig(kind="poisson", sky=20.0, gain=2.0, dark_variance=1.0,
                                                       realizations=4), seed=21, galaxy_id=7)
    np.testing.assert_array_equal(more[:, :, :2], one_batch[7])
    # each image's noise is that of its own (variant, realisation) stream
    s, r, k = 2, 1, 1
    g = N.rng_for(21, 7, N.variant_index(s, r, 2), k)
    lam = cfg.gain * np.clip(imgs[7][s, r] + cfg.sky, 0, None)
    expect = g.poisson(lam) / cfg.gain - cfg.sky + 1.0 * g.standard_normal((12, 12))
    np.testing.assert_array_equal(one_batch[7][s, r, k], expect)


@pytest.mark.parametrize("kind", ["white", "poisson"])
def test_paired_noise_is_one_field_per_rotation_and_realisation(kind):
    """noise.paired: every shear set of a (galaxy, rotation, realisation) draws the stream of shear set 0,
    rng_for(seed, galaxy, rotation, realisation): white noise is the same field in every shear set (and the
    independent run's field of shear set 0); rotations and realisations stay independent.  Poisson noise depends
    on each image, so only its random numbers are shared: the same image gives the same noise."""
    extra = {"variance": 1.0} if kind == "white" else {"sky": 30.0, "gain": 2.0}
    paired = N.NoiseConfig(kind=kind, realizations=2, paired=True, **extra)
    indep = N.NoiseConfig(kind=kind, realizations=2, **extra)
    images = np.broadcast_to(np.random.default_rng(1).uniform(0, 20, (1, 2, 16, 16)), (4, 2, 16, 16))
    a = N.noise_realizations(images, paired, seed=9, galaxy_id=147246)
    b = N.noise_realizations(images, indep, seed=9, galaxy_id=147246)
    for s in range(4):
        np.testing.assert_array_equal(a[s], a[0])                   # one field for all shear sets
    np.testing.assert_array_equal(a[0], b[0])                       # shear set 0's stream
    assert not np.array_equal(b[1], b[0])                           # independent noise differs
    assert not np.array_equal(a[0, 0, 0], a[0, 1, 0]) and not np.array_equal(a[0, 0, 0], a[0, 0, 1])
    g = N.rng_for(9, 147246, N.variant_index(0, 1, 2), 1)
    if kind == "white":
        np.testing.assert_array_equal(a[3, 1, 1], images[3, 1] + 1.0 * g.standard_normal((16, 16)))
    # deterministic: another call (another worker) gives the same bits
    np.testing.assert_array_equal(N.noise_realizations(images, paired, seed=9, galaxy_id=147246), a)
    assert N.NoiseConfig.from_dict(paired.to_dict()) == paired
    with pytest.raises(ConfigError, match=r"noise\.paired"):
        N.NoiseConfig.from_dict({"kind": "white", "variance": 1.0, "paired": "yes"})


# ----------------------------------------------------------------------------- correlated input noise


def _bartlett_sigma(xi, lags, npairs):
    """Standard error of a correlation estimate at each lag (Gaussian field, known zero mean)."""
    c = xi.shape[0] // 2
    pad = np.zeros((xi.shape[0] * 2 - 1,) * 2)
    o = c
    pad[o:o + xi.shape[0], o:o + xi.shape[1]] = xi
    out = []
    for dy, dx in lags:
        plus = np.roll(pad, (-dy, -dx), (0, 1))
        minus = np.roll(pad, (dy, dx), (0, 1))
        out.append(np.sqrt((np.sum(pad ** 2) + np.sum(plus * minus)) / npairs(dy, dx)))
    return np.array(out)


def test_cosmos_correlation_scaled_and_positive():
    xi = N.cosmos_correlation(7.5e-6)
    assert xi.shape == (81, 81)
    assert xi[40, 40] == pytest.approx(7.5e-6)
    np.testing.assert_array_equal(xi, xi[::-1, ::-1])
    assert xi[40, 41] / xi[40, 40] > 0.4          # strongly correlated neighbours (drizzle)
    # positive: a correlation function's power spectrum is >= 0 (its DTFT, sampled finely)
    power = np.fft.rfft2(np.fft.ifftshift(np.pad(xi, 60))).real
    assert power.min() >= -1e-9 * power.max(), power.min() / power.max()
    # and the noise drawn with it has that correlation (test_correlated_noise_has_the_correlation_function)


def test_correlated_noise_has_the_correlation_function():
    xi = N.cosmos_correlation(1.0)
    n = 512
    field = N.correlated_noise((n, n), xi, np.random.default_rng(4), variance=2.0)
    est = N.correlation_from_pixels(field, np.ones_like(field, bool), max_lag=3)
    lags = [(dy, dx) for dy in range(-3, 4) for dx in range(-3, 4)]
    truth = np.array([2.0 * xi[40 + dy, 40 + dx] for dy, dx in lags])
    got = np.array([est[3 + dy, 3 + dx] for dy, dx in lags])
    sig = _bartlett_sigma(2.0 * xi, lags, lambda dy, dx: (n - abs(dy)) * (n - abs(dx)))
    z = (got - truth) / sig
    assert np.max(np.abs(z)) < 4.5, z
    # negative control: the white-noise hypothesis is rejected at lag (0, 1)
    assert abs(got[lags.index((0, 1))]) / sig[lags.index((0, 1))] > 50


def test_correlation_from_pixels_masks_the_galaxy():
    xi = N.cosmos_correlation(1.0)
    n = 200
    field = N.correlated_noise((n, n), xi, np.random.default_rng(8))
    y, x = np.mgrid[:n, :n] - n // 2
    stamp = field + 200.0 * np.exp(-(x ** 2 + y ** 2) / (2 * 6.0 ** 2))
    est = N.correlation_from_pixels(stamp, max_lag=2)
    npix = n * n * 0.9   # the default mask drops the galaxy (a few per cent of the stamp)
    lags = [(0, 0), (0, 1), (1, 0), (1, 1)]
    sig = _bartlett_sigma(xi, lags, lambda dy, dx: npix)
    for (dy, dx), s in zip(lags, sig):
        assert abs(est[2 + dy, 2 + dx] - xi[40 + dy, 40 + dx]) < 4.5 * s
    # negative control: using all pixels, the galaxy dominates
    allpix = N.correlation_from_pixels(stamp, np.ones_like(stamp, bool), max_lag=2)
    assert allpix[2, 2] > 5 * xi[40, 40]


def test_pad_with_noise():
    rng = np.random.default_rng(2)
    img = np.arange(21 * 14, dtype=float).reshape(21, 14) + 1000.0
    out = N.pad_with_noise(img, 64, N.cosmos_correlation(1.0), 3.0, rng)
    assert out.shape == (64, 64)
    y0, x0 = 32 - 10, 32 - 7
    np.testing.assert_array_equal(out[y0:y0 + 21, x0:x0 + 14], img)
    assert out[y0 + 10, x0 + 7] == img[10, 7]          # centre pixel lands on size//2
    outside = np.ones((64, 64), bool)
    outside[y0:y0 + 21, x0:x0 + 14] = False
    xi = 3.0 * N.cosmos_correlation(1.0)
    s = _bartlett_sigma(xi, [(0, 0)], lambda dy, dx: outside.sum())[0]
    assert abs(np.mean(out[outside] ** 2) - 3.0) < 5 * s
    with pytest.raises(InputError, match="larger than the padded size"):
        N.pad_with_noise(img, 20, None, None, rng)
    # estimated statistics: a noise stamp padded with noise of its own variance
    stamp = N.correlated_noise((60, 60), xi, np.random.default_rng(3))
    padded = N.pad_with_noise(stamp, 256, None, None, np.random.default_rng(5))
    ring = padded.copy()
    ring[98:158, 98:158] = np.nan
    assert np.nanvar(ring) == pytest.approx(np.var(stamp), rel=0.25)


# ----------------------------------------------------------------------------- propagation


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
    _, pred, _ = _predictions(kernel, psf, target, jac, xi, M)
    # without the aliases (the first slice holds the unaliased frequencies)
    Tb, qxb, qyb, _ = kernel.transfer_function(psf, target, jac, pixel_scale=0.03, size=4 * M)
    big_u = N.propagated_noise_power(xi, Tb[..., :1, :, :], qxb[..., :1, :, :], qyb[..., :1, :, :])
    unaliased = N.cropped_noise_power(N.output_correlation(big_u, 4 * M), M)
    rng = np.random.default_rng(31)
    fields = np.stack([N.correlated_noise((n, n), xi, rng) for _ in range(R)])
    outs = _through_kernel(kernel, psf, target, jac, fields, M)
    ref = kernel.reconvolve(fields[0], psf, target, jac, pixel_scale=0.03, size=M, band_limit_tol=1.0).images
    np.testing.assert_allclose(outs[0], ref, rtol=0, atol=1e-8 * np.abs(ref).max())
    pw = _power(outs)
    for r in range(2):
        keep = pred[0, r] > 1e-6 * pred[0, r].max()
        chi2, nb = _binned_chi2(pw[:, 0, r], pred[0, r], M, keep)
        assert chi2 < _accept(nb, 2), (r, chi2, nb)
        # negative control: leaving the aliases out (up to 30% of the power near Nyquist) is rejected
        chi2_u, _ = _binned_chi2(pw[:, 0, r], unaliased[0, r], M, keep)
        assert chi2_u > _accept(nb, 2), (r, chi2_u)


def _kernel_setup():
    """A band-limited kernel whose pass band covers much of the output grid, with large shears.

    HST-like Gaussian PSF (sigma 1 input pixel at 0.03"), Gaussian target of FWHM 0.25" on
    0.06" pixels; shears big enough that the sheared power differs from the unsheared one by
    many statistical errors (the negative control below).
    """
    from shera_dask import kernel
    from shera_dask.psf import GaussianPSF

    y, x = np.mgrid[-15:16, -15:16]
    psf = np.exp(-(x * x + y * y) / (2 * 1.0 ** 2))
    psf /= psf.sum()
    target = GaussianPSF(fwhm=0.25, scale=0.06)
    jac = kernel.jacobians([(0.3, 0.0), (0.1, -0.25)], [0.0, 30.0, 90.0])
    return kernel, psf, target, jac


@pytest.fixture(scope="module")
def propagated():
    # 500 realisations: the 5% amplitude control is rejected with chi^2 >= 105 against an acceptance
    # of 47.7 (measured; at 200 realisations the weakest variant reached only 49)
    return _propagate(R=500)


def _through_kernel(kernel, psf, target, jac, fields, M, ps=0.03, eps=1e-9):
    """Noise stamps through the kernel as reconvolve does it: the internal periodic grid, cut to M.

    One batched NUFFT for all stamps; equality with kernel.reconvolve stamp by stamp is checked
    in test_transfer_application_matches_reconvolve and the aliased test.
    """
    G = kernel.internal_grid_size(fields.shape[-2:], jac, pixel_scale=ps, target=target, size=M)
    TG, qxG, qyG, _ = kernel.transfer_function(psf, target, jac, pixel_scale=ps, size=G)
    return N.noise_field_through_transfer(fields, TG, qxG, qyG, size=M, eps=eps)


def _predictions(kernel, psf, target, jac, xi, M, ps=0.03):
    """Stationary-noise predictions: the periodic power M^2 P_out (for whitening) on the M grid, and
    the expected power of an M x M cut-out (cropped_noise_power of the correlation function from a
    grid 4M wide, where it does not wrap)."""
    T, qx, qy, _ = kernel.transfer_function(psf, target, jac, pixel_scale=ps, size=M)
    periodic = N.propagated_noise_power(xi, T, qx, qy)
    Tb, qxb, qyb, _ = kernel.transfer_function(psf, target, jac, pixel_scale=ps, size=4 * M)
    big = N.propagated_noise_power(xi, Tb, qxb, qyb)
    crop = N.cropped_noise_power(N.output_correlation(big, 4 * M), M)
    return periodic, crop, big


def _gaussian_correlation(sigma, half=20):
    d = np.arange(-half, half + 1)
    return np.exp(-(d[:, None] ** 2 + d[None, :] ** 2) / (4 * sigma ** 2))


def _propagate(R=200, xi=None, M=32, n=160):
    """R pure-noise stamps (COSMOS by default) through the kernel; n input pixels cover the preimage
    of the M-pixel output stamp for every variant, with a margin for the kernel's reach."""
    kernel, psf, target, jac = _kernel_setup()
    ps = 0.03
    xi = N.cosmos_correlation(1.0) if xi is None else xi
    periodic, crop, big = _predictions(kernel, psf, target, jac, xi, M)
    rng = np.random.default_rng(12)
    fields = np.stack([N.correlated_noise((n, n), xi, rng) for _ in range(R)])
    outs = _through_kernel(kernel, psf, target, jac, fields, M)
    # the no-shear prediction, for the negative control
    _, crop0, _ = _predictions(kernel, psf, target, kernel.jacobians([(0.0, 0.0)], [0.0]), xi, M)
    return dict(outs=outs, pred=crop, periodic=periodic, big=big, pred0=crop0[0, 0], M=M, n=n, xi=xi,
                field=fields[-1], kernel=kernel, psf=psf, target=target, jac=jac)


def _bins(M, keep, nrad=5, nang=4):
    """Bin index of each rfft2 mode in |k| annuli x orientation sectors (-1: unused).

    Annuli span the kept modes (k > 0); orientation is taken mod pi (F(-k) = F(k)*), in
    sectors centred on 0, 45, 90, 135 degrees, where g1 and g2 change the power with
    opposite signs.
    """
    ky = np.fft.fftfreq(M)[:, None] * np.ones((1, M // 2 + 1))
    kx = np.fft.rfftfreq(M)[None, :] * np.ones((M, 1))
    k = np.hypot(kx, ky)
    ang = np.mod(np.arctan2(ky, kx) + np.pi / (2 * nang), np.pi)
    kmax = k[keep].max()
    r = np.minimum(np.floor(k / kmax * nrad).astype(int), nrad - 1)
    a = np.floor(ang / np.pi * nang).astype(int) % nang
    return np.where((k > 0) & keep, r * nang + a, -1), nrad * nang


def _binned_chi2(power_samples, model, M, keep):
    """chi^2 of per-bin mean power (R samples) against a model, errors from the sample scatter.

    Errors come from the scatter of the per-realisation bin means, so correlations between
    modes of a finite stamp are accounted for.
    """
    b, nb = _bins(M, keep)
    used = [j for j in range(nb) if np.count_nonzero(b == j) > 0]
    means = np.stack([power_samples[:, b == j].mean(axis=1) for j in used], axis=1)   # (R, nbins)
    data = means.mean(axis=0)
    err = means.std(axis=0, ddof=1) / np.sqrt(means.shape[0])
    mod = np.array([model[b == j].mean() for j in used])
    return float(np.sum(((data - mod) / err) ** 2)), len(used)


def _accept(nb, n_tests):
    """chi^2 acceptance threshold: family-wise false-failure probability 1e-3 over n_tests tests."""
    return stats.chi2.ppf(1 - 1e-3 / n_tests, nb)


def _power(images):
    return np.abs(np.fft.rfft2(np.fft.ifftshift(images, axes=(-2, -1)))) ** 2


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
    pw = _power(P["outs"])                               # (R, S, Rot, M, M//2+1)
    S, Rot = P["pred"].shape[:2]
    for s in range(S):
        for r in range(Rot):
            pred = P["pred"][s, r]
            keep = pred > 1e-6 * pred.max()
            chi2, nb = _binned_chi2(pw[:, s, r], pred, M, keep)
            assert chi2 < _accept(nb, S * Rot), (s, r, chi2, nb)
            # negative controls: a 5% amplitude error, and the periodic power without the cut-out's
            # Fejer smoothing, are rejected
            chi2_5, _ = _binned_chi2(pw[:, s, r], 1.05 * pred, M, keep)
            assert chi2_5 > _accept(nb, S * Rot), (s, r, chi2_5)
            chi2_p, _ = _binned_chi2(pw[:, s, r], P["periodic"][s, r], M, keep)
            assert chi2_p > stats.chi2.ppf(1 - 1e-12, nb), (s, r, chi2_p)


@pytest.fixture(scope="module")
def propagated_anisotropic():
    """Noise whose spectrum falls steeply inside the pass band (Gaussian correlation, sigma 4 input
    pixels): the sheared kernels make its output power strongly anisotropic.  500 realisations."""
    return _propagate(R=500, xi=_gaussian_correlation(4.0, half=30), M=24, n=140)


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
    pw = _power(P["outs"])
    S, Rot = P["pred"].shape[:2]
    for s in range(S):
        for r in range(Rot):
            pred = P["pred"][s, r]
            keep = pred > 1e-6 * pred.max()
            chi2, nb = _binned_chi2(pw[:, s, r], pred, M, keep)
            assert chi2 < _accept(nb, S * Rot), (s, r, chi2, nb)
            chi2_0, _ = _binned_chi2(pw[:, s, r], P["pred0"], M, keep)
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
    mine = _through_kernel(kernel, P["psf"], P["target"], P["jac"], P["field"], P["M"], eps=1e-13)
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


# ----------------------------------------------------------------------------- whitening


def test_whitening_makes_the_noise_white(propagated):
    """Cut-outs of the propagated noise + the top-up of the periodic power: E|F|^2 is flat exactly
    (the top-up is periodic, the cut-out is not, yet their powers add up to M^2 level)."""
    P = propagated
    M = P["M"]
    pred = P["periodic"]
    level = 1.2 * N.noise_summary(pred)["noise_power_max"].max()
    outs = P["outs"]
    R = outs.shape[0]
    topped = np.empty_like(outs)
    plain = np.empty_like(outs)
    for i in range(R):
        rng = np.random.default_rng([77, i])
        topped[i] = outs[i] + N.whitening_noise(pred, level, rng)
        plain[i] = outs[i] + np.sqrt(level) * rng.standard_normal(outs.shape[1:])
    pw, pw_plain = _power(topped), _power(plain)
    flat = np.full((M, M // 2 + 1), M ** 2 * level)
    keep = np.ones_like(flat, bool)
    for s in range(pred.shape[0]):
        for r in range(pred.shape[1]):
            chi2, nb = _binned_chi2(pw[:, s, r], flat, M, keep)
            assert chi2 < _accept(nb, pred.shape[0] * pred.shape[1]), (s, r, chi2)
            # negative control: plain white noise on top of the propagated noise is not flat
            chi2_plain, _ = _binned_chi2(pw_plain[:, s, r], flat, M, keep)
            assert chi2_plain > stats.chi2.ppf(0.999999, nb)
    var = np.mean(topped ** 2, axis=(-2, -1))
    assert np.all(np.abs(var.mean(0) - level) < 4 * var.std(0, ddof=1) / np.sqrt(R))


def test_whitening_refuses_impossible_level(propagated):
    pred = propagated["periodic"]
    top = N.noise_summary(pred)["noise_power_max"].max()
    level = 0.5 * top
    short = N.whitening_shortfall(pred, level)
    assert short.max() == pytest.approx(top - level)
    with pytest.raises(InputError, match=f"exceeds it by up to {short.max():.6g}"):
        N.whitening_noise(pred, level, np.random.default_rng(0))
    # flag mode: adds what it can, the caller flags with whitening_shortfall: nothing at the modes
    # where the propagated power exceeds the level, the top-up power elsewhere
    field = N.whitening_noise(pred, level, np.random.default_rng(0), on_shortfall="flag")
    M = pred.shape[-2]
    assert field.shape == pred.shape[:-1] + (M,)
    spectrum = np.abs(np.fft.rfft2(field)) ** 2
    over = pred >= M ** 2 * level
    assert over.any() and (~over).any()
    assert spectrum[over].max() <= 1e-20 * spectrum.max()
    fields = N.whitening_noise(np.broadcast_to(pred[0, 0], (400,) + pred.shape[-2:]), level,
                               np.random.default_rng(1), on_shortfall="flag")
    mean_power = (np.abs(np.fft.rfft2(fields)) ** 2).mean(axis=0)
    topup = M ** 2 * level - pred[0, 0]
    ok = topup > 0.05 * M ** 2 * level
    # per mode an exponential variable (chi^2 with 2 dof, or 1 on the real modes): 400 draws
    assert np.all(np.abs(mean_power[ok] / topup[ok] - 1) < 6 * np.sqrt(2 / 400)), \
        np.abs(mean_power[ok] / topup[ok] - 1).max()
    cfg = N.NoiseConfig(kind="white", variance=level, whiten=True, realizations=1)
    images = np.zeros(pred.shape[:2] + (propagated["M"],) * 2)
    with pytest.raises(InputError, match="cannot whiten"):
        N.noise_realizations(images, cfg, seed=0, galaxy_id=1, propagated_power=pred)
    ok = N.NoiseConfig(kind="white", variance=2 * top, whiten=True, realizations=2)
    noisy = N.noise_realizations(images, ok, seed=0, galaxy_id=1, propagated_power=pred)
    expect = N.whitening_noise(pred[1, 2], 2 * top, N.rng_for(0, 1, N.variant_index(1, 2, 3), 1))
    np.testing.assert_array_equal(noisy[1, 2, 1], expect)


# ----------------------------------------------------------------------------- symmetrization


@pytest.mark.parametrize("bad", [
    {"kind": "white", "variance": 1.0, "symmetrize": 3},
    {"kind": "white", "variance": 1.0, "symmetrize": 2},
    {"kind": "white", "variance": 1.0, "symmetrize": 6.0},
    {"kind": "white", "variance": 1.0, "symmetrize": True},
    {"kind": "white", "variance": 1.0, "symmetrize": "4"},
    {"kind": "white", "variance": 1.0, "symmetrize": -4},
    {"kind": "white", "variance": 1.0, "symmetrize": 4, "whiten": True},
    {"kind": "none", "symmetrize": 4},
])
def test_symmetrize_config_errors_name_the_key(bad):
    with pytest.raises(ConfigError, match=r"noise\.symmetrize"):
        N.NoiseConfig.from_dict(bad)


def test_symmetrize_config_and_cli():
    cfg = N.NoiseConfig.from_dict({"kind": "white", "variance": 1.0, "symmetrize": 8, "on_shortfall": "flag"})
    assert cfg.symmetrize == 8 and N.NoiseConfig.from_dict(cfg.to_dict()) == cfg
    assert N.NoiseConfig.from_dict({"kind": "white", "variance": 1.0, "symmetrize": None}).symmetrize == 0
    assert N.NoiseConfig.from_dict({"kind": "white", "variance": 1.0}).symmetrize == 0
    parser = argparse.ArgumentParser()
    N.add_noise_arguments(parser)
    args = parser.parse_args(["--noise", "white", "--noise-variance", "2", "--symmetrize", "4"])
    assert N.noise_config_from_args(args).symmetrize == 4
    with pytest.raises(ConfigError, match=r"noise\.symmetrize"):
        N.noise_config_from_args(parser.parse_args(["--noise", "white", "--noise-variance", "2",
                                                    "--symmetrize", "5"]))


def _analytic_power(kx, ky):
    """A smooth, strongly anisotropic power (k in cycles per pixel)."""
    return 1.0 + 5.0 * np.exp(-((1.3 * kx + 0.4 * ky) ** 2 + (0.7 * ky) ** 2) / 0.02)


def _rotated_max(kx, ky, order):
    return np.max([_analytic_power(kx * np.cos(t) - ky * np.sin(t), kx * np.sin(t) + ky * np.cos(t))
                   for t in 2 * np.pi * np.arange(order) / order], axis=0)


@pytest.mark.parametrize("M", [33, 32])
def test_symmetrized_power_is_the_orbit_maximum(M):
    ky = np.fft.fftfreq(M)[:, None] * np.ones((1, M // 2 + 1))
    kx = np.fft.rfftfreq(M)[None, :] * np.ones((M, 1))
    P = _analytic_power(kx, ky)
    sym4 = N.symmetrized_power(P, 4)
    assert (sym4 >= P).all() and (sym4 > P).mean() > 0.3
    # 90-degree rotations permute the grid: the result is exactly 4-fold symmetric, on odd and even grids
    fy, fx = np.meshgrid(np.arange(M), np.arange(M), indexing="ij")
    full = np.empty((M, M))
    full[:, : M // 2 + 1] = sym4
    cols = np.arange(M // 2 + 1, M)
    full[:, cols] = sym4[(-np.arange(M) % M)[:, None], (M - cols)[None, :]]
    assert np.array_equal(full[fx, (-fy) % M], full)
    # ... and equal to the analytic maximum over the four rotations (away from an even grid's Nyquist
    # row and column, where the grid identifies +pi with -pi and the analytic function does not)
    inner = (np.abs(ky) < 0.5) & (kx < 0.5)
    assert np.abs(sym4 / _rotated_max(kx, ky, 4) - 1)[inner].max() < 1e-12
    # a power that is already 4-fold symmetric is left alone
    iso = _analytic_power(0, np.hypot(kx, ky))
    assert np.array_equal(N.symmetrized_power(iso, 4), iso)
    # N = 8: the 45-degree copies are off the grid and interpolated; inside the Nyquist disk the
    # result is the analytic 8-fold maximum to the bilinear interpolation error, and the 90-degree
    # part is still exact
    sym8 = N.symmetrized_power(P, 8)
    disk = np.hypot(kx, ky) <= 0.5
    rel = np.abs(sym8 / _rotated_max(kx, ky, 8) - 1)[disk]
    assert rel.max() < 0.03 and np.median(rel) < 2e-3
    assert (sym8 >= sym4).all()
    with pytest.raises(InputError, match="even integer >= 4"):
        N.symmetrized_power(P, 6.5)
    with pytest.raises(InputError, match="even integer >= 4"):
        N.symmetrized_power(P, 2)


#: lags (dx, dy) whose quarter turns (-dy, dx) ~ (dy, -dx) are not in the set: one per orbit
_LAGS = [(dx, dy) for dx in range(1, 4) for dy in range(0, 4)]


def _lag_products(images, dx, dy):
    """Mean of o(x) o(x + d) over the pairs inside each stamp (unbiased for stationary noise), d = (dx, dy)."""
    M = images.shape[-1]
    ys, xs = slice(max(0, -dy), M - max(0, dy)), slice(max(0, -dx), M - max(0, dx))
    ys2, xs2 = slice(max(0, dy), M + min(0, dy)), slice(max(0, dx), M + min(0, dx))
    return np.mean(images[..., ys, xs] * images[..., ys2, xs2], axis=(-2, -1))


def _quarter_turn_statistic(images):
    """Hotelling's F of xi(d) - xi(R90 d) over _LAGS against 0, per variant; images (R, ..., M, M).

    The noise's power (the DTFT of its correlation function) is 4-fold symmetric iff its correlation
    function is; each image's lag products estimate xi without bias (the periodic added field and
    the stationary propagated noise alike), and the covariance of the 12 differences comes from the
    realisations.  Returns (F, (p, R - p)) arrays over the variant axes.
    """
    d = np.stack([_lag_products(images, dx, dy) - _lag_products(images, -dy, dx) for dx, dy in _LAGS], -1)
    R, p = d.shape[0], d.shape[-1]
    mean = d.mean(axis=0)
    cov = np.einsum("r...i,r...j->...ij", d - mean, d - mean) / (R - 1)
    t2 = R * np.einsum("...i,...i->...", mean, np.linalg.solve(cov, mean[..., None])[..., 0])
    return (R - p) / (p * (R - 1)) * t2, (p, R - p)


def _symmetrization_tests(P, seed):
    """Cut-outs of the propagated noise + the symmetrizing field of the periodic power (N = 4), per variant:
    the quarter-turn statistic of the result and of two controls (the propagated noise alone, and with
    white noise of the same added variance), and chi^2 of the binned power against its prediction."""
    M = P["M"]
    pred = P["periodic"]
    sym_power = N.symmetrized_power(pred, 4)
    v_sym = N.noise_summary(sym_power)["noise_variance"]
    v_prop = N.noise_summary(pred)["noise_variance"]
    level = 1.2 * v_sym.max()
    outs = P["outs"]
    R = outs.shape[0]
    sym = np.empty_like(outs)
    plain = np.empty_like(outs)
    for i in range(R):
        rng = np.random.default_rng([seed, i])
        sym[i] = outs[i] + N.symmetrizing_noise(pred, 4, level, rng)
        plain[i] = outs[i] + np.sqrt(level - v_prop)[..., None, None] * rng.standard_normal(outs.shape[1:])
    (f_sym, dof), (f_plain, _), (f_raw, _) = (_quarter_turn_statistic(x) for x in (sym, plain, outs))
    pw = _power(sym)
    # the cut-out of the propagated noise has the Fejer-smoothed power P["pred"]; the added periodic
    # field has exactly the power it was made with
    model = P["pred"] + sym_power - pred + M ** 2 * (level - v_sym)[..., None, None]
    every = np.ones((M, M // 2 + 1), bool)
    out = []
    for s in range(pred.shape[0]):
        for r in range(pred.shape[1]):
            out.append(dict(variant=(s, r), sym=f_sym[s, r], plain=f_plain[s, r], raw=f_raw[s, r], dof=dof,
                            model=_binned_chi2(pw[:, s, r], model[s, r], M, every)))
    var = np.mean(sym ** 2, axis=(-2, -1))
    assert np.all(np.abs(var.mean(0) - level) < 4 * var.std(0, ddof=1) / np.sqrt(R))
    return out, v_prop, v_sym


def _check_symmetrized(res, controls):
    n_tests = 2 * len(res)
    for t in res:
        assert t["sym"] < stats.f.ppf(1 - 1e-3 / n_tests, *t["dof"]), t
        assert t["model"][0] < _accept(t["model"][1], n_tests), t
        if controls:  # the same statistic rejects the unsymmetrized noise
            assert t["raw"] > stats.f.ppf(1 - 1e-6, *t["dof"]), t
            assert t["plain"] > stats.f.ppf(1 - 1e-6, *t["dof"]), t


def test_symmetrization_makes_cosmos_noise_four_fold_symmetric(propagated):
    """COSMOS noise through the sheared kernels: symmetric within errors with the predicted power; and
    the cheap alternative: the symmetrized noise is ~3% above the propagated variance, where whitening
    needs the peak spectral density, ~50 times it."""
    res, v_prop, v_sym = _symmetrization_tests(propagated, 78)
    _check_symmetrized(res, controls=False)
    peak = N.noise_summary(propagated["periodic"])["noise_power_max"]
    assert (v_sym > v_prop).all() and (v_sym - v_prop < 0.1 * (peak - v_prop)).all()


def test_symmetrization_makes_anisotropic_noise_four_fold_symmetric(propagated_anisotropic):
    # the first 160 realisations of the shear test's noise (its draws come first from the same stream)
    res, _, _ = _symmetrization_tests({**propagated_anisotropic, "outs": propagated_anisotropic["outs"][:160]}, 79)
    _check_symmetrized(res, controls=True)


def test_symmetrization_shortfall_raises_or_flags(propagated):
    pred = propagated["periodic"]
    v_sym = N.noise_summary(N.symmetrized_power(pred, 4))["noise_variance"]
    level = 0.9 * v_sym.max()
    short = N.symmetrization_shortfall(pred, 4, level)
    assert short.shape == pred.shape[:2]
    assert short.max() == pytest.approx(v_sym.max() - level, rel=1e-12)
    with pytest.raises(InputError, match="cannot symmetrize"):
        N.symmetrizing_noise(pred, 4, level, np.random.default_rng(0))
    # flag mode: only the symmetrizing part is added (symmetric, noisier than requested)
    rng = np.random.default_rng(1)
    field = N.symmetrizing_noise(pred[0, 0], 4, level, rng, on_shortfall="flag")
    expect = N.symmetrizing_noise(pred[0, 0], 4, 0.0, np.random.default_rng(1), on_shortfall="flag")
    if short[0, 0] > 0:
        np.testing.assert_array_equal(field, expect)
    cfg = N.NoiseConfig(kind="white", variance=level, symmetrize=4, realizations=1)
    images = np.zeros(pred.shape[:2] + (propagated["M"],) * 2)
    with pytest.raises(InputError, match="cannot symmetrize"):
        N.noise_realizations(images, cfg, seed=0, galaxy_id=1, propagated_power=pred)
    with pytest.raises(InputError, match="propagated noise power"):
        N.noise_realizations(images, cfg, seed=0, galaxy_id=1)
    ok = N.NoiseConfig(kind="white", variance=2 * v_sym.max(), symmetrize=4, realizations=2)
    noisy = N.noise_realizations(images, ok, seed=0, galaxy_id=1, propagated_power=pred)
    want = N.symmetrizing_noise(pred[1, 2], 4, 2 * v_sym.max(), N.rng_for(0, 1, N.variant_index(1, 2, 3), 1))
    np.testing.assert_array_equal(noisy[1, 2, 1], want)


# ----------------------------------------------------------------------------- section 8.5 statistic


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
            top = np.stack([[N.whitening_noise(power[sg], level, N.rng_for(0, g, r, k)) for r in range(2)]
                            for k in range(K)])
            fields[sg].append(f)
            white[sg].append(f + top)
    raw = N.cosmos_noise_shear_test(noiseless, fields[1], psf, gamma_input=gam, noise_fields_opposite=fields[-1])
    wht = N.cosmos_noise_shear_test(noiseless, white[1], psf, gamma_input=gam, noise_fields_opposite=white[-1])
    assert raw["n_used"] >= G - 2 and wht["n_used"] >= G // 2
    assert raw["dgamma1_over_gamma"] > 5 * raw["dgamma1_over_gamma_err"]        # coherent, along +g1
    assert abs(raw["dgamma2_over_gamma"]) < 4 * raw["dgamma2_over_gamma_err"]
    for a in (1, 2):
        assert abs(wht[f"dgamma{a}_over_gamma"]) < 4 * wht[f"dgamma{a}_over_gamma_err"]
    with pytest.raises(InputError, match="must be"):
        N.cosmos_noise_shear_test(noiseless, [f[:, :1] for f in fields[1]], psf, gamma_input=gam)
