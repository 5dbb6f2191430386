"""Tests of shera_dask.noise.realizations: the noise models and their seeding.

Statistical tests compare against analytic expectations with errors that are
either analytic (Gaussian / Poisson moments, Bartlett's formula for correlation
estimates) or measured from the realisations themselves; each has a negative
control showing that the statistic does detect a wrong model.
"""

import numpy as np
import pytest

from shera_dask import noise as N
from shera_dask.config import NoiseConfig
from shera_dask.errors import ConfigError, InputError
from shera_dask.streams import rng_for, variant_index


def test_rng_for_is_the_seed_sequence_stream():
    a = rng_for(11, 147246, 5, 2).standard_normal(4)
    b = np.random.default_rng(np.random.SeedSequence((11, 147246, 5, 2))).standard_normal(4)
    np.testing.assert_array_equal(a, b)
    with pytest.raises(InputError, match="galaxy_id"):
        rng_for(0, -1, 0, 0)


def _sample_variance_z(x, variance):
    """(sample variance - variance) / its standard error, the error from the sample's 4th moment."""
    x = x.ravel()
    c = x - x.mean()
    s2 = np.mean(c ** 2)
    err = np.sqrt((np.mean(c ** 4) - s2 ** 2) / x.size)
    return (s2 - variance) / err


@pytest.mark.parametrize("cfg", [NoiseConfig(kind="white", variance=2.5, realizations=2),
                                 NoiseConfig(kind="sky", sky=120.0, gain=4.0, dark_variance=3.0,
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
    cfg = NoiseConfig(kind="poisson", sky=sky, gain=gain, dark_variance=dark, realizations=2)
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
    cfg = NoiseConfig(kind="white", variance=1.0, realizations=3)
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
    none = N.noise_realizations(images + 1.0, NoiseConfig(kind="none", realizations=2), seed=0, galaxy_id=0)
    np.testing.assert_array_equal(none, 1.0)


def test_independent_of_batching_and_order():
    cfg = NoiseConfig(kind="poisson", sky=20.0, gain=2.0, dark_variance=1.0, realizations=2)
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
    more = N.noise_realizations(imgs[7], NoiseConfig(kind="poisson", sky=20.0, gain=2.0, dark_variance=1.0,
                                                       realizations=4), seed=21, galaxy_id=7)
    np.testing.assert_array_equal(more[:, :, :2], one_batch[7])
    # each image's noise is that of its own (variant, realisation) stream
    s, r, k = 2, 1, 1
    g = rng_for(21, 7, variant_index(s, r, 2), k)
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
    paired = NoiseConfig(kind=kind, realizations=2, paired=True, **extra)
    indep = NoiseConfig(kind=kind, realizations=2, **extra)
    images = np.broadcast_to(np.random.default_rng(1).uniform(0, 20, (1, 2, 16, 16)), (4, 2, 16, 16))
    a = N.noise_realizations(images, paired, seed=9, galaxy_id=147246)
    b = N.noise_realizations(images, indep, seed=9, galaxy_id=147246)
    for s in range(4):
        np.testing.assert_array_equal(a[s], a[0])                   # one field for all shear sets
    np.testing.assert_array_equal(a[0], b[0])                       # shear set 0's stream
    assert not np.array_equal(b[1], b[0])                           # independent noise differs
    assert not np.array_equal(a[0, 0, 0], a[0, 1, 0]) and not np.array_equal(a[0, 0, 0], a[0, 0, 1])
    g = rng_for(9, 147246, variant_index(0, 1, 2), 1)
    if kind == "white":
        np.testing.assert_array_equal(a[3, 1, 1], images[3, 1] + 1.0 * g.standard_normal((16, 16)))
    # deterministic: another call (another worker) gives the same bits
    np.testing.assert_array_equal(N.noise_realizations(images, paired, seed=9, galaxy_id=147246), a)
    assert NoiseConfig.from_dict(paired.to_dict()) == paired
    with pytest.raises(ConfigError, match=r"noise\.paired"):
        NoiseConfig.from_dict({"kind": "white", "variance": 1.0, "paired": "yes"})
