"""Plugins that break the contract in every way the runner must survive."""

import numpy as np

calls = []


def raises(images, psf, sky_variance, **options):
    raise RuntimeError("boom")


def not_a_mapping(images, psf, sky_variance):
    return images.sum(axis=(1, 2))


def missing_e2(images, psf, sky_variance):
    return {"e1": np.zeros(len(images))}


def wrong_shape(images, psf, sky_variance):
    n = len(images)
    return {"e1": np.zeros(n + 1), "e2": np.zeros(n + 1)}


def nan_unflagged(images, psf, sky_variance):
    n = len(images)
    e1 = np.zeros(n)
    e1[0] = np.nan
    return {"e1": e1, "e2": np.zeros(n), "bad_extra": np.zeros((n, 2))}


def records(images, psf, sky_variance, scale=1.0):
    """Records what it was given; e = scale * (index, -index); flags the last image."""
    calls.append((images.copy(), psf.copy(), sky_variance.copy()))
    n = len(images)
    flag = np.zeros(n, dtype=int)
    flag[-1] = 7
    return {"e1": scale * np.arange(n, dtype=float), "e2": -scale * np.arange(n, dtype=float), "flag": flag,
            "extra": np.full(n, 2.5)}
