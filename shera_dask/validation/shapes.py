"""Shape measurements of the section 8 tests: converged adaptive-moment distortions and areas, the
inverse shear response of a distortion and a 68% interval."""

from __future__ import annotations

import numpy as np

from ..calibration import sheared_distortion
from ..measurement.adaptive import adaptive_moments

__all__ = ["MOMENT_THRESHOLD", "adaptive_shape", "interval68", "shear_response_inverse"]

#: adaptive-moment convergence used by the tests (far below HSM's default 1e-6)
MOMENT_THRESHOLD = 1e-12


def adaptive_shape(images, threshold=MOMENT_THRESHOLD):
    """Adaptive moments of a stack (n, ny, nx) converged to ``threshold``.

    Returns
    -------
    e : complex ndarray (n,)
        Distortion.
    area : ndarray (n,)
        ``sqrt(det M)``, pixels^2.
    ok : bool ndarray (n,)
    """
    images = np.asarray(images, float)
    n, ny, nx = images.shape
    tot = images.sum(axis=(1, 2))
    y, x = np.mgrid[:ny, :nx]
    # unweighted second moments about the centre pixel as the starting weight (clipped to the stamp)
    with np.errstate(all="ignore"):
        s2 = np.clip(np.einsum("nyx,yx->n", images, ((x - nx // 2) ** 2 + (y - ny // 2) ** 2) / 2.0) / tot,
                     1.0, (min(nx, ny) / 4) ** 2)
    s2 = np.where(np.isfinite(s2), s2, 4.0)
    r = adaptive_moments(images, np.full(n, nx // 2, float), np.full(n, ny // 2, float), s2,
                         np.zeros(n), s2, threshold=threshold)
    e = (r["Mxx"] - r["Myy"] + 2j * r["Mxy"]) / (r["Mxx"] + r["Myy"])
    area = np.sqrt(r["Mxx"] * r["Myy"] - r["Mxy"] ** 2)
    return e, area, (r["status"] == 0) & np.isfinite(e)


def interval68(x):
    """The central 68% interval ``(16th, 84th percentile)`` of the finite values of ``x``; NaNs if none."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return (float(np.percentile(x, 16)), float(np.percentile(x, 84))) if len(x) else (np.nan, np.nan)


def shear_response_inverse(e, g, h=1e-6):
    """Inverse (2, 2) of d sheared_distortion(e, s) / ds at s = g (central differences), per element."""
    e = np.asarray(e, complex)
    cols = []
    for d in (h, 1j * h):
        de = (sheared_distortion(e, g + d) - sheared_distortion(e, g - d)) / (2 * h)
        cols.append(np.stack([de.real, de.imag], -1))
    jac = np.stack(cols, -1)                      # (..., 2 [e1, e2], 2 [s1, s2])
    return np.linalg.inv(jac)
