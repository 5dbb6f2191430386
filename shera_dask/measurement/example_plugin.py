"""A worked example of an estimator plugin (``docs/estimators.md``).

``shera_dask.measurement.example_plugin:measure`` follows the plugin
contract: fixed round Gaussian-weighted second moments of each image about
its weighted centroid, the PSF's (measured with the same weight) subtracted,
the distortion of what remains.  It is deliberately simple (no adaptive
weight, no kurtosis correction): a stand-in for a survey's own estimator,
calibrated by the run like any other.  Use it as

    measurement:
      estimators:
        - regauss
        - {name: example, function: "shera_dask.measurement.example_plugin:measure",
           kind: distortion, options: {sigma: 3.0}}
"""

from __future__ import annotations

import numpy as np


def _weighted_moments(images, sigma, iterations=3):
    """Flux, centroid and second moments (n,) of ``images (n, ny, nx)`` under a round Gaussian
    weight of ``sigma`` px, re-centred ``iterations`` times on the weighted centroid."""
    n, ny, nx = images.shape
    y, x = np.mgrid[:ny, :nx].astype(float)
    xc = np.full(n, 0.5 * (nx - 1))
    yc = np.full(n, 0.5 * (ny - 1))
    for _ in range(iterations + 1):
        dx = x[None] - xc[:, None, None]
        dy = y[None] - yc[:, None, None]
        wi = images * np.exp(-0.5 * (dx * dx + dy * dy) / sigma ** 2)
        f = wi.sum(axis=(1, 2))
        mx = (wi * dx).sum(axis=(1, 2)) / f
        my = (wi * dy).sum(axis=(1, 2)) / f
        xc, yc = xc + mx, yc + my
    qxx = (wi * (dx - mx[:, None, None]) ** 2).sum(axis=(1, 2)) / f
    qyy = (wi * (dy - my[:, None, None]) ** 2).sum(axis=(1, 2)) / f
    qxy = (wi * (dx - mx[:, None, None]) * (dy - my[:, None, None])).sum(axis=(1, 2)) / f
    return f, qxx, qyy, qxy


def measure(images, psf, sky_variance, sigma=3.0):
    """PSF-subtracted weighted-moment distortions of a stack (the plugin contract).

    Parameters
    ----------
    images : ndarray (n, ny, nx) float64
        Images in counts.
    psf : ndarray (n, py, px) float64
        Each image's PSF, unit sum.
    sky_variance : ndarray (n,) float64
        Sky variance per pixel, counts^2 (used for the weight).
    sigma : float
        Weight sigma in pixels (an option of the run configuration).

    Returns
    -------
    dict of (n,) arrays
        ``e1, e2`` (distortion of the PSF-subtracted moments), ``flag`` (1 where
        the galaxy is not larger than the PSF under the weight, or has no flux),
        ``R2`` (``1 - T_PSF / T_gal``), ``weight`` (inverse variance of e from
        the sky noise, plus a shape-noise floor of 0.3^2) and ``flux_w`` (the
        weighted flux, an extra output the store keeps as well).
    """
    f, qxx, qyy, qxy = _weighted_moments(images, sigma)
    _, pxx, pyy, pxy = _weighted_moments(psf, sigma)
    with np.errstate(invalid="ignore", divide="ignore"):
        cxx, cyy, cxy = qxx - pxx, qyy - pyy, qxy - pxy
        t = cxx + cyy
        e1 = (cxx - cyy) / t
        e2 = 2.0 * cxy / t
        r2 = 1.0 - (pxx + pyy) / (qxx + qyy)
        # e's noise: ~ sqrt(4 pi var) sigma / flux per component, diluted by R2
        var_e = 4.0 * np.pi * sky_variance * sigma ** 2 / (f * np.maximum(r2, 1e-3)) ** 2
        weight = 1.0 / (0.09 + var_e)
    bad = ~(f > 0) | ~(t > 0) | ~(r2 > 0) | ~np.isfinite(e1) | ~np.isfinite(e2)
    return {"e1": np.where(bad, np.nan, e1), "e2": np.where(bad, np.nan, e2), "flag": bad.astype(np.int32),
            "R2": r2, "weight": weight, "flux_w": f}
