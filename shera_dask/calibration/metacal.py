"""The metacal estimator's calibration: ``g_hat = <R>^-1 <e>`` per shear set (Sheldon & Huff 2017).

For estimate kind ``metacal`` (a distortion ``e`` with its own 2 x 2 response ``R`` per image)
:func:`metacal_ensemble_shear` replaces ``E:shearest``; :func:`unsheared_metacal` takes the
applied shear out to first order for e_rms; :func:`inverse_2x2`.
"""

from __future__ import annotations

import numpy as np

from .ensemble import pair_terms


def inverse_2x2(r):
    """Inverse of 2 x 2 matrices ``r (..., 2, 2)`` in closed form (NaN or inf where singular, no exception)."""
    r = np.asarray(r, float)
    a, b, c, d = r[..., 0, 0], r[..., 0, 1], r[..., 1, 0], r[..., 1, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.stack([np.stack([d, -b], -1), np.stack([-c, a], -1)], -2) / (a * d - b * c)[..., None, None]


def response_terms(response, weights, mask):
    """Per-galaxy sums of the pair response: ``sum_n w sum_r R`` (G, S, 2, 2) over the selected pairs."""
    w = np.where(mask, weights, 0.0)
    rsum = np.sum(np.where(mask[:, :, None, :, None, None], np.nan_to_num(response), 0.0), axis=2)
    return np.einsum("gsn,gsnij->gsij", w, rsum)


def metacal_ensemble_shear(e1, e2, response, weights, mask):
    """Response-calibrated ensemble shear per shear set, ``g_hat = <R>^-1 <e>`` (Sheldon & Huff 2017).

    ``<e>_s = sum_i w_i sum_r e_i,r / (n_r sum_i w_i)`` and ``<R>_s`` the same
    weighted mean of the 2 x 2 responses over both members of each rotation pair,
    over the pairs selected in shear set ``s``: the pair cancels the intrinsic
    shape in ``<e>`` (a 90-degree rotation turns ``e`` into ``-e`` and leaves ``R``
    unchanged), and ``<R>`` is the response of that mean.

    Parameters
    ----------
    e1, e2 : ndarray (G, S, R, N)
        Metacal estimates (the noshear image's distortion).
    response : ndarray (G, S, R, N, 2, 2)
        Each image's ``R_ij = d e_i / d g_j``.
    weights : ndarray (G, S, N)
    mask : ndarray of bool (G, S, N)

    Returns
    -------
    g_hat : ndarray (S, 2)
    r_mean : ndarray (S, 2, 2)
        ``<R>_s``.
    """
    num, den = pair_terms(e1, e2, weights, mask)
    num_r = response_terms(response, weights, mask)
    return metacal_shear(num.sum(0), num_r.sum(0), den.sum(0), e1.shape[2])


def metacal_shear(num, num_r, den, n_rotations, r_mean=None):
    """``g_hat = <R>^-1 <e>`` (..., S, 2) and ``<R>`` (..., S, 2, 2) from the summed pair terms
    ``num (..., S, 2)``, ``num_r (..., S, 2, 2)``, ``den (..., S)``; ``r_mean`` replaces ``<R>``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        if r_mean is None:
            r_mean = num_r / (n_rotations * den[..., None, None])
        e_mean = num / (n_rotations * den[..., None])
    return np.einsum("...ij,...j->...i", inverse_2x2(r_mean), e_mean), r_mean


def unsheared_metacal(e1, e2, response, g):
    """The metacal estimates with the applied shear taken out to first order, ``e - R g``.

    ``R`` is each image's own response (measured on the sheared image), so what
    remains of the shear is ``O(|g|^2)`` per image: e.g. ``-2 g^3`` for a round
    galaxy, whose ``e = 2 g / (1 + g^2)``.  The noise this adds (that of ``R``
    times ``|g|``) is not subtracted by ``E:erms-noisy``; e_rms enters the metacal
    weights only.

    Parameters
    ----------
    e1, e2 : ndarray (G, S, R, N)
    response : ndarray (G, S, R, N, 2, 2)
    g : ndarray (S, 2)

    Returns
    -------
    (e1, e2) ndarrays (G, S, R, N)
    """
    rg = np.einsum("gsrnij,sj->gsrni", np.asarray(response, float), np.asarray(g, float))
    return np.asarray(e1, float) - rg[..., 0], np.asarray(e2, float) - rg[..., 1]
