"""Tests of shera_dask.noise.shaping: whitening and N-fold symmetrization of the propagated noise.

Statistical tests compare against analytic expectations with errors that are
either analytic (Gaussian / Poisson moments, Bartlett's formula for correlation
estimates) or measured from the realisations themselves; each has a negative
control showing that the statistic does detect a wrong model.
"""

import numpy as np
import pytest
from propagated_noise import accept, binned_chi2, stamp_power
from scipy import stats

from shera_dask import noise as N
from shera_dask.config import NoiseConfig
from shera_dask.errors import InputError
from shera_dask.streams import rng_for, variant_index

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
    pw, pw_plain = stamp_power(topped), stamp_power(plain)
    flat = np.full((M, M // 2 + 1), M ** 2 * level)
    keep = np.ones_like(flat, bool)
    for s in range(pred.shape[0]):
        for r in range(pred.shape[1]):
            chi2, nb = binned_chi2(pw[:, s, r], flat, M, keep)
            assert chi2 < accept(nb, pred.shape[0] * pred.shape[1]), (s, r, chi2)
            # negative control: plain white noise on top of the propagated noise is not flat
            chi2_plain, _ = binned_chi2(pw_plain[:, s, r], flat, M, keep)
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
    cfg = NoiseConfig(kind="white", variance=level, whiten=True, realizations=1)
    images = np.zeros(pred.shape[:2] + (propagated["M"],) * 2)
    with pytest.raises(InputError, match="cannot whiten"):
        N.noise_realizations(images, cfg, seed=0, galaxy_id=1, propagated_power=pred)
    ok = NoiseConfig(kind="white", variance=2 * top, whiten=True, realizations=2)
    noisy = N.noise_realizations(images, ok, seed=0, galaxy_id=1, propagated_power=pred)
    expect = N.whitening_noise(pred[1, 2], 2 * top, rng_for(0, 1, variant_index(1, 2, 3), 1))
    np.testing.assert_array_equal(noisy[1, 2, 1], expect)


# ----------------------------------------------------------------------------- symmetrization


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
    pw = stamp_power(sym)
    # the cut-out of the propagated noise has the Fejer-smoothed power P["pred"]; the added periodic
    # field has exactly the power it was made with
    model = P["pred"] + sym_power - pred + M ** 2 * (level - v_sym)[..., None, None]
    every = np.ones((M, M // 2 + 1), bool)
    out = []
    for s in range(pred.shape[0]):
        for r in range(pred.shape[1]):
            out.append(dict(variant=(s, r), sym=f_sym[s, r], plain=f_plain[s, r], raw=f_raw[s, r], dof=dof,
                            model=binned_chi2(pw[:, s, r], model[s, r], M, every)))
    var = np.mean(sym ** 2, axis=(-2, -1))
    assert np.all(np.abs(var.mean(0) - level) < 4 * var.std(0, ddof=1) / np.sqrt(R))
    return out, v_prop, v_sym


def _check_symmetrized(res, controls):
    n_tests = 2 * len(res)
    for t in res:
        assert t["sym"] < stats.f.ppf(1 - 1e-3 / n_tests, *t["dof"]), t
        assert t["model"][0] < accept(t["model"][1], n_tests), t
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
    cfg = NoiseConfig(kind="white", variance=level, symmetrize=4, realizations=1)
    images = np.zeros(pred.shape[:2] + (propagated["M"],) * 2)
    with pytest.raises(InputError, match="cannot symmetrize"):
        N.noise_realizations(images, cfg, seed=0, galaxy_id=1, propagated_power=pred)
    with pytest.raises(InputError, match="propagated noise power"):
        N.noise_realizations(images, cfg, seed=0, galaxy_id=1)
    ok = NoiseConfig(kind="white", variance=2 * v_sym.max(), symmetrize=4, realizations=2)
    noisy = N.noise_realizations(images, ok, seed=0, galaxy_id=1, propagated_power=pred)
    want = N.symmetrizing_noise(pred[1, 2], 4, 2 * v_sym.max(), rng_for(0, 1, variant_index(1, 2, 3), 1))
    np.testing.assert_array_equal(noisy[1, 2, 1], want)
