"""Moment-based PSF corrections: Bernstein & Jarvis, Hirata & Seljak's linear one, and KSB.

Vectorised numpy functions of adaptive or shapelet moments (arrays of any
common shape); no images, no I/O.  Ellipticities are *distortions*
``(Mxx - Myy, 2 Mxy) / (Mxx + Myy)`` except KSB's output, which estimates
the reduced shear.
"""

from __future__ import annotations

import numpy as np

__all__ = ["shear_compose", "bj_correction", "linear_correction", "ksb_shear"]


def shear_compose(e1a, e2a, e1b, e2b):
    """Distortion of a round object distorted by ``ea`` then ``eb`` (Bernstein & Jarvis 2002, eq. 2-13)."""
    dot = e1a * e1b + e2a * e2b
    # (1 - sqrt(1 - |eb|^2)) / |eb|^2, written without the 0/0 at eb = 0.
    factor = 1.0 / (1.0 + np.sqrt(1.0 - e1b * e1b - e2b * e2b))
    cross = e2a * e1b - e1a * e2b
    e1 = (e1a + e1b + e2b * factor * cross) / (1.0 + dot)
    e2 = (e2a + e2b - e1b * factor * cross) / (1.0 + dot)
    return e1, e2


def _round_psf_frame(t_ratio, e1p, e2p, e1o, e2o):
    """The observed distortion sheared to the frame where the PSF is round, and the
    shear-invariant size ratio ``sigma^2_PSF / sigma^2_obs`` (``sigma^2 = T / cosh eta``)."""
    cosh_p = 1.0 / np.sqrt(1.0 - e1p * e1p - e2p * e2p)
    cosh_o = 1.0 / np.sqrt(1.0 - e1o * e1o - e2o * e2o)
    e1r, e2r = shear_compose(e1o, e2o, -e1p, -e2p)
    return e1r, e2r, t_ratio * cosh_o / cosh_p


def bj_correction(t_ratio, e1p, e2p, a4p, e1o, e2o, a4o):
    """Bernstein & Jarvis (2002, appendix C) kurtosis-corrected PSF correction.

    In the frame where the PSF is round, the observed distortion is divided by
    the resolution ``1 - (sigma^2_P / sigma^2_O) (1 - a4p)/(1 + a4p) (1 + a4o)/(1 - a4o)
    / cosh eta``, then sheared back.

    Parameters
    ----------
    t_ratio : array_like
        ``T_PSF / T_obs`` with ``T = Mxx + Myy`` of the adaptive moments.
    e1p, e2p, e1o, e2o : array_like
        Distortions of the PSF and of the observed galaxy.
    a4p, a4o : array_like
        Radial fourth-moment excesses ``rho4 / 2 - 1`` (0 for a Gaussian).

    Returns
    -------
    (e1, e2) : ndarrays, the corrected distortion.
    """
    e1r, e2r, sig2 = _round_psf_frame(t_ratio, e1p, e2p, e1o, e2o)
    cosh_r = 1.0 / np.sqrt(1.0 - e1r * e1r - e2r * e2r)
    res = 1.0 - sig2 * (1.0 - a4p) / (1.0 + a4p) * (1.0 + a4o) / (1.0 - a4o) / cosh_r
    return shear_compose(e1r / res, e2r / res, e1p, e2p)


def linear_correction(t_ratio, e1p, e2p, a4p, e1o, e2o, a4o):
    """Hirata & Seljak (2003, section 2.2) PSF correction linear in the fourth moments.

    As :func:`bj_correction`, but the resolution accounts for the galaxy's and
    the PSF's kurtosis to first order: with ``a^2, b^2 = e^(-/+eta) sigma^2_P /
    sigma^2_O`` the PSF's shares of the major/minor-axis variance and ``A, B =
    1 - a^2, 1 - b^2`` the intrinsic ones, the intrinsic kurtosis is
    ``a4i = (a4o - c(a, b) a4p) / c(A, B)`` with ``c(u, v) = 3/8 (u^2 + v^2) + uv/4``,
    and the kurtosis shifts the distortion (``delta eta``) and the size
    (``delta mu``) linearly.  Same arguments and returns as :func:`bj_correction`.
    """
    e1r, e2r, sig2 = _round_psf_frame(t_ratio, e1p, e2p, e1o, e2o)
    e = np.sqrt(e1r * e1r + e2r * e2r)
    eta = np.arctanh(e)
    a2 = np.exp(-eta) * sig2
    b2 = np.exp(eta) * sig2
    big_a, big_b = 1.0 - a2, 1.0 - b2

    def share(u, v):  # kurtosis weight of a component with axis variances u, v
        return 0.375 * (u * u + v * v) + 0.25 * u * v

    a4i = (a4o - share(a2, b2) * a4p) / share(big_a, big_b)
    d_eta = -((big_a - big_b) * (1.5 * (big_a + big_b) - 2.0) * a4i
              + (a2 - b2) * (1.5 * (a2 + b2) - 2.0) * a4p)

    def size_term(u, v):
        return 2.0 * (u + v) - 1.5 * (u * u + v * v) - u * v

    d_mu = 0.5 * (size_term(big_a, big_b) * a4i + size_term(a2, b2) * a4p)
    cosh_r = 1.0 / np.sqrt(1.0 - e * e)
    res = (1.0 - 2.0 * d_mu - d_eta * e - sig2 / cosh_r) / (1.0 - 2.0 * d_mu - d_eta / e)
    return shear_compose(e1r / res, e2r / res, e1p, e2p)


_R6 = np.sqrt(6.0)
_R38 = np.sqrt(3.0 / 8.0)


def _ksb_tensors(s):
    """KSB's polarisation ``e``, shear polarisability ``P_sh`` and smear polarisability ``P_sm``
    from shapelet moments ``s (..., 5, 5)`` (x order first), as tuples of arrays:
    ``e = (e_Q, e_U)``, ``P = (P_QQ, P_QU, P_UQ, P_UU)``.

    Written in the polar shapelet components of the moments: ``z2`` (spin 2, second
    order), ``z4`` (spin 4) and ``z31`` (spin 2, fourth order), the monopoles
    ``r11`` (second order) and ``q22`` (fourth order), ``T = s00 + r11``.
    """
    r2 = np.sqrt(2.0)
    s00 = s[..., 0, 0]
    z2r, z2i = 0.5 * (s[..., 2, 0] - s[..., 0, 2]), s[..., 1, 1] / r2
    r11 = (s[..., 2, 0] + s[..., 0, 2]) / r2
    z4r = 0.25 * (s[..., 4, 0] + s[..., 0, 4]) - _R38 * s[..., 2, 2]
    z4i = 0.5 * (s[..., 3, 1] - s[..., 1, 3])
    z31r, z31i = 0.5 * (s[..., 4, 0] - s[..., 0, 4]), 0.5 * (s[..., 3, 1] + s[..., 1, 3])
    q22 = _R38 * (s[..., 4, 0] + s[..., 0, 4]) + 0.5 * s[..., 2, 2]
    inv_t = 1.0 / (s00 + r11)
    eq, eu = r2 * z2r * inv_t, r2 * z2i * inv_t
    # shear response of e and spin-4 part (a traceless symmetric matrix [[Re, Im], [Im, -Re]])
    gq, gu = -(r2 * z2r + _R6 * z31r) * inv_t, -(r2 * z2i + _R6 * z31i) * inv_t
    a4r, a4i = _R6 * z4r * inv_t, _R6 * z4i * inv_t
    iso_sh = 2.0 - (s00 + 2.0 * r11 + q22) * inv_t
    p_sh = (-eq * gq - a4r + iso_sh, -eq * gu - a4i, -eu * gq - a4i, -eu * gu + a4r + iso_sh)
    mq, mu = 0.25 * (-r2 * z2r + _R6 * z31r) * inv_t, 0.25 * (-r2 * z2i + _R6 * z31i) * inv_t
    iso_sm = 0.5 * (s00 - 2.0 * r11 + q22) * inv_t
    p_sm = (-eq * mq + 0.25 * a4r + iso_sm, -eq * mu + 0.25 * a4i, -eu * mq + 0.25 * a4i,
            -eu * mu - 0.25 * a4r + iso_sm)
    return (eq, eu), p_sh, p_sm


def _mat_mul(a, b):
    """Product of 2x2 matrices given as (xx, xy, yx, yy) tuples of arrays."""
    return (a[0] * b[0] + a[1] * b[2], a[0] * b[1] + a[1] * b[3],
            a[2] * b[0] + a[3] * b[2], a[2] * b[1] + a[3] * b[3])


def _mat_inv(a):
    det = a[0] * a[3] - a[1] * a[2]
    return (a[3] / det, -a[1] / det, -a[2] / det, a[0] / det)


def _mat_vec(a, v):
    return (a[0] * v[0] + a[1] * v[1], a[2] * v[0] + a[3] * v[1])


def ksb_shear(gal_moments, psf_moments):
    """KSB (Kaiser, Squires & Broadhurst 1995; Luppino & Kaiser 1997) shear estimate.

    The galaxy's polarisation minus the PSF anisotropy ``p = P_sm*^-1 e*`` (the
    star's smear polarisability and polarisation, both measured with the
    *galaxy's* weight) smeared by the galaxy's ``P_sm``, divided by the
    pre-seeing shear polarisability ``P_g = P_sh - P_sm P_sh* P_sm*^-1``.

    Parameters
    ----------
    gal_moments, psf_moments : ndarray (..., 5, 5)
        Shapelet moments (:func:`shera_dask.measurement.shapelets.shapelet_moments`)
        of the galaxy and of its PSF, both under the galaxy's circular
        adaptive weight (each at its own centre).

    Returns
    -------
    (g1, g2) : ndarrays
        The PSF-corrected shear estimate (its mean over an isotropic
        population estimates the reduced shear); NaN or inf where a matrix is
        singular, never raising.
    """
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        eo, psh_o, psm_o = _ksb_tensors(gal_moments)
        ep, psh_p, psm_p = _ksb_tensors(psf_moments)
        psm_p_inv = _mat_inv(psm_p)
        aniso = _mat_vec(psm_p_inv, ep)
        smear = _mat_vec(psm_o, aniso)
        e_round = (eo[0] - smear[0], eo[1] - smear[1])
        corr = _mat_mul(_mat_mul(psm_o, psh_p), psm_p_inv)
        p_gamma = tuple(x - y for x, y in zip(psh_o, corr))
        return _mat_vec(_mat_inv(p_gamma), e_round)
