"""Compiled (numba) kernels of HSM's adaptive-moment iteration, and the HSM parameters they use.

The kernels work image by image, so that each image converges on its own and costs
what its own iterations cost: the elliptical-Gaussian weighted pixel sums (with HSM's
pixel selection), HSM's bounded update, the accelerated update and its convergence
check, and the iteration of a stack.  The numpy entry point is
:func:`shera_dask.measurement.adaptive.adaptive_moments`; the HSM parameters here are
shared with :mod:`shera_dask.measurement.shapelets` and
:mod:`shera_dask.measurement.regauss`.

Pixel ``[j, i]`` has its centre at ``x = i, y = j`` (0-based array
coordinates); moments are in pixels^2.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .flags import FLAGS

__all__ = ["BOUND_CORRECT_WT", "CONVERGENCE_THRESHOLD", "GUESS_SIGMA", "GUESS_SIGMA_PSF", "MAX_AMOMENT", "MAX_ASHIFT",
           "MAX_ITERATIONS", "MAX_MOMENT_NSIG2", "NSIG_RG", "NSIG_RG2", "kernel_jit"]

# GalSim's HSMParams defaults, which these routines reproduce.
GUESS_SIGMA = 5.0          # initial weight sigma of the galaxy, pixels
GUESS_SIGMA_PSF = 3.0      # initial weight sigma of the PSF, pixels
CONVERGENCE_THRESHOLD = 1e-6
MAX_ITERATIONS = 400
BOUND_CORRECT_WT = 0.25    # largest step per iteration, in units of the weight's minor axis
MAX_AMOMENT = 8000.0       # pixels^2
MAX_ASHIFT = 15.0          # pixels, from the initial centroid guess
NSIG_RG = 3.0              # truncation of the deconvolved Gaussian, sigma
NSIG_RG2 = 3.6             # truncation of the PSF residual, galaxy sigma
# Pixels with weight below convergence_threshold/10 are left out of the sums.
MAX_MOMENT_NSIG2 = -2.0 * math.log(CONVERGENCE_THRESHOLD / 10.0)

# Status codes of the adaptive-moment iteration (internal).
_OK, _ACTIVE = 0, -1
_S_NOT_CONVERGED = FLAGS["NOT_CONVERGED"]
_S_NON_PD = FLAGS["NON_POSITIVE_DEFINITE"]
_S_FAILED = FLAGS["MOMENTS_FAILED"]

# Anderson-accelerated steps are tried for at most this many iterations; after
# that an image continues with plain HSM steps.
_MAX_ACCELERATED = 30
# A weight whose minor-axis variance (px^2) is below this has collapsed onto a line or a
# point (a single bright pixel, a one-pixel-wide line): HSM's bounded steps shrink it
# geometrically from there, never recovering, and galsim.hsm reports NON_POSITIVE_DEFINITE
# ("collapsed to singular moment matrix") where HSM's plain check (det M > 0) never fires.
# GalSim's threshold is not documented; probed as a black box it fires at minor-axis
# variances from 1e-9 to 1.5e-4 px^2 depending on the image (no single threshold on the
# variance or det M reproduces it).  Any floor in the collapse regime gives the same flag;
# on pure-noise stamps (1280, seeds 30-45 of tests/measurement/test_moments.py's low-S/N sample) 1e-10
# disagrees with galsim.hsm on 9, 1e-12 or 1e-16 on 10, 1e-8 on 12.
_COLLAPSED_VARIANCE = 1e-10
# Above this inverse variance (px^-2) of the weight along x, the row recurrence of
# the weight could overflow; such (degenerate) weights are evaluated pixel by pixel.
_RECURRENCE_MAX_IXX = 100.0

# The compiled kernels below work on one image at a time (a Python loop over an
# iteration costs more than the pixel sums of a small stamp); numba's "numpy" error
# model gives IEEE results (inf, NaN) instead of ZeroDivisionError, which the
# failure tests rely on.
kernel_jit = njit(cache=True, nogil=True, error_model="numpy")


@kernel_jit
def _weight_rows(img, x0, y0, mxx, mxy, myy, row_i, row_f):
    """The rows of HSM's pixel selection for an elliptical-Gaussian weight, for the row sums.

    Row by row, rho^2 is ``ixx (dx - c)^2 + dy^2 / Myy`` with ``c = dy Mxy / Myy``: the
    pixels with ``rho^2 < MAX_MOMENT_NSIG2`` are an interval, along which the weight is a
    Gaussian in ``dx``.  Fills, for the ``nrow`` non-empty rows, ``row_i[:, k] = (y, xa, xb)``
    and ``row_f[:, k] = (w(xa), w(xa + 1) / w(xa), xc)`` (``xc = x0 + c``); with ``direct``
    (``ixx > _RECURRENCE_MAX_IXX``) ``row_f[:2, k]`` hold the exponents instead.  The
    exponentials are taken in a separate pass, so that those of different rows overlap in
    the CPU.  Returns ``(nrow, ixx, q = exp(-ixx), direct)``.
    """
    ny, nx = img.shape
    lim = MAX_MOMENT_NSIG2
    det = mxx * myy - mxy * mxy
    ixx = myy / det
    inv_ixx = det / myy
    inv_myy = 1.0 / myy
    slope = mxy / myy
    hy = math.sqrt(lim * myy)
    ylo = max(0, int(math.ceil(y0 - hy)))
    yhi = min(ny - 1, int(math.floor(y0 + hy)))
    direct = ixx > _RECURRENCE_MAX_IXX
    nrow = 0
    for y in range(ylo, yhi + 1):
        dy = y - y0
        ry = dy * dy * inv_myy
        rem = lim - ry
        if rem <= 0.0:
            continue
        half = math.sqrt(rem * inv_ixx)
        xc = x0 + slope * dy
        xa = max(0, int(math.ceil(xc - half)))
        xb = min(nx - 1, int(math.floor(xc + half)))
        if xa > xb:
            continue
        u = xa - xc
        row_i[0, nrow] = y
        row_i[1, nrow] = xa
        row_i[2, nrow] = xb
        row_f[0, nrow] = -0.5 * (ixx * u * u + ry)
        row_f[1, nrow] = -ixx * (u + 0.5)
        row_f[2, nrow] = xc
        nrow += 1
    if not direct:
        for k in range(nrow):
            row_f[0, k] = math.exp(row_f[0, k])
            row_f[1, k] = math.exp(row_f[1, k])
    return nrow, ixx, math.exp(-ixx), direct


# Inlined into the kernels (the same machine code as written out in each).  Not kernel_jit: never
# compiled on its own, its cache entry would stay missing and read as a cold cache to
# workflow.runtime.compiled_code_cached.
@njit(inline="always")
def _row(row_i, row_f, k, y0, inv_myy):
    """Row ``k`` of :func:`_weight_rows`: ``(y, xa, xb, xc, dy = y - y0, ry = dy^2 / Myy)``."""
    y = row_i[0, k]
    xa = row_i[1, k]
    xb = row_i[2, k]
    xc = row_f[2, k]
    dy = y - y0
    return y, xa, xb, xc, dy, dy * dy * inv_myy


@kernel_jit
def _weighted_sums(img, x0, y0, mxx, mxy, myy, s, row_i, row_f):
    """Elliptical-Gaussian weighted sums of one image, with HSM's pixel selection.

    ``s[:] = sum(I w) * (1, dx, dy, dx^2, dx dy, dy^2)`` with ``dx = x - x0``,
    ``dy = y - y0``, ``w = exp(-rho^2 / 2)``, ``rho^2 = d^T M^-1 d``, over the
    pixels with ``rho^2 < MAX_MOMENT_NSIG2``.  Row by row, rho^2 is
    ``ixx (dx - c)^2 + dy^2 / Myy`` with ``c = dy Mxy / Myy``: the pixels kept
    are an interval, and along it the weight is a Gaussian in ``dx`` evaluated
    by a two-term multiplicative recurrence (two exponentials per row instead
    of one per pixel; relative error ~ (row length)^2 * 1e-16).  ``M`` must be
    positive-definite.  ``row_i (3, ny)`` int64 and ``row_f (3, ny)`` float64
    are scratch space: the rows' intervals and exponentials are set up in a
    first pass, so that the exponentials of different rows overlap in the CPU.
    """
    nrow, ixx, q, direct = _weight_rows(img, x0, y0, mxx, mxy, myy, row_i, row_f)
    inv_myy = 1.0 / myy
    q2 = q * q
    q4 = q2 * q2
    q6 = q4 * q2
    q16 = (q4 * q4) * (q4 * q4)
    for k in range(6):
        s[k] = 0.0
    for k in range(nrow):
        y, xa, xb, xc, dy, ry = _row(row_i, row_f, k, y0, inv_myy)
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        u = xa - xc
        if direct:
            for x in range(xa, xb + 1):
                u = x - xc
                v = img[y, x] * math.exp(-0.5 * (ixx * u * u + ry))
                dx = x - x0
                s0 += v
                s1 += v * dx
                s2 += v * dx * dx
        else:
            # Four interleaved chains (pixels xa + j + 4t, j = 0..3): lane j's weight
            # steps by m_j = r_j r_(j+1) r_(j+2) r_(j+3), where r_k = g_(k+1) / g_k, and
            # m_j itself by q^16; independent chains let the pixels pipeline.
            g0 = row_f[0, k]
            r = row_f[1, k]
            g1 = g0 * r
            g2 = g1 * (r * q)
            g3 = g2 * (r * q2)
            m0 = (r * r) * (r * r) * q6
            m1 = m0 * q4
            m2 = m1 * q4
            m3 = m2 * q4
            a0 = a1 = a2 = a3 = 0.0
            b0 = b1 = b2 = b3 = 0.0
            c0 = c1 = c2 = c3 = 0.0
            dx = xa - x0
            x = xa
            rl = 1.0              # q^(x - xa)
            while x + 3 <= xb:
                v0 = img[y, x] * g0
                v1 = img[y, x + 1] * g1
                v2 = img[y, x + 2] * g2
                v3 = img[y, x + 3] * g3
                a0 += v0
                a1 += v1
                a2 += v2
                a3 += v3
                b0 += v0 * dx
                b1 += v1 * (dx + 1.0)
                b2 += v2 * (dx + 2.0)
                b3 += v3 * (dx + 3.0)
                c0 += v0 * dx * dx
                c1 += v1 * (dx + 1.0) * (dx + 1.0)
                c2 += v2 * (dx + 2.0) * (dx + 2.0)
                c3 += v3 * (dx + 3.0) * (dx + 3.0)
                g0 *= m0
                g1 *= m1
                g2 *= m2
                g3 *= m3
                m0 *= q16
                m1 *= q16
                m2 *= q16
                m3 *= q16
                rl *= q4
                dx += 4.0
                x += 4
            # the last 0-3 pixels continue lane 0
            rr = r * rl
            while x <= xb:
                v0 = img[y, x] * g0
                a0 += v0
                b0 += v0 * dx
                c0 += v0 * dx * dx
                g0 *= rr
                rr *= q
                dx += 1.0
                x += 1
            s0 = (a0 + a1) + (a2 + a3)
            s1 = (b0 + b1) + (b2 + b3)
            s2 = (c0 + c1) + (c2 + c3)
        s[0] += s0
        s[1] += s1
        s[2] += dy * s0
        s[3] += s2
        s[4] += dy * s1
        s[5] += dy * dy * s0


@kernel_jit
def _weighted_rho4(img, x0, y0, mxx, mxy, myy, row_i, row_f):
    """``sum(I w rho^4)`` over HSM's pixel selection, on the rows of :func:`_weight_rows` (``row_i,
    row_f`` scratch space as for :func:`_weighted_sums`); evaluated once per image, so with a single
    recurrence chain."""
    nrow, ixx, q, direct = _weight_rows(img, x0, y0, mxx, mxy, myy, row_i, row_f)
    inv_myy = 1.0 / myy
    total = 0.0
    for k in range(nrow):
        y, xa, xb, xc, dy, ry = _row(row_i, row_f, k, y0, inv_myy)
        if direct:
            for x in range(xa, xb + 1):
                u = x - xc
                rho2 = ixx * u * u + ry
                total += img[y, x] * math.exp(-0.5 * rho2) * rho2 * rho2
        else:
            g = row_f[0, k]
            r = row_f[1, k]
            u = xa - xc
            row = 0.0
            for x in range(xa, xb + 1):
                rho2 = ixx * u * u + ry
                row += img[y, x] * g * rho2 * rho2
                g *= r
                r *= q
                u += 1.0
            total += row
    return total


@kernel_jit
def _weighted_moments4(img, x0, y0, mxx, mxy, myy, m, row_i, row_f):
    """``m[a, b] = sum(I w dx^a dy^b)`` for ``a + b <= 4`` over HSM's pixel selection.

    The same weight, rows and recurrence as :func:`_weighted_sums` (two interleaved chains per
    row); ``m (5, 5)``, the entries with ``a + b > 4`` are left zero; ``row_i (3, ny)`` int64 and
    ``row_f (3, ny)`` float64 are scratch space.
    """
    nrow, ixx, q, direct = _weight_rows(img, x0, y0, mxx, mxy, myy, row_i, row_f)
    inv_myy = 1.0 / myy
    q2 = q * q
    q4 = q2 * q2
    m[:, :] = 0.0
    for k in range(nrow):
        y, xa, xb, xc, dy, ry = _row(row_i, row_f, k, y0, inv_myy)
        a0 = b0 = c0 = d0 = e0 = 0.0
        a1 = b1 = c1 = d1 = e1 = 0.0
        dx = xa - x0
        x = xa
        g0 = row_f[0, k]
        if not direct:
            # two interleaved chains (pixels xa + 2t and xa + 2t + 1): weight ratios over two
            # pixels r_k r_(k+1), themselves stepping by q^4
            r = row_f[1, k]
            g1 = g0 * r
            m0 = r * r * q
            m1 = m0 * q2
            while x + 1 <= xb:
                v0 = img[y, x] * g0
                v1 = img[y, x + 1] * g1
                a0 += v0
                a1 += v1
                v0 *= dx
                v1 *= dx + 1.0
                b0 += v0
                b1 += v1
                v0 *= dx
                v1 *= dx + 1.0
                c0 += v0
                c1 += v1
                v0 *= dx
                v1 *= dx + 1.0
                d0 += v0
                d1 += v1
                e0 += v0 * dx
                e1 += v1 * (dx + 1.0)
                g0 *= m0
                g1 *= m1
                m0 *= q4
                m1 *= q4
                dx += 2.0
                x += 2
        # pixel by pixel: every pixel of a direct row, the last one of an odd-length chain
        while x <= xb:
            if direct:
                u = x - xc
                g0 = math.exp(-0.5 * (ixx * u * u + ry))
            v0 = img[y, x] * g0
            a0 += v0
            v0 *= dx
            b0 += v0
            v0 *= dx
            c0 += v0
            v0 *= dx
            d0 += v0
            e0 += v0 * dx
            dx += 1.0
            x += 1
        t0, t1, t2, t3, t4 = a0 + a1, b0 + b1, c0 + c1, d0 + d1, e0 + e1
        py = 1.0
        for b in range(5):
            m[0, b] += t0 * py
            if b < 4:
                m[1, b] += t1 * py
            if b < 3:
                m[2, b] += t2 * py
            if b < 2:
                m[3, b] += t3 * py
            if b < 1:
                m[4, b] += t4 * py
            py *= dy


@kernel_jit
def _dmoment(m, a, b, k, a11, a12, a22):
    """``d/dp_k sum(I w dx^a dy^b)`` through the weight alone, from the moments ``m``
    (:func:`_weighted_moments4`); ``p = (x0, y0, Mxx, Mxy, Myy)``, ``(a11, a12, a22)`` = ``M^-1``.
    With ``u = M^-1 d``: ``dw/dx0 = w u_x``, ``dw/dMxx = w u_x^2 / 2``, ``dw/dMxy = w u_x u_y``."""
    if k == 0:
        return a11 * m[a + 1, b] + a12 * m[a, b + 1]
    if k == 1:
        return a12 * m[a + 1, b] + a22 * m[a, b + 1]
    if k == 2:
        cx, cy = a11, a12
        return 0.5 * (cx * cx * m[a + 2, b] + 2.0 * cx * cy * m[a + 1, b + 1] + cy * cy * m[a, b + 2])
    if k == 4:
        cx, cy = a12, a22
        return 0.5 * (cx * cx * m[a + 2, b] + 2.0 * cx * cy * m[a + 1, b + 1] + cy * cy * m[a, b + 2])
    return (a11 * a12 * m[a + 2, b] + (a11 * a22 + a12 * a12) * m[a + 1, b + 1]
            + a12 * a22 * m[a, b + 2])


@kernel_jit
def _hsm_rate(m, p, jac, tmp):
    """Bound on the asymptotic convergence rate of HSM's iteration at the weight ``p``.

    HSM's (unbounded) update is ``x0 -> x0 + 2 B / A``, ``M -> 4 C / A - M`` with ``A, B, C``
    the weighted flux, first and second moments; near a fixed point its steps are below
    HSM's bound, so the error evolves by the update's Jacobian ``J``, whose entries are
    weighted moments up to fourth order (``m`` from :func:`_weighted_moments4`).  Returns
    ``min_k ||K^k||^(1/k)`` over ``k = 1, 2, 4, 8, 16`` (``K`` = ``J`` in units of the weight's
    size: centre by its minor-axis sigma, covariance by its minor-axis variance, as HSM
    measures its steps; infinity norm): an upper bound on the spectral radius of ``J``, i.e.
    on the factor by which HSM's step shrinks per iteration there.  0 for an elliptical
    Gaussian (the update is then exact); ``inf`` if it cannot be evaluated.  ``jac, tmp (5, 5)``
    are scratch space.
    """
    mxx, mxy, myy = p[2], p[3], p[4]
    det = mxx * myy - mxy * mxy
    amp = m[0, 0]
    semi_b2 = 0.5 * (mxx + myy - math.hypot(mxx - myy, 2.0 * mxy))
    if not (det > 0.0 and semi_b2 > 0.0 and amp != 0.0 and math.isfinite(amp)):
        return math.inf
    a11, a12, a22 = myy / det, -mxy / det, mxx / det
    shift = math.sqrt(semi_b2)
    for k in range(5):
        da = _dmoment(m, 0, 0, k, a11, a12, a22)
        for i in range(5):
            a, b = (1, 0) if i == 0 else (0, 1) if i == 1 else (2, 0) if i == 2 else (1, 1) if i == 3 else (0, 2)
            g = _dmoment(m, a, b, k, a11, a12, a22)
            # the moments' explicit dependence on the centre, through dx = x - x0
            if k == 0 and a > 0:
                g -= a * m[a - 1, b]
            if k == 1 and b > 0:
                g -= b * m[a, b - 1]
            g = (g - m[a, b] * da / amp) / amp                 # d (S_ab / A) / d p_k
            v = 2.0 * g if i < 2 else 4.0 * g
            if i == k:
                v += 1.0 if i < 2 else -1.0
            # K = D J D^-1 with D = diag(1/shift, 1/shift, 1/semi_b2, ...)
            jac[i, k] = v * ((shift if k < 2 else semi_b2) / (shift if i < 2 else semi_b2))
    best = math.inf
    for j in range(5):
        norm = 0.0
        for i in range(5):
            row = 0.0
            for k in range(5):
                row += abs(jac[i, k])
            norm = max(norm, row)
        if not math.isfinite(norm):
            return math.inf
        best = min(best, norm ** (1.0 / 2 ** j))
        if j < 4:
            for i in range(5):
                for k in range(5):
                    t = 0.0
                    for l in range(5):
                        t += jac[i, l] * jac[l, k]
                    tmp[i, k] = t
            for i in range(5):
                for k in range(5):
                    jac[i, k] = tmp[i, k]
    return best


@kernel_jit
def _hsm_step(s, p, d):
    """HSM's bounded update of the weight, from the weighted sums ``s`` (see :func:`_weighted_sums`).

    Writes the step into ``d`` (new parameters ``p + d``) and returns
    ``(conv, semi_b2)``: HSM's convergence measure (largest bounded update, in
    units of the weight's minor axis; NaN if any update is NaN) and the
    weight's minor-axis variance.
    """
    amp = s[0]
    mxx, mxy, myy = p[2], p[3], p[4]
    semi_b2 = 0.5 * (mxx + myy - math.hypot(mxx - myy, 2.0 * mxy))
    shift = math.sqrt(semi_b2)
    d[0] = 2.0 * s[1] / (amp * shift)
    d[1] = 2.0 * s[2] / (amp * shift)
    d[2] = 4.0 * (s[3] / amp - 0.5 * mxx) / semi_b2
    d[3] = 4.0 * (s[4] / amp - 0.5 * mxy) / semi_b2
    d[4] = 4.0 * (s[5] / amp - 0.5 * myy) / semi_b2
    conv = 0.0
    for k in range(5):
        v = d[k]
        if v > BOUND_CORRECT_WT:
            v = BOUND_CORRECT_WT
        elif v < -BOUND_CORRECT_WT:
            v = -BOUND_CORRECT_WT
        conv = max(conv, abs(v))
        d[k] = v * (shift if k < 2 else semi_b2)
    for k in range(5):
        if math.isnan(d[k]):
            conv = math.nan
    return conv, semi_b2


@kernel_jit
def _gaussian_solution(s, p, q):
    """Weight parameters that would be exact if the object were an elliptical Gaussian.

    For a Gaussian object (centre xo, covariance O) under a Gaussian weight
    (x0, M): with b = B/A and S2 = C/A - b b^T, S2 = (M^-1 + O^-1)^-1 and
    b = S2 O^-1 (xo - x0).  Solving for (xo, O) gives a Newton-like map with
    HSM's fixed point (b = 0, C/A = M/2), written into ``q``.  Returns
    whether it is usable: S2 and O positive-definite, O within a factor 4 of
    M in trace and xo within one minor-axis sigma of x0.
    """
    amp = s[0]
    b1, b2 = s[1] / amp, s[2] / amp
    s11 = s[3] / amp - b1 * b1
    s12 = s[4] / amp - b1 * b2
    s22 = s[5] / amp - b2 * b2
    ds = s11 * s22 - s12 * s12
    mxx, mxy, myy = p[2], p[3], p[4]
    dm = mxx * myy - mxy * mxy
    p11 = s22 / ds - myy / dm
    p12 = -s12 / ds + mxy / dm
    p22 = s11 / ds - mxx / dm
    dp = p11 * p22 - p12 * p12
    q[2], q[3], q[4] = p22 / dp, -p12 / dp, p11 / dp
    u1 = (s22 * b1 - s12 * b2) / ds
    u2 = (s11 * b2 - s12 * b1) / ds
    d1 = q[2] * u1 + q[3] * u2
    d2 = q[3] * u1 + q[4] * u2
    q[0] = p[0] + d1
    q[1] = p[1] + d2
    t_new, t_old = q[2] + q[4], mxx + myy
    semi_b2 = 0.5 * (t_old - math.hypot(mxx - myy, 2.0 * mxy))
    return ((ds > 0) and (s11 > 0) and (dp > 0) and (p11 > 0) and (t_new < 4.0 * t_old)
            and (t_new > 0.25 * t_old) and (d1 * d1 + d2 * d2 < semi_b2))


@kernel_jit
def _iterate(img, p, threshold, accelerate, want_rho4, want_rate, res, work):
    """Adaptive moments of one image from the start ``p = (x0, y0, Mxx, Mxy, Myy)``.

    Writes ``res = (A, x0, y0, Mxx, Mxy, Myy, rho4, niter, status, rate)``: ``A`` and
    ``rho4`` (``sum(I w rho^4) / A``, NaN unless requested and converged) of the
    last evaluation, the final parameters, the iteration count, the status
    (``_OK`` or a failure bit) and, if ``want_rate`` and converged, HSM's convergence
    rate at the last evaluation (:func:`_hsm_rate`; else NaN).  ``work (3, 5, 5)`` is
    scratch space.  See :func:`~shera_dask.measurement.adaptive.adaptive_moments`.
    """
    ny, nx = img.shape
    lim = MAX_MOMENT_NSIG2
    s = np.empty(6)
    row_i = np.empty((3, ny), dtype=np.int64)
    row_f = np.empty((3, ny))
    d = np.empty(5)
    q = np.empty(5)
    new = np.empty(5)
    pe = np.empty(5)
    fs = np.empty(5)
    qh = np.zeros((2, 5))       # Anderson history: the last two Gaussian solutions
    fh = np.zeros((2, 5))       # and their scaled residuals
    p = p.copy()
    sx, sy = p[0], p[1]
    amp = math.nan
    shift0 = 0.0
    n_hist = 0
    niter = 0
    status = _ACTIVE
    while status == _ACTIVE:
        mxx, mxy, myy = p[2], p[3], p[4]
        if not (mxx * myy - mxy * mxy > 0 and mxx > 0 and myy > 0
                and 0.5 * (mxx + myy - math.hypot(mxx - myy, 2.0 * mxy)) > _COLLAPSED_VARIANCE):
            status = _S_NON_PD
            break
        # the weight's support must overlap the image
        hx = math.sqrt(lim * mxx)
        hy = math.sqrt(lim * myy)
        if (max(0.0, math.ceil(p[0] - hx)) > min(nx - 1.0, math.floor(p[0] + hx))
                or max(0.0, math.ceil(p[1] - hy)) > min(ny - 1.0, math.floor(p[1] + hy))):
            status = _S_FAILED
            break
        _weighted_sums(img, p[0], p[1], mxx, mxy, myy, s, row_i, row_f)
        amp = s[0]
        for k in range(5):
            pe[k] = p[k]
        conv, semi_b2 = _hsm_step(s, p, d)
        shift = math.sqrt(semi_b2)
        if niter == 0:
            shift0 = shift
        if shift < shift0:
            conv = conv * shift0 / shift
        for k in range(5):
            new[k] = p[k] + d[k]
        if accelerate:
            use = niter < _MAX_ACCELERATED and _gaussian_solution(s, p, q)
            # Anderson(2) mixing with the last two Gaussian solutions, residuals scaled
            # by the weight's size (2x2 least squares in closed form).
            for k in range(5):
                fs[k] = (q[k] - p[k]) / (shift if k < 2 else semi_b2)
            g00 = g01 = g11 = r0 = r1 = 0.0
            for k in range(5):
                d0 = fs[k] - fh[0, k] if n_hist > 0 else 0.0
                d1 = fs[k] - fh[1, k] if n_hist > 1 else 0.0
                g00 += d0 * d0
                g01 += d0 * d1
                g11 += d1 * d1
                r0 += d0 * fs[k]
                r1 += d1 * fs[k]
            ridge = 1e-10 * (g00 + g11) + 1e-300
            g00 += ridge
            g11 += ridge
            det2 = g00 * g11 - g01 * g01
            c0 = (g11 * r0 - g01 * r1) / det2
            c1 = (g00 * r1 - g01 * r0) / det2
            mix = use and abs(c0) + abs(c1) < 5.0
            for k in range(5):
                d[k] = q[k] - c0 * (q[k] - qh[0, k]) - c1 * (q[k] - qh[1, k])
                fh[1, k] = fh[0, k]
                qh[1, k] = qh[0, k]
                fh[0, k] = fs[k]
                qh[0, k] = q[k]
            mix = mix and d[2] > 0 and d[4] > 0 and d[2] * d[4] > d[3] * d[3]
            n_hist = min(n_hist + 1, 2) if use else 0
            if use:
                for k in range(5):
                    new[k] = d[k] if mix else q[k]
        for k in range(5):
            p[k] = new[k]
        niter += 1

        if conv <= threshold:
            status = _OK
        bad = math.isnan(conv)
        for k in range(5):
            bad = bad or math.isnan(new[k])
        if bad:
            status = _S_FAILED
        if niter > MAX_ITERATIONS:
            status = _S_NOT_CONVERGED
        if (abs(new[2]) > MAX_AMOMENT or abs(new[3]) > MAX_AMOMENT or abs(new[4]) > MAX_AMOMENT
                or abs(new[0] - sx) > MAX_ASHIFT or abs(new[1] - sy) > MAX_ASHIFT):
            status = _S_FAILED
        if not semi_b2 > 0:
            status = _S_NON_PD
    res[0] = amp
    for k in range(5):
        res[1 + k] = p[k]
    res[6] = math.nan
    res[9] = math.nan
    if status == _OK and want_rate:
        # the moments to fourth order of the last evaluation give both rho4 and the rate
        m = work[0]
        _weighted_moments4(img, pe[0], pe[1], pe[2], pe[3], pe[4], m, row_i, row_f)
        res[9] = _hsm_rate(m, pe, work[1], work[2])
        if want_rho4:
            det = pe[2] * pe[4] - pe[3] * pe[3]
            a11, a12, a22 = pe[4] / det, -pe[3] / det, pe[2] / det
            res[6] = (a11 * a11 * m[4, 0] + 4.0 * a11 * a12 * m[3, 1]
                      + (4.0 * a12 * a12 + 2.0 * a11 * a22) * m[2, 2] + 4.0 * a12 * a22 * m[1, 3]
                      + a22 * a22 * m[0, 4]) / amp
    elif want_rho4 and status == _OK:
        res[6] = _weighted_rho4(img, pe[0], pe[1], pe[2], pe[3], pe[4], row_i, row_f) / amp
    res[7] = niter
    res[8] = status


@kernel_jit
def _iterate_stack(images, p, active, threshold, accelerate, want_rho4, rate_max, res):
    """:func:`_iterate` on each active image of ``images (n, ny, nx)``; ``p (5, n)``, ``res (n, 10)``.

    With ``accelerate``, an image is iterated again with HSM's own steps from the start
    where the accelerated iteration fails or ends where HSM's rate exceeds ``rate_max``.
    """
    work = np.empty((3, 5, 5))
    check = accelerate and rate_max < math.inf
    for i in range(images.shape[0]):
        if active[i]:
            _iterate(images[i], p[:, i], threshold, accelerate, want_rho4, check, res[i], work)
            # a failure, or a fixed point where HSM's own iteration may converge too slowly
            # or not reach it, is reported as HSM's own iteration meets it
            if accelerate and (res[i, 8] != _OK or (check and not res[i, 9] <= rate_max)):
                _iterate(images[i], p[:, i], threshold, False, want_rho4, False, res[i], work)
        else:
            res[i, :] = math.nan
            res[i, 7] = 0
            res[i, 8] = _S_FAILED
