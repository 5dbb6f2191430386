"""The paper's ensemble estimator on numpy arrays (section 9), and the exact shear transformation.

* the exact shear transformation of distortions (Bernstein & Jarvis 2002, eq. 2-13):
  :func:`sheared_distortion`, :func:`distortion_of_shear`, :func:`rotated_distortion`, and
  the estimates with the applied shear taken out (:func:`unsheared_estimates`,
  :func:`unsheared_noise_factor`);
* weights ``w = w_COSMOS / (sigma_e^2 + e_rms^2)`` (``E:weightfunc``, :func:`pair_weights`), the rms
  distortion (``E:erms-nonoise`` / ``E:erms-noisy``, :func:`rms_distortion`), the responsivity
  ``S_sh = 1 - e_rms^2``;
* the pair estimator ``E:shearest`` (:func:`ensemble_shear`) with its per-galaxy sums, and the
  per-component fit ``gamma_hat - gamma = m gamma + c`` (:func:`linear_fit`, ``E:calibbias``).

Arrays are over (G galaxies, S shear sets, R rotations, N realisations).
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError


def distortion_of_shear(g):
    """Distortion ``delta = 2 g / (1 + |g|^2)`` of a reduced shear ``g`` (complex, any shape)."""
    g = np.asarray(g, dtype=complex)
    return 2.0 * g / (1.0 + np.abs(g) ** 2)


def sheared_distortion(e, g):
    """Distortion of a galaxy of distortion ``e`` after the reduced shear ``g``.

    Bernstein & Jarvis (2002) eq. 2-13 in the frame where the shear's
    distortion ``delta`` is real and positive::

        e1' = (e1 + delta) / (1 + delta e1)
        e2' = e2 sqrt(1 - delta^2) / (1 + delta e1)

    rotated back to the original frame.  Exact for elliptical isophotes
    (second moments), i.e. for the moment matrix ``M' = A M A^T``.

    Parameters
    ----------
    e, g : complex array_like, broadcastable
        Intrinsic distortion ``e1 + i e2`` and reduced shear ``g1 + i g2``
        (``|g| < 1``).

    Returns
    -------
    complex ndarray, broadcast shape
    """
    e = np.asarray(e, dtype=complex)
    delta = distortion_of_shear(g)
    d = np.abs(delta)
    # unit phase exp(2 i phi) of the shear; 1 where there is no shear
    u = np.where(d > 0, delta / np.where(d > 0, d, 1.0), 1.0 + 0j)
    er = e * np.conj(u)
    den = 1.0 + d * er.real
    out = ((er.real + d) + 1j * er.imag * np.sqrt(1.0 - d * d)) / den
    return out * u


def rotated_distortion(e, theta_deg):
    """Distortion after a counter-clockwise rotation by ``theta_deg`` degrees: ``e exp(2 i theta)``."""
    return np.asarray(e, dtype=complex) * np.exp(2j * np.deg2rad(theta_deg))


def pair_weights(w_cosmos, sigma_e, e_rms):
    """Weights ``w = w_COSMOS / (sigma_e^2 + e_rms^2)`` (``E:weightfunc``) of original+rotated pairs.

    Parameters
    ----------
    w_cosmos : ndarray (G,)
        Catalogue weights (inverse stamp selection function).
    sigma_e : ndarray (G, S, R, N)
        Per-image shape error per component; the pair's weight uses the mean
        of ``sigma_e^2`` over its R rotations.
    e_rms : float
        rms distortion per component.

    Returns
    -------
    ndarray (G, S, N)
    """
    s2 = np.nanmean(np.asarray(sigma_e, float) ** 2, axis=2)
    return np.asarray(w_cosmos, float)[:, None, None] / (s2 + e_rms ** 2)


def rms_distortion(e1, e2, weights, mask, sigma_e=None):
    """rms distortion per component, ``E:erms-nonoise`` or, with ``sigma_e``, ``E:erms-noisy``.

    ``e_rms^2 = 1/2 sum w (e1^2 + e2^2 [- 2 sigma_e^2]) / sum w`` over the
    selected images.

    Parameters
    ----------
    e1, e2 : ndarray (G, S, R, N)
        Distortions.
    weights : ndarray (G, S, N)
        Pair weights (shared by the R images of a pair).
    mask : ndarray of bool (G, S, N)
    sigma_e : ndarray (G, S, R, N), optional
        Per-component measurement error to subtract (noisy estimate).

    Returns
    -------
    float
        e_rms (NaN if its square is negative, which only noise can produce).
    """
    num, den = erms_terms(e1, e2, weights, mask, sigma_e)
    e2ms = 0.5 * num.sum() / den.sum()
    return float(np.sqrt(e2ms)) if e2ms >= 0 else float("nan")


def erms_terms(e1, e2, weights, mask, sigma_e=None):
    """Per-galaxy numerator and denominator sums of the e_rms^2 estimator, each (G,)."""
    sq = e1 ** 2 + e2 ** 2
    if sigma_e is not None:
        sq = sq - 2.0 * sigma_e ** 2
    w = np.where(mask, weights, 0.0)
    num = np.einsum("gsn,gsrn->g", w, np.where(mask[:, :, None, :], sq, 0.0))
    den = w.sum(axis=(1, 2)) * e1.shape[2]
    return num, den


def responsivity(e_rms):
    """Shear responsivity ``S_sh = 1 - e_rms^2`` of the distortion (section 9)."""
    return 1.0 - np.asarray(e_rms) ** 2


def pair_terms(e1, e2, weights, mask):
    """Per-galaxy sums of the pair estimator: numerator (G, S, 2) and denominator (G, S)."""
    w = np.where(mask, weights, 0.0)
    esum = np.stack([np.nansum(np.where(mask[:, :, None, :], e, 0.0), axis=2) for e in (e1, e2)], -1)
    num = np.einsum("gsn,gsnc->gsc", w, esum)
    return num, w.sum(axis=2)


def ensemble_shear(e1, e2, weights, mask, s_sh):
    """Ensemble shear estimate per shear set, ``E:shearest``.

    ``gamma_hat_a = sum_i w_i sum_r e_a,i,r / (2 R S_sh sum_i w_i)``; with the
    paper's two rotations the denominator is ``4 S_sh sum w``.

    Parameters
    ----------
    e1, e2 : ndarray (G, S, R, N)
    weights : ndarray (G, S, N)
    mask : ndarray of bool (G, S, N)
    s_sh : float
        Responsivity.

    Returns
    -------
    ndarray (S, 2)
    """
    num, den = pair_terms(e1, e2, weights, mask)
    return num.sum(0) / (2.0 * e1.shape[2] * s_sh * den.sum(0)[:, None])


def linear_fit(gamma, gamma_hat, *, quadratic=False):
    """Least-squares fit of ``gamma_hat - gamma = m gamma + c [+ q gamma^2]``, vectorised.

    Parameters
    ----------
    gamma : ndarray (S,)
        True shear component over the shear sets.
    gamma_hat : ndarray (..., S)
        Estimates (leading axes: bootstrap samples, ...).
    quadratic : bool
        Add the ``q gamma^2`` term.

    Returns
    -------
    ndarray (..., 2 or 3)
        ``(m, c)`` or ``(m, c, q)``.
    """
    gamma = np.asarray(gamma, float)
    cols = [gamma, np.ones_like(gamma)] + ([gamma ** 2] if quadratic else [])
    design = np.stack(cols, axis=1)
    if np.linalg.matrix_rank(design) < design.shape[1]:
        raise InputError(f"the shear sets do not constrain the fit (gamma = {gamma.tolist()}); "
                         f"need at least {design.shape[1]} distinct values per component")
    return (np.asarray(gamma_hat, float) - gamma) @ np.linalg.pinv(design).T


def unsheared_estimates(e1, e2, g, kind: str = "distortion"):
    """The estimates with the applied shear taken out exactly.

    A distortion ``e`` of an image sheared by ``g`` becomes the distortion of
    the image sheared back by ``-g`` (:func:`sheared_distortion`; the inverse
    of a reduced shear is its negative); a shear estimate ``g'`` becomes
    ``(g' - g) / (1 - conj(g) g')`` (the inverse of the reduced-shear
    addition).  Exact for a perfect estimator; an estimator's own bias m
    leaves ``m g`` in it.

    Parameters
    ----------
    e1, e2 : ndarray (G, S, R, N)
    g : ndarray (S, 2)
        The applied reduced shears.
    kind : {"distortion", "shear"}

    Returns
    -------
    (e1, e2) ndarrays (G, S, R, N)
    """
    e = np.asarray(e1, float) + 1j * np.asarray(e2, float)
    gc = (np.asarray(g, float) @ np.array([1.0, 1j]))[None, :, None, None]
    with np.errstate(all="ignore"):
        if kind == "distortion":
            u = sheared_distortion(e, -gc)
        else:
            u = (e - gc) / (1.0 - np.conj(gc) * e)
    return u.real, u.imag


def unsheared_noise_factor(e1, e2, g, kind: str = "distortion", h: float = 1e-6):
    """How much taking the applied shear out scales an estimate's noise: ``sqrt(tr(J J^T) / 2)``.

    ``J`` is the 2 x 2 Jacobian of :func:`unsheared_estimates` at the estimate
    (central differences); white noise of per-component rms ``sigma`` on the
    estimate has ``E |dT|^2 = sigma^2 tr(J J^T)`` after it, so ``E:erms-noisy``
    on the unsheared estimates subtracts ``2 (factor sigma)^2``.  1 + O(|g|^2).

    Returns
    -------
    ndarray, the shape of ``e1``
    """
    e1, e2 = np.asarray(e1, float), np.asarray(e2, float)
    tr = np.zeros(np.broadcast(e1, e2).shape)
    for d1, d2 in ((h, 0.0), (0.0, h)):
        p1, p2 = unsheared_estimates(e1 + d1, e2 + d2, g, kind)
        m1, m2 = unsheared_estimates(e1 - d1, e2 - d2, g, kind)
        tr = tr + ((p1 - m1) ** 2 + (p2 - m2) ** 2) / (2 * h) ** 2
    with np.errstate(all="ignore"):
        return np.sqrt(0.5 * tr)
