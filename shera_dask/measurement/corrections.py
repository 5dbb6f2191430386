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
    """KSB's polarisation ``e`` (2,), shear polarisability ``P_sh`` (2, 2) and smear
    polarisability ``P_sm`` (2, 2) from shapelet moments ``s (..., 5, 5)`` (x order first).

    Written in the polar shapelet components of the moments: ``z2`` (spin 2, second
    order), ``z4`` (spin 4) and ``z31`` (spin 2, fourth order), the monopoles
    ``r11`` (second order) and ``q22`` (fourth order), ``T = s00 + r11``.
    """
    s00 = s[..., 0, 0]
    z2 = 0.5 * (s[..., 2, 0] - s[..., 0, 2]) + 1j * s[..., 1, 1] / np.sqrt(2.0)
    r11 = (s[..., 2, 0] + s[..., 0, 2]) / np.sqrt(2.0)
    z4 = (0.25 * (s[..., 4, 0] + s[..., 0, 4]) - _R38 * s[..., 2, 2]
          + 0.5j * (s[..., 3, 1] - s[..., 1, 3]))
    z31 = 0.5 * (s[..., 4, 0] - s[..., 0, 4]) + 0.5j * (s[..., 3, 1] + s[..., 1, 3])
    q22 = _R38 * (s[..., 4, 0] + s[..., 0, 4]) + 0.5 * s[..., 2, 2]
    t = s00 + r11
    e = np.sqrt(2.0) * z2 / t
    e_sh = -(np.sqrt(2.0) * z2 + _R6 * z31) / t
    e_sm = (-np.sqrt(2.0) * z2 + _R6 * z31) / (4.0 * t)
    ev = np.stack([e.real, e.imag], axis=-1)                                   # (..., 2)
    # the spin-4 part is a traceless symmetric matrix [[Re, Im], [Im, -Re]]
    spin4 = np.stack([np.stack([z4.real, z4.imag], -1), np.stack([z4.imag, -z4.real], -1)], -2)
    eye = np.eye(2)
    p_sh = (-ev[..., :, None] * np.stack([e_sh.real, e_sh.imag], -1)[..., None, :] - _R6 * spin4 / t[..., None, None]
            + (2.0 - (s00 + 2.0 * r11 + q22) / t)[..., None, None] * eye)
    p_sm = (-ev[..., :, None] * np.stack([e_sm.real, e_sm.imag], -1)[..., None, :]
            + _R6 * spin4 / (4.0 * t[..., None, None])
            + ((s00 - 2.0 * r11 + q22) / (2.0 * t))[..., None, None] * eye)
    return ev, p_sh, p_sm


def ksb_shear(gal_moments, psf_moments):
    """KSB (Kaiser, Squires & Broadhurst 1995; Luppino & Kaiser 1997) shear estimate.

    The galaxy's polarisation minus the PSF anisotropy ``p = P_sm*^-1 e*`` (the
    star's smear polarisability and polarisation, both measured with the
    *galaxy's* weight) smeared by the galaxy's ``P_sm``, divided by the
    pre-seeing shear polarisability ``P_g = P_sh - P_sm P_sh* P_sm*^-1``.

    Parameters
    ----------
    gal_moments, psf_moments : ndarray (..., 5, 5)
        Shapelet moments (:func:`shera_dask.measurement.adaptive.shapelet_moments`)
        of the galaxy and of its PSF, both under the galaxy's circular
        adaptive weight (each at its own centre).

    Returns
    -------
    (g1, g2) : ndarrays
        The PSF-corrected shear estimate (its mean over an isotropic
        population estimates the reduced shear).
    """
    eo, psh_o, psm_o = _ksb_tensors(gal_moments)
    ep, psh_p, psm_p = _ksb_tensors(psf_moments)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        psm_p_inv = _inverse(psm_p)
        aniso = np.einsum("...ij,...j->...i", psm_p_inv, ep)
        e_round = eo - np.einsum("...ij,...j->...i", psm_o, aniso)
        p_gamma = psh_o - psm_o @ psh_p @ psm_p_inv
        g = np.einsum("...ij,...j->...i", _inverse(p_gamma), e_round)
    return g[..., 0], g[..., 1]


def _inverse(m):
    """Inverses of 2x2 matrices ``m (..., 2, 2)`` (inf/NaN where singular, never raising)."""
    det = m[..., 0, 0] * m[..., 1, 1] - m[..., 0, 1] * m[..., 1, 0]
    inv = np.empty_like(m)
    inv[..., 0, 0] = m[..., 1, 1] / det
    inv[..., 1, 1] = m[..., 0, 0] / det
    inv[..., 0, 1] = -m[..., 0, 1] / det
    inv[..., 1, 0] = -m[..., 1, 0] / det
    return inv
