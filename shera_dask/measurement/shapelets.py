"""KSB's circular adaptive weight and the shapelet (Gauss-Hermite) moments of an image under it.

Compiled (numba) kernels that work image by image, like those of
:mod:`shera_dask.measurement.adaptive_kernels`, whose HSM parameters they share.

* :func:`circular_moments` -- KSB's circular adaptive weight (HSM's
  ``find_mom_2``): centre and size of the round Gaussian weight whose
  weighted centroid vanishes and whose radial moment matches, and the
  Gauss-Hermite (shapelet) moments of the image under it up to a given order.
* :func:`shapelet_moments` -- those moments under a given round weight.

Pixel ``[j, i]`` has its centre at ``x = i, y = j`` (0-based array
coordinates).
"""

from __future__ import annotations

import math

import numpy as np

from .adaptive_kernels import (
    BOUND_CORRECT_WT,
    CONVERGENCE_THRESHOLD,
    MAX_ITERATIONS,
    kernel_jit,
)
from .flags import FLAGS

__all__ = ["KSB_ORDER", "circular_moments", "shapelet_moments"]

# Status codes of the circular iteration (internal), as in the elliptical one.
_OK = 0
_S_NOT_CONVERGED = FLAGS["NOT_CONVERGED"]
_S_FAILED = FLAGS["MOMENTS_FAILED"]


#: Highest order of the shapelet moments KSB uses (HSM's ksb_moments_max).
KSB_ORDER = 4
# Hermite functions are evaluated within this many weight sigmas of the centre (HSM sums
# every pixel); beyond it the weight is below 1.3e-14 of its peak, times a polynomial of
# order 4: the moments change by < 1e-10 relative, far below the 1e-6 convergence step.
_HERMITE_NSIG = 8.0
_SQRT2 = math.sqrt(2.0)


@kernel_jit
def _hermite_functions(start, n, sigma, order, psi):
    """``psi[j, k] = h_k((start + j) / sigma) / sqrt(sigma)``, ``j < n``, ``k <= order``.

    ``h_k`` are the orthonormal Hermite functions of the weight
    ``exp(-x^2 / (2 sigma^2))`` (``h_0 = pi^(-1/4) exp(-u^2/2)``), built by
    their three-term recurrence.
    """
    beta = 1.0 / sigma
    c0 = 0.75112554446494248 * math.sqrt(beta)          # pi^(-1/4) sigma^(-1/2)
    for j in range(n):
        u = (start + j) * beta
        p0 = c0 * math.exp(-0.5 * u * u)
        psi[j, 0] = p0
        if order >= 1:
            psi[j, 1] = _SQRT2 * u * p0
        for k in range(1, order):
            psi[j, k + 1] = (math.sqrt(2.0 / (k + 1.0)) * u * psi[j, k]
                             - math.sqrt(k / (k + 1.0)) * psi[j, k - 1])


@kernel_jit
def _shapelet_sums(img, x0, y0, sigma, order, psix, psiy, tmp, out):
    """``out[a, b] = sum_xy I(x, y) psi_a(x - x0) psi_b(y - y0)`` (``a`` the x order).

    ``psix (nx, order + 1)``, ``psiy (ny, order + 1)`` and ``tmp (order + 1,)`` are
    scratch space.  NaN everywhere when ``sigma`` is not positive.
    """
    ny, nx = img.shape
    out[:, :] = 0.0
    if not sigma > 0.0 or not math.isfinite(x0) or not math.isfinite(y0):
        out[:, :] = math.nan
        return
    h = _HERMITE_NSIG * sigma
    xa = max(0, int(math.ceil(x0 - h)))
    xb = min(nx - 1, int(math.floor(x0 + h)))
    ya = max(0, int(math.ceil(y0 - h)))
    yb = min(ny - 1, int(math.floor(y0 + h)))
    if xa > xb or ya > yb:
        return
    _hermite_functions(xa - x0, xb - xa + 1, sigma, order, psix)
    _hermite_functions(ya - y0, yb - ya + 1, sigma, order, psiy)
    if order == 2:
        # the adaptive iteration's case, unrolled (three independent accumulators)
        for y in range(ya, yb + 1):
            t0 = t1 = t2 = 0.0
            for x in range(xa, xb + 1):
                v = img[y, x]
                t0 += v * psix[x - xa, 0]
                t1 += v * psix[x - xa, 1]
                t2 += v * psix[x - xa, 2]
            p0, p1, p2 = psiy[y - ya, 0], psiy[y - ya, 1], psiy[y - ya, 2]
            out[0, 0] += t0 * p0
            out[0, 1] += t0 * p1
            out[0, 2] += t0 * p2
            out[1, 0] += t1 * p0
            out[1, 1] += t1 * p1
            out[1, 2] += t1 * p2
            out[2, 0] += t2 * p0
            out[2, 1] += t2 * p1
            out[2, 2] += t2 * p2
        return
    for y in range(ya, yb + 1):
        for k in range(order + 1):
            tmp[k] = 0.0
        for x in range(xa, xb + 1):
            v = img[y, x]
            for k in range(order + 1):
                tmp[k] += v * psix[x - xa, k]
        for a in range(order + 1):
            for b in range(order + 1):
                out[a, b] += tmp[a] * psiy[y - ya, b]


@kernel_jit
def _circular_iterate(img, x0, y0, sigma, threshold, order, res, mom):
    """HSM's circular adaptive weight of one image from ``(x0, y0, sigma)``.

    Each HSM step moves the centre by twice the weighted centroid offset and
    scales sigma by the weighted radial moment (``(m20 + m02) / (sqrt 2 m00)``
    in shapelet terms), each bounded by ``BOUND_CORRECT_WT``, until the
    largest step (scaled by ``sigma_start / sigma`` once sigma shrank) is
    below ``threshold``.  HSM's own path is followed: the iteration converges
    linearly and KSB's shear depends on where it stops at the 1e-5 level, so
    an accelerated iteration (tried: Anderson mixing, 40% fewer iterations)
    would land measurably off GalSim's numbers.  Writes ``res = (x0, y0, sigma, niter, status)`` and
    the shapelet moments up to ``order`` at the final weight into ``mom``.
    """
    ny, nx = img.shape
    psix = np.empty((nx, max(order, 2) + 1))
    psiy = np.empty((ny, max(order, 2) + 1))
    tmp = np.empty(max(order, 2) + 1)
    m = np.empty((3, 3))
    sigma0 = sigma
    conv = 1.0
    niter = 0
    status = _OK
    b = BOUND_CORRECT_WT
    while conv > threshold:
        _shapelet_sums(img, x0, y0, sigma, 2, psix, psiy, tmp, m)
        dx = _SQRT2 * m[1, 0] / m[0, 0]
        dy = _SQRT2 * m[0, 1] / m[0, 0]
        ds = (m[2, 0] + m[0, 2]) / (_SQRT2 * m[0, 0])
        cx = min(max(dx, -b), b) if dx == dx else dx
        cy = min(max(dy, -b), b) if dy == dy else dy
        cs = min(max(ds, -b), b) if ds == ds else ds
        conv = max(abs(cx), abs(cy), abs(cs))
        if sigma < sigma0:
            conv *= sigma0 / sigma
        x0 += cx * sigma
        y0 += cy * sigma
        sigma += cs * sigma
        niter += 1
        if niter > MAX_ITERATIONS:
            status = _S_NOT_CONVERGED
            break
        if math.isnan(conv) or math.isnan(x0) or math.isnan(y0) or math.isnan(sigma):
            status = _S_FAILED
            break
    res[0], res[1], res[2], res[3], res[4] = x0, y0, sigma, niter, status
    if status == _OK:
        _shapelet_sums(img, x0, y0, sigma, order, psix, psiy, tmp, mom)
    else:
        mom[:, :] = math.nan


@kernel_jit
def _circular_stack(images, start, active, threshold, order, res, mom):
    for i in range(images.shape[0]):
        if active[i]:
            _circular_iterate(images[i], start[0, i], start[1, i], start[2, i], threshold, order,
                              res[i], mom[i])
        else:
            res[i, :] = math.nan
            res[i, 3] = 0
            res[i, 4] = _S_FAILED
            mom[i, :, :] = math.nan


@kernel_jit
def _shapelet_stack(images, x0, y0, sigma, order, mom):
    ny, nx = images.shape[1:]
    psix = np.empty((nx, order + 1))
    psiy = np.empty((ny, order + 1))
    tmp = np.empty(order + 1)
    for i in range(images.shape[0]):
        _shapelet_sums(images[i], x0[i], y0[i], sigma[i], order, psix, psiy, tmp, mom[i])


def circular_moments(images, x0, y0, sigma, *, order=KSB_ORDER, threshold=CONVERGENCE_THRESHOLD,
                     active=None):
    """Circular adaptive Gaussian weights of a stack and the shapelet moments under them.

    HSM's ``find_mom_2`` (used by its KSB estimator): iterates the centre and
    width of a round Gaussian weight until the weighted centroid offset
    vanishes and the weighted radial moment matches the weight.  Unlike the
    elliptical iteration, it has no divergence tests besides the iteration
    limit (and NaN).

    Parameters
    ----------
    images : ndarray (n, ny, nx)
        Finite images in counts per pixel.
    x0, y0, sigma : array_like (n,)
        Starting centre (0-based pixel coordinates) and weight sigma (pixels).
    order : int
        Highest order of the returned shapelet moments.
    threshold : float
        Convergence criterion on the (dimensionless) step.
    active : bool array_like (n,), optional
        Images to measure (default all); the others get status ``MOMENTS_FAILED``.

    Returns
    -------
    dict
        ``x0, y0, sigma`` (n,) of the converged weight, ``niter`` and
        ``status`` (n,) int (0 or ``NOT_CONVERGED`` / ``MOMENTS_FAILED``), and
        ``moments (n, order + 1, order + 1)``: ``sum I psi_a(x - x0) psi_b(y -
        y0)`` with the orthonormal Hermite functions of the weight (``a`` the
        x order); NaN where the iteration failed.
    """
    images = np.ascontiguousarray(images, dtype=np.float64)
    n = images.shape[0]
    start = np.empty((3, n))
    start[0], start[1], start[2] = x0, y0, sigma
    act = np.empty(n, dtype=np.bool_)
    act[:] = True if active is None else active
    res = np.empty((n, 5))
    mom = np.empty((n, order + 1, order + 1))
    _circular_stack(images, start, act, float(threshold), int(order), res, mom)
    return {"x0": res[:, 0], "y0": res[:, 1], "sigma": res[:, 2], "niter": res[:, 3].astype(np.int64),
            "status": res[:, 4].astype(np.int64), "moments": mom}


def shapelet_moments(images, x0, y0, sigma, order=KSB_ORDER):
    """Shapelet moments ``(n, order + 1, order + 1)`` of ``images (n, ny, nx)`` under fixed round
    Gaussian weights of centre ``(x0, y0)`` and width ``sigma`` (arrays (n,)); see
    :func:`circular_moments`."""
    images = np.ascontiguousarray(images, dtype=np.float64)
    n = images.shape[0]
    mom = np.empty((n, order + 1, order + 1))
    _shapelet_stack(images, np.broadcast_to(np.asarray(x0, float), (n,)).copy(),
                    np.broadcast_to(np.asarray(y0, float), (n,)).copy(),
                    np.broadcast_to(np.asarray(sigma, float), (n,)).copy(), int(order), mom)
    return mom
