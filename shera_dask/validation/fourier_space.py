"""Section 8.1, first test: the shear of the pseudo-deconvolved image, measured in Fourier space.

The adaptive moments of the power ``|P(k)|^2`` of the pseudo-deconvolved image, before and after
the shear, against the exact transformation of distortions (in Fourier space the image sheared by
``A`` is ``P(A^(-T) k)``: its moments are sheared by ``-g``).
"""

from __future__ import annotations

import numpy as np

from .. import fourier, kernel
from ..calibration import sheared_distortion
from ..errors import InputError
from ..psf import TargetPSF
from .galaxies import usable_galaxies
from .shapes import adaptive_shape, interval68, shear_response_inverse

__all__ = ["fourier_shear_accuracy", "fourier_space_power"]


class _UnitTarget(TargetPSF):
    """A 'target PSF' equal to 1 at every frequency: makes the kernel's transfer function 1/G_C."""

    kind = "unit"

    def __init__(self, scale):
        self.scale = float(scale)

    @property
    def fwhm(self):
        return 0.0

    def fourier(self, kx, ky):
        return np.ones(np.broadcast(np.asarray(kx), np.asarray(ky)).shape, complex)

    def describe(self):
        return {"kind": self.kind, "scale": self.scale}


def fourier_space_power(image, psf, jac, *, oversample=8, threshold=kernel.PD_THRESHOLD,
                        exponent=kernel.PD_EXPONENT):
    """``|P(A^(-T) q)|^2`` of the pseudo-deconvolved image on a square frequency grid.

    ``P(q) = I(q) Y(q) / G_C(q)``, evaluated through the kernel's own code: the
    frequencies ``A^(-T) k`` and ``1/G_C`` come from
    :func:`shera_dask.kernel.transfer_function` (with a unit "target PSF" on a
    fine grid), ``Y`` is the sheared filter it returns and ``I`` the exact DTFT
    of the stamp (:func:`shera_dask.fourier.dtft`).  The half plane of the real
    FFT layout is completed by ``P(-k) = conj P(k)``.

    Parameters
    ----------
    image, psf : ndarray
        Stamp and unit-sum PSF (same pixel scale).
    jac : ndarray (V, 2, 2)
        Observed -> intrinsic Jacobians.
    oversample : int
        Grid spacing ``2 pi / (oversample max(N, 64))`` rad/pixel for an N-pixel
        stamp.  ``|P|^2`` is band-limited to lags < N, so 2 is Nyquist for the
        power itself, but the adaptive weight must be sampled too: with 4, the
        32-pixel stamps of the bundled sample gave errors up to 5e-4 in
        dg1/g1, with 8 below 3e-7.

    Returns
    -------
    ndarray (V, M, M), M odd
        On the grid ``q_j = (j - M//2) dq``, zero frequency at the centre pixel.
    """
    n = max(max(image.shape), 64)
    dq = 2 * np.pi / (oversample * n)
    # radius beyond which Y < 1e-12 for every direction: |G_C| < threshold * 1e-12^(1/exponent)
    probe = np.linspace(0, np.pi, 257)
    ang = np.linspace(0, np.pi, 16, endpoint=False)
    gc = np.abs(fourier.dtft(psf, probe[None] * np.cos(ang)[:, None], probe[None] * np.sin(ang)[:, None]))
    cut = threshold * 1e-12 ** (1.0 / exponent)
    alive = (gc > cut).any(axis=0)
    qmax = float(probe[np.flatnonzero(alive)[-1]]) if alive.any() else np.pi
    qmax = min(np.pi, qmax * 1.15)
    size = 2 * int(np.ceil(qmax / dq)) + 1
    # pixel_scale 1: k (rad/"arcsec") = q (rad/input pixel); grid spacing 2 pi / (size scale) = dq
    unit = _UnitTarget(2 * np.pi / (size * dq))
    tf, qx, qy, y = kernel.transfer_function(psf, unit, np.asarray(jac, float), pixel_scale=1.0, size=size,
                                             threshold=threshold, exponent=exponent)
    half = np.abs(tf[:, 0] * y[:, 0] * fourier.dtft(image, qx[:, 0], qy[:, 0])) ** 2   # (V, size, size//2+1)
    full = np.empty(half.shape[:1] + (size, size))
    nh = half.shape[-1]
    full[:, :, :nh] = half
    rows = (-np.arange(size)) % size
    full[:, :, nh:] = half[:, rows][:, :, size - np.arange(nh, size)]
    return np.fft.fftshift(full, axes=(-2, -1))


def fourier_shear_accuracy(catalog="bundled", *, gamma=(0.02, 0.0), max_galaxies=None, oversample=8):
    """Section 8.1, first test: shear of the pseudo-deconvolved Fourier-space image.

    Returns
    -------
    dict
        Per galaxy: ``ident``, ``dgamma1``, ``dgamma2`` (implied minus applied
        shear) and ``e_before`` (complex); summary ``median_dg1_over_g1``,
        ``median_dg2``, ``interval68_dg1_over_g1``, ``abs68_dg2``, ``n``.
    """
    g = complex(*gamma)
    jac = kernel.jacobians([(0.0, 0.0), gamma], [0.0])[:, 0]
    ids, dg, eb = [], [], []
    for ident, img, psf, _ in usable_galaxies(catalog, max_galaxies):
        power = fourier_space_power(img, psf, jac, oversample=oversample)
        e, _, ok = adaptive_shape(power)
        if not ok.all():
            continue
        # in Fourier space the shear acts as -g: expected e_after = T(e_before; -g)
        expected = sheared_distortion(e[0], -g)
        diff = e[1] - expected
        dshear = -shear_response_inverse(e[0], -g) @ np.array([diff.real, diff.imag])
        ids.append(ident)
        dg.append(dshear)
        eb.append(e[0])
    if not ids:
        raise InputError("fourier_shear_accuracy: no galaxy could be measured")
    dg = np.array(dg)
    out = {"ident": np.array(ids), "dgamma1": dg[:, 0], "dgamma2": dg[:, 1], "e_before": np.array(eb),
           "gamma": tuple(gamma), "n": len(ids)}
    r1 = dg[:, 0] / gamma[0]
    out["median_dg1_over_g1"] = float(np.median(r1))
    out["interval68_dg1_over_g1"] = interval68(r1)
    out["median_dg2"] = float(np.median(dg[:, 1]))
    out["abs68_dg2"] = float(np.percentile(np.abs(dg[:, 1]), 68))
    return out
