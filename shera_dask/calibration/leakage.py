"""PSF leakage: the per-galaxy target-PSF distortions and the within-shear-set regression on them.

The model ``e_hat = (1 + m) g + alpha e_PSF + c`` per component (:func:`fit_shear_bias`):
:func:`psf_distortions` (``psf_e1, psf_e2`` where they vary), the per-galaxy sums
(:func:`leakage_terms`) and the slope ``alpha`` from shear-set sums (:func:`leakage_fit`).
"""

from __future__ import annotations

import numpy as np

#: per-galaxy target-PSF distortions (dim galaxy) that the leakage fit regresses on
PSF_E_VARS = ("psf_e1", "psf_e2")
#: a PSF distortion component whose range over the selected galaxies is at most this
#: does not vary: no leakage is fitted for it (alpha NaN) and m, c are the plain fit's
PSF_E_CONSTANT = 1e-8


def psf_distortions(ds, mask):
    """Per-galaxy target-PSF distortions for the leakage fit, or None when they do not vary.

    Parameters
    ----------
    ds : xarray.Dataset
        Measurement Dataset; ``psf_e1, psf_e2`` (dim galaxy) when each galaxy had
        its own target PSF (attributes or scalars of a global PSF do not count).
    mask : ndarray of bool (G, S, N)
        Selection.

    Returns
    -------
    None, or (psf_e, varies)
        ``psf_e`` ndarray (G, 2); ``varies`` bool (2,): the component's range
        over the selected galaxies with finite values exceeds :data:`PSF_E_CONSTANT`.
    """
    if not all(v in ds.variables and ds[v].dims == ("galaxy",) for v in PSF_E_VARS):
        return None
    psf_e = np.stack([np.asarray(ds[v].values, float) for v in PSF_E_VARS], -1)
    used = mask.any(axis=(1, 2))
    varies = np.zeros(2, bool)
    for a in (0, 1):
        x = psf_e[used, a]
        x = x[np.isfinite(x)]
        varies[a] = x.size > 1 and float(x.max() - x.min()) > PSF_E_CONSTANT
    return (psf_e, varies) if varies.any() else None


def leakage_terms(num_g, den_g, x, full: bool = False):
    """Per-galaxy sums of the leakage fit: X (G, S, 2), XX (G, S, 2), XY (G, S, 2).

    ``x`` (G, 2) is the (shifted) PSF distortion, ``num_g, den_g`` as from
    :func:`pair_terms`; the shear-set sums of these and of ``den_g, num_g``
    are all the within-shear-set regression needs.  ``full``: XY (G, S, 2, 2)
    with ``XY[..., a, b] = x_a num_b`` (metacal, whose shear estimate ``<R>^-1 num``
    mixes the components of ``num``).
    """
    xy = x[:, None, :, None] * num_g[:, :, None, :] if full else num_g * x[:, None, :]
    return den_g[..., None] * x[:, None, :], den_g[..., None] * x[:, None, :] ** 2, xy


def leakage_fit(A, Y, X, XX, XY, scale):
    """Leakage ``alpha`` and the per-shear mean shifted PSF distortion from shear-set sums.

    The joint weighted least-squares fit of the per-galaxy shear estimates
    ``y_is = Y_is / (A_is scale)`` against one intercept per shear set and
    ``alpha x_i``: ``alpha = S_xy / S_xx`` with the within-shear-set sums
    ``S_xx = sum_s (XX_s - X_s^2 / A_s)``, ``S_xy = sum_s (XY_s - X_s Y_s / A_s) / scale``.

    Parameters
    ----------
    A : ndarray (..., S)
        Summed weights.
    Y, X, XX, XY : ndarray (..., S, 2)
    scale : float or ndarray (...)
        ``2 R S_sh``.

    Returns
    -------
    alpha : ndarray (..., 2)
    xbar : ndarray (..., S, 2)
        Weighted mean (shifted) PSF distortion per shear set.
    """
    scale = np.asarray(scale, float)[..., None]
    Ac = A[..., None]
    with np.errstate(all="ignore"):
        sxx = np.sum(XX - X ** 2 / Ac, axis=-2)
        sxy = np.sum(XY - X * Y / Ac, axis=-2) / scale
        return sxy / sxx, X / Ac
