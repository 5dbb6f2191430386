"""Adaptive moments of image stacks: HSM's elliptical iteration.

:func:`adaptive_moments` gives the elliptical-Gaussian adaptive moments of
Bernstein & Jarvis (2002) as HSM iterates them (GalSim ``FindAdaptiveMom``),
with an optional accelerated update that keeps HSM's fixed point and stopping
rule; each image iterates on its own in the compiled kernels of
:mod:`shera_dask.measurement.adaptive_kernels`, which also defines HSM's
parameters (re-exported here).  KSB's circular weight and the shapelet moments
under it are in :mod:`shera_dask.measurement.shapelets`.

Pixel ``[j, i]`` has its centre at ``x = i, y = j`` (0-based array
coordinates); moments are in pixels^2.
"""

from __future__ import annotations

import numpy as np

from .adaptive_kernels import (
    BOUND_CORRECT_WT,
    CONVERGENCE_THRESHOLD,
    GUESS_SIGMA,
    GUESS_SIGMA_PSF,
    MAX_AMOMENT,
    MAX_ASHIFT,
    MAX_ITERATIONS,
    MAX_MOMENT_NSIG2,
    NSIG_RG,
    NSIG_RG2,
    _iterate_stack,
)

__all__ = ["BOUND_CORRECT_WT", "CONVERGENCE_THRESHOLD", "GUESS_SIGMA", "GUESS_SIGMA_PSF", "MAX_AMOMENT", "MAX_ASHIFT",
           "MAX_ITERATIONS", "MAX_MOMENT_NSIG2", "NSIG_RG", "NSIG_RG2", "adaptive_moments"]


# An accelerated result is kept only where HSM's own iteration contracts fast at it
# (rate, see adaptive_kernels._hsm_rate, at most this); elsewhere HSM's steps are taken from the start.
# Measured on tests/measurement/test_moments.py's low-S/N sample (80 images x seeds 15-26): from 0.5
# down, the flag differences with galsim.hsm left (7 of 960) are those of HSM's plain path
# itself; 0.7 leaves 12, 1.0 22, no check 81.  PSF-convolved galaxies stay below 0.2, so
# 0.3 keeps their speed.
_RATE_MAX = 0.3


def adaptive_moments(images, x0, y0, mxx, mxy, myy, *, threshold=CONVERGENCE_THRESHOLD,
                     want_rho4=False, active=None, accelerate=True):
    """Adaptive (elliptical-Gaussian-weighted) moments of a stack, iterated to convergence.

    HSM's iteration (Bernstein & Jarvis 2002; Hirata & Seljak 2003): the
    weighted centroid offset and covariance of the image under the current
    weight give updates of the weight's centre and covariance, each bounded
    by ``BOUND_CORRECT_WT`` in units of the weight's minor axis, until the
    largest update is below ``threshold``.  HSM's failure tests are applied
    (moments above ``MAX_AMOMENT``, centroid more than ``MAX_ASHIFT`` from the
    start, more than ``MAX_ITERATIONS`` iterations, non-positive-definite
    moments or a weight collapsed onto a line or point, weight off the image,
    NaN).  Each image iterates on its own, in compiled code.

    Parameters
    ----------
    images : ndarray (n, ny, nx)
        Images in counts per pixel, finite.
    x0, y0 : array_like (n,)
        Initial centroid guesses (0-based pixel coordinates).
    mxx, mxy, myy : array_like (n,)
        Initial weight covariances, pixels^2.
    threshold : float
        Convergence criterion on HSM's (dimensionless) update.
    want_rho4 : bool
        Also return ``rho4 = sum(I w rho^4) / sum(I w)`` of the last evaluation.
    active : bool array_like (n,), optional
        Images to measure (default all); the others get status ``MOMENTS_FAILED``.
    accelerate : bool
        Where well behaved, replace HSM's bounded step by the Gaussian solution
        (:func:`~.adaptive_kernels._gaussian_solution`) mixed with the previous iterate
        (Anderson(2)).  The fixed point and the stopping rule (HSM's update
        below ``threshold``) are unchanged, so results differ from HSM's only
        within HSM's own residual at stopping (~1e-7 relative), in fewer
        iterations.  The accelerated result is kept only where HSM's own
        iteration would get there too: it converged, and HSM's convergence rate
        at it (:func:`~.adaptive_kernels._hsm_rate`, an upper bound on the factor by which HSM's
        step shrinks per iteration near the fixed point) is at most
        ``_RATE_MAX`` = 0.3.  For an elliptical Gaussian the rate is 0; for
        PSF-convolved galaxies it stays below 0.2 (measured: at most 0.19 on
        reconvolved COSMOS stamps, noiseless and at S/N ~20); noise stamps,
        unresolved objects and S/N below ~10 reach 0.3-1.4, where HSM may stop
        short of 400 iterations, oscillate or wander elsewhere.  Every other
        image is iterated again with HSM's steps from the start, so its result
        and failures are those of HSM's own path.  ``False`` follows HSM's
        bounded steps.

    Returns
    -------
    dict of ndarray (n,)
        ``A`` (``sum(I w)`` of the last evaluation), ``x0, y0, Mxx, Mxy, Myy``
        (final), ``rho4`` (if requested), ``niter`` and ``status`` (0 on success,
        else one of the ``FLAGS`` bits ``NOT_CONVERGED``, ``NON_POSITIVE_DEFINITE``,
        ``MOMENTS_FAILED``).
    """
    images = np.ascontiguousarray(images, dtype=np.float64)
    n = images.shape[0]
    p = np.empty((5, n))                                                 # (5, n)
    p[0], p[1], p[2], p[3], p[4] = x0, y0, mxx, mxy, myy
    act = np.empty(n, dtype=np.bool_)
    act[:] = True if active is None else active
    res = np.empty((n, 10))
    _iterate_stack(images, p, act, float(threshold), bool(accelerate), bool(want_rho4), _RATE_MAX, res)
    out = {"A": res[:, 0], "x0": res[:, 1], "y0": res[:, 2], "Mxx": res[:, 3], "Mxy": res[:, 4],
           "Myy": res[:, 5], "niter": res[:, 7].astype(np.int64), "status": res[:, 8].astype(np.int64)}
    if want_rho4:
        out["rho4"] = res[:, 6]
    return out
