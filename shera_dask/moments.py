"""Batched adaptive moments and re-Gaussianization PSF correction.

A vectorised re-implementation of the HSM shape measurements used by the paper
(section 4.3 and 9.3; Hirata & Seljak 2003, Bernstein & Jarvis 2002) that
reproduces ``galsim.hsm.FindAdaptiveMom`` and
``galsim.hsm.EstimateShear(shear_est="REGAUSS")`` with their default settings.
The per-pixel work and the iterations run in compiled code (numba), image by
image, so each image converges on its own and costs what its own iterations
cost; the re-Gaussianization convolutions are batched FFTs over the stack.

Conventions
-----------
- Images are ``[..., y, x]`` arrays in counts per pixel.  Pixel ``[j, i]`` has
  its centre at ``x = i, y = j``: ``x0, y0`` are 0-based array coordinates.
  GalSim's ``moments_centroid`` for an image made with ``galsim.Image(array)``
  (bounds starting at 1) is ``(x0 + 1, y0 + 1)``.
- ``Mxx, Myy, Mxy`` are the adaptive second moments in pixels^2: the
  covariance of the best-fitting elliptical Gaussian, which is also the
  weight function at convergence.
- ``sigma = det(M)^(1/4)`` in pixels (GalSim's ``moments_sigma`` from
  ``FindAdaptiveMom``).
- ``e1, e2`` are *distortions* ``(Mxx - Myy, 2 Mxy) / (Mxx + Myy)``, i.e.
  GalSim's ``observed_shape.e1/.e2`` (``observed_shape`` is a ``Shear`` whose
  ``.g1/.g2`` would be the reduced shear; we compare distortions).
- ``e1_corr, e2_corr`` are the re-Gaussianization PSF-corrected distortions
  (GalSim's ``corrected_e1/e2``), ``R2`` the resolution factor
  ``1 - T_PSF / T_I'`` with ``T = Mxx + Myy`` of the PSF and of the
  re-Gaussianized image (``resolution_factor``).
- ``flux`` is the adaptive-moment flux ``2 A`` with ``A = sum(I w)`` and the
  weight ``w`` normalised to 1 at its centre (``FindAdaptiveMom``'s
  ``moments_amp``); it equals the total flux for a Gaussian.
- ``sigma_e = sqrt(4 pi sky_variance) sigma' / (R2 F')`` (GalSim's
  ``corrected_shape_err``) where ``sigma'`` is the size of the
  re-Gaussianized image and ``F'`` the Gaussian-quartic ("FIT") flux; it is
  the per-component error of the corrected distortion for white noise of
  ``sky_variance`` counts^2 per pixel (the shear error is ``sigma_e / 2``).
- ``snr = flux / (sigma sqrt(4 pi sky_variance))``: the S/N of the matched
  elliptical-Gaussian amplitude, ``A / sqrt(var * sum w^2)``; ``inf`` when
  ``sky_variance == 0``.

Implementation
--------------
The algorithm is HSM's (GalSim ``src/hsm/PSFCorr.cpp``), re-written for stacks:
the galaxy's adaptive moments from a round weight of sigma 5 px at the stamp's
true centre; the PSF's from sigma 3 px; REGAUSS measures the galaxy again from
a round weight of the measured size, builds ``I' = I + G_f * (G_P - P)`` with
HSM's boxes and its circular FFT convolution, measures I' starting from the
galaxy's moments, and applies the Bernstein & Jarvis correction with zero PSF
kurtosis.  The galaxy and PSF iterations use an accelerated update (Gaussian
solution + Anderson mixing) with HSM's fixed point and stopping rule, and
fall back to HSM's steps where it fails; the iteration on I' follows HSM's
bounded steps, because at low resolution e_corr depends on where that
iteration stops.  The weight is
evaluated only on HSM's pixel selection (an interval per row), by a
multiplicative recurrence along each row instead of one exponential per pixel.
Compiled functions are cached on disk (``cache=True``): the first call in a
fresh environment compiles them (about 10 s), later processes load them.

Failures never raise: each image gets a bit field ``flag`` (see :data:`FLAGS`)
and NaN in the quantities it could not measure.  Adaptive-moment failures set
everything to NaN; a failure of the PSF correction keeps the adaptive moments
(``flux, x0, y0, Mxx, Myy, Mxy, sigma, e1, e2, snr``) and sets
``e1_corr, e2_corr, R2, sigma_e`` to NaN.  ``flag == 0`` means every number is
valid.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.fft
from numba import njit

from shera_dask.errors import InputError

__all__ = ["FLAGS", "FLAG_DOC", "VARIABLES", "measure", "measure_arrays", "adaptive_moments"]

#: Bit values of the per-image ``flag``.
FLAGS = {
    "NAN_INPUT": 1,
    "NO_FLUX": 2,
    "NOT_CONVERGED": 4,
    "NON_POSITIVE_DEFINITE": 8,
    "MOMENTS_FAILED": 16,
    "BAD_PSF": 32,
    "PSF_MOMENTS_FAILED": 64,
    "REGAUSS_FAILED": 128,
    "SMALLER_THAN_PSF": 256,
    "GALSIM_ERROR": 512,
}

#: What each flag bit means.
FLAG_DOC = {
    "NAN_INPUT": "image has NaN or infinite pixels; nothing measured",
    "NO_FLUX": "image is all zeros; nothing measured",
    "NOT_CONVERGED": "adaptive moments did not converge within 400 iterations",
    "NON_POSITIVE_DEFINITE": "adaptive moments or weight became non-positive-definite",
    "MOMENTS_FAILED": ("adaptive moments diverged: a moment above 8000 px^2, centroid moved more than "
                       "15 px from the stamp centre, weight window off the image, or NaN"),
    "BAD_PSF": "this image's PSF has NaN pixels or a non-positive sum; no PSF correction",
    "PSF_MOMENTS_FAILED": "adaptive moments of the PSF failed; no PSF correction",
    "REGAUSS_FAILED": "adaptive moments of the re-Gaussianized image failed; no PSF correction",
    "SMALLER_THAN_PSF": "resolution R2 <= 0 (galaxy smaller than the PSF); no PSF correction",
    "GALSIM_ERROR": "method='galsim' only: galsim.hsm raised an error not classified above",
}

#: Output variables and their units.
VARIABLES = {
    "flux": ("counts", "adaptive-moment flux 2*sum(I w) (GalSim moments_amp of FindAdaptiveMom)"),
    "x0": ("pixel", "adaptive centroid x, 0-based array column (GalSim moments_centroid.x - 1)"),
    "y0": ("pixel", "adaptive centroid y, 0-based array row (GalSim moments_centroid.y - 1)"),
    "Mxx": ("pixel^2", "adaptive second moment xx"),
    "Myy": ("pixel^2", "adaptive second moment yy"),
    "Mxy": ("pixel^2", "adaptive second moment xy"),
    "sigma": ("pixel", "det(M)^(1/4)"),
    "e1": ("1", "observed distortion (Mxx-Myy)/(Mxx+Myy)"),
    "e2": ("1", "observed distortion 2 Mxy/(Mxx+Myy)"),
    "e1_corr": ("1", "re-Gaussianization PSF-corrected distortion e1 (GalSim corrected_e1)"),
    "e2_corr": ("1", "re-Gaussianization PSF-corrected distortion e2 (GalSim corrected_e2)"),
    "R2": ("1", "resolution factor 1 - T_PSF/T_gal (GalSim resolution_factor)"),
    "sigma_e": ("1", "per-component error of e_corr for white sky noise (GalSim corrected_shape_err)"),
    "snr": ("1", "S/N of the adaptive amplitude, flux/(sigma sqrt(4 pi sky_variance)); inf if no noise"),
    "flag": ("bit field", "0 = all valid; bits in attrs flag_<name>"),
}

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

_FLOAT_KEYS = ("flux", "x0", "y0", "Mxx", "Myy", "Mxy", "sigma", "e1", "e2",
               "e1_corr", "e2_corr", "R2", "sigma_e", "snr")
KEYS = _FLOAT_KEYS + ("flag",)

# Status codes of the adaptive-moment iteration (internal).
_OK, _ACTIVE = 0, -1
_S_NOT_CONVERGED = FLAGS["NOT_CONVERGED"]
_S_NON_PD = FLAGS["NON_POSITIVE_DEFINITE"]
_S_FAILED = FLAGS["MOMENTS_FAILED"]


# --------------------------------------------------------------------------------------
# adaptive moments
# --------------------------------------------------------------------------------------

# Anderson-accelerated steps are tried for at most this many iterations; after
# that an image continues with plain HSM steps.
_MAX_ACCELERATED = 30
# Repeat the galaxy's adaptive moments inside REGAUSS from a round weight, as HSM
# does.  Usually the same fixed point as the first pass, but not always on noisy
# images (where it decides whether HSM reports R2 <= 0), so it is kept.
_REPEAT_GALAXY_PASS = True
# Which adaptive-moment passes use the accelerated update (the others follow HSM's
# bounded steps exactly).  The iteration on the re-Gaussianized image never is: at
# low resolution e_corr (through rho4 of the last evaluation) depends on where it
# stops.  Following HSM's path in the PSF and second galaxy pass as well
# (_ACCELERATE_PSF = _ACCELERATE_REGAUSS_GALAXY = False; speed within noise) brings e_corr
# to within 2e-6 of GalSim's everywhere (accelerated: up to 2.5e-5 on the Sersic
# sample and 6e-4 at R2 ~ 0.02), and flags REGAUSS_FAILED the low-S/N images on which
# HSM's own iteration does not converge (S/N ~ 8: ~5% of images), as GalSim does;
# the accelerated pass measures those.
_ACCELERATE_GALAXY = True
_ACCELERATE_PSF = True
_ACCELERATE_REGAUSS_GALAXY = True
_ACCELERATE_REGAUSS = False
# Re-Gaussianization convolution (in double precision: float32 moves e_corr of poorly
# resolved images, R2 < 0.05, by up to 1e-3): an axis along which HSM's circular
# convolution does not wrap is transformed at the shortest sufficient length instead
# of HSM's N (same numbers to rounding; False uses N everywhere, as a check).
_SHORTEN_LINEAR_AXES = True
# Above this inverse variance (px^-2) of the weight along x, the row recurrence of
# the weight could overflow; such (degenerate) weights are evaluated pixel by pixel.
_RECURRENCE_MAX_IXX = 100.0

# The compiled kernels below work on one image at a time (a Python loop over an
# iteration costs more than the pixel sums of a small stamp); numba's "numpy" error
# model gives IEEE results (inf, NaN) instead of ZeroDivisionError, which the
# failure tests rely on.
_jit = njit(cache=True, nogil=True, error_model="numpy")


@_jit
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
    q = math.exp(-ixx)
    q2 = q * q
    q4 = q2 * q2
    q6 = q4 * q2
    q16 = (q4 * q4) * (q4 * q4)
    direct = ixx > _RECURRENCE_MAX_IXX
    for k in range(6):
        s[k] = 0.0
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
    for k in range(nrow):
        y = row_i[0, k]
        xa = row_i[1, k]
        xb = row_i[2, k]
        xc = row_f[2, k]
        dy = y - y0
        ry = dy * dy * inv_myy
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


@_jit
def _weighted_rho4(img, x0, y0, mxx, mxy, myy):
    """``sum(I w rho^4)`` over HSM's pixel selection (see :func:`_weighted_sums`); evaluated once
    per image, so with a single recurrence chain."""
    ny, nx = img.shape
    lim = MAX_MOMENT_NSIG2
    det = mxx * myy - mxy * mxy
    ixx = myy / det
    inv_myy = 1.0 / myy
    slope = mxy / myy
    hy = math.sqrt(lim * myy)
    ylo = max(0, int(math.ceil(y0 - hy)))
    yhi = min(ny - 1, int(math.floor(y0 + hy)))
    q = math.exp(-ixx)
    direct = ixx > _RECURRENCE_MAX_IXX
    total = 0.0
    for y in range(ylo, yhi + 1):
        dy = y - y0
        ry = dy * dy * inv_myy
        rem = lim - ry
        if rem <= 0.0:
            continue
        half = math.sqrt(rem / ixx)
        xc = x0 + slope * dy
        xa = max(0, int(math.ceil(xc - half)))
        xb = min(nx - 1, int(math.floor(xc + half)))
        if xa > xb:
            continue
        u = xa - xc
        if direct:
            for x in range(xa, xb + 1):
                u = x - xc
                rho2 = ixx * u * u + ry
                total += img[y, x] * math.exp(-0.5 * rho2) * rho2 * rho2
        else:
            g = math.exp(-0.5 * (ixx * u * u + ry))
            r = math.exp(-ixx * (u + 0.5))
            row = 0.0
            for x in range(xa, xb + 1):
                rho2 = ixx * u * u + ry
                row += img[y, x] * g * rho2 * rho2
                g *= r
                r *= q
                u += 1.0
            total += row
    return total


@_jit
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


@_jit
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


@_jit
def _iterate(img, p, threshold, accelerate, want_rho4, res):
    """Adaptive moments of one image from the start ``p = (x0, y0, Mxx, Mxy, Myy)``.

    Writes ``res = (A, x0, y0, Mxx, Mxy, Myy, rho4, niter, status)``: ``A`` and
    ``rho4`` (``sum(I w rho^4) / A``, NaN unless requested and converged) of the
    last evaluation, the final parameters, the iteration count and the status
    (``_OK`` or a failure bit).  See :func:`adaptive_moments`.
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
        if not (mxx * myy - mxy * mxy > 0 and mxx > 0 and myy > 0):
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
    if want_rho4 and status == _OK:
        res[6] = _weighted_rho4(img, pe[0], pe[1], pe[2], pe[3], pe[4]) / amp
    res[7] = niter
    res[8] = status


@_jit
def _iterate_stack(images, p, active, threshold, accelerate, want_rho4, res):
    """:func:`_iterate` on each active image of ``images (n, ny, nx)``; ``p (5, n)``, ``res (n, 9)``."""
    for i in range(images.shape[0]):
        if active[i]:
            _iterate(images[i], p[:, i], threshold, accelerate, want_rho4, res[i])
            if accelerate and res[i, 8] != _OK:
                # a failure is reported as HSM's own iteration meets it
                _iterate(images[i], p[:, i], threshold, False, want_rho4, res[i])
        else:
            res[i, :] = math.nan
            res[i, 7] = 0
            res[i, 8] = _S_FAILED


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
    moments, weight off the image, NaN).  Each image iterates on its own, in
    compiled code.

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
        (:func:`_gaussian_solution`) mixed with the previous iterate
        (Anderson(2)).  The fixed point and the stopping rule (HSM's update
        below ``threshold``) are unchanged, so results differ from HSM's only
        within HSM's own residual at stopping (~1e-7 relative), in fewer
        iterations.  An image whose accelerated iteration fails is iterated
        again with HSM's steps, so failures are those of HSM's own path.
        ``False`` follows HSM's bounded steps.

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
    res = np.empty((n, 9))
    _iterate_stack(images, p, act, float(threshold), bool(accelerate), bool(want_rho4), res)
    out = {"A": res[:, 0], "x0": res[:, 1], "y0": res[:, 2], "Mxx": res[:, 3], "Mxy": res[:, 4],
           "Myy": res[:, 5], "niter": res[:, 7].astype(np.int64), "status": res[:, 8].astype(np.int64)}
    if want_rho4:
        out["rho4"] = res[:, 6]
    return out


# --------------------------------------------------------------------------------------
# re-Gaussianization
# --------------------------------------------------------------------------------------

def _shear_compose(e1a, e2a, e1b, e2b):
    """Distortion of a round object distorted by ``ea`` then ``eb`` (Bernstein & Jarvis 2002, eq. 2-13)."""
    dot = e1a * e1b + e2a * e2b
    # (1 - sqrt(1 - |eb|^2)) / |eb|^2, written without the 0/0 at eb = 0.
    factor = 1.0 / (1.0 + np.sqrt(1.0 - e1b * e1b - e2b * e2b))
    cross = e2a * e1b - e1a * e2b
    e1 = (e1a + e1b + e2b * factor * cross) / (1.0 + dot)
    e2 = (e2a + e2b - e1b * factor * cross) / (1.0 + dot)
    return e1, e2


def _corrected_distortion(t_ratio, e1p, e2p, e1o, e2o, a4o):
    """Bernstein & Jarvis (2002, appendix) PSF correction for a PSF with zero radial kurtosis.

    Shears to the frame where the PSF is round, divides by the kurtosis-corrected
    resolution, shears back.  ``t_ratio = T_PSF / T_obs``; ``a4o`` the radial
    fourth-moment excess ``rho4/2 - 1`` of the observed image.
    """
    cosh_p = 1.0 / np.sqrt(1.0 - e1p * e1p - e2p * e2p)
    cosh_o = 1.0 / np.sqrt(1.0 - e1o * e1o - e2o * e2o)
    sig2ratio = t_ratio * cosh_o / cosh_p
    e1r, e2r = _shear_compose(e1o, e2o, -e1p, -e2p)
    cosh_r = 1.0 / np.sqrt(1.0 - e1r * e1r - e2r * e2r)
    resolution = 1.0 - sig2ratio * (1.0 + a4o) / (1.0 - a4o) / cosh_r
    return _shear_compose(e1r / resolution, e2r / resolution, e1p, e2p)


@_jit
def _nonzero_bounds(images, bounds):
    """Inclusive ``(ymin, ymax, xmin, xmax)`` of each image's non-zero pixels, into
    ``bounds (n, 4)``; ``(0, -1, 0, -1)`` for an all-zero image.  Scans inwards from
    each edge and stops at the first non-zero pixel, so a stamp with non-zero
    edges costs a few pixels."""
    n, ny, nx = images.shape
    for i in range(n):
        img = images[i]
        ymin = -1
        for y in range(ny):
            for x in range(nx):
                if img[y, x] != 0.0:
                    ymin = y
                    break
            if ymin >= 0:
                break
        if ymin < 0:
            bounds[i, 0], bounds[i, 1], bounds[i, 2], bounds[i, 3] = 0, -1, 0, -1
            continue
        ymax = ymin
        for y in range(ny - 1, ymin - 1, -1):
            found = False
            for x in range(nx):
                if img[y, x] != 0.0:
                    found = True
                    break
            if found:
                ymax = y
                break
        xmin = nx - 1
        for x in range(nx):
            found = False
            for y in range(ymin, ymax + 1):
                if img[y, x] != 0.0:
                    found = True
                    break
            if found:
                xmin = x
                break
        xmax = xmin
        for x in range(nx - 1, xmin - 1, -1):
            found = False
            for y in range(ymin, ymax + 1):
                if img[y, x] != 0.0:
                    found = True
                    break
            if found:
                xmax = x
                break
        bounds[i, 0], bounds[i, 1], bounds[i, 2], bounds[i, 3] = ymin, ymax, xmin, xmax


@_jit
def _good_fft_size(n):
    """GalSim's goodFFTSize: the smallest 2^k or 3 * 2^k (even) that is >= n."""
    if n <= 2:
        return 2
    p2 = 1 << max(1, int(math.ceil(math.log2(n * (1 - 1e-5)))))
    k = max(1, int(math.ceil(math.log2(n * (1 - 1e-5) / 3.0))))
    return min(p2, 3 * (1 << k))


@_jit
def _regauss_plan(gal, psf, psf_index, bounds, py, px, fpar, plan):
    """Boxes, FFT sizes and the deconvolved Gaussian of HSM's re-Gaussianization, per image.

    ``gal (n, 6)``: galaxy ``x0, y0, Mxx, Mxy, Myy, flux`` (flux = the
    Gaussian-quartic flux that normalises G_f); ``psf (m, 6)`` the same for the
    PSFs (flux = pixel sum).  Writes ``fpar (n, 5) = (fxx, fxy, fyy, ctr_x,
    ctr_y)``: the covariance of G_f (``M_gal - M_PSF`` with eigenvalues
    floored at 0.25 px^2, HSM's regauss_too_small = 1) and its centre in
    offsets ``d = (galaxy pixel) - (PSF pixel)``; and ``plan (n, 9) = (N,
    fx_lo, fx_hi, fy_lo, fy_hi, qx_lo, qx_hi, qy_lo, qy_hi)``: the FFT size and
    the inclusive boxes of G_f (``NSIG_RG`` sigma, within the offsets that
    reach the non-zero bounding box) and of the PSF residual (``NSIG_RG2``
    galaxy sigma + ``NSIG_RG`` G_f sigma around the PSF centre, on the PSF grid).
    """
    for i in range(gal.shape[0]):
        j = psf_index[i]
        fxx = gal[i, 2] - psf[j, 2]
        fxy = gal[i, 3] - psf[j, 3]
        fyy = gal[i, 4] - psf[j, 4]
        two_phi = math.atan2(2.0 * fxy, fxx - fyy)
        c2, s2 = math.cos(two_phi), math.sin(two_phi)
        a2 = 0.5 * (fxx + fyy + (fxx - fyy) * c2) + fxy * s2
        b2 = fxx + fyy - a2
        if a2 <= 0.25:
            a2 = 0.25
        if b2 <= 0.25:
            b2 = 0.25
        fxx = 0.5 * (a2 + b2 + (a2 - b2) * c2)
        fyy = 0.5 * (a2 + b2 - (a2 - b2) * c2)
        fxy = 0.5 * (a2 - b2) * s2
        ctr_x = gal[i, 0] - psf[j, 0]
        ctr_y = gal[i, 1] - psf[j, 1]
        sig_x = math.sqrt(max(fxx, 1.0))
        sig_y = math.sqrt(max(fyy, 1.0))
        fx_lo = float(bounds[i, 2] - (px - 1))
        fx_hi = float(bounds[i, 3])
        fy_lo = float(bounds[i, 0] - (py - 1))
        fy_hi = float(bounds[i, 1])
        if fx_lo < ctr_x - NSIG_RG * sig_x:
            fx_lo = math.floor(ctr_x - NSIG_RG * sig_x)
        if fx_hi > ctr_x + NSIG_RG * sig_x:
            fx_hi = math.ceil(ctr_x + NSIG_RG * sig_x)
        if fy_lo < ctr_y - NSIG_RG * sig_y:
            fy_lo = math.floor(ctr_y - NSIG_RG * sig_y)
        if fy_hi > ctr_y + NSIG_RG * sig_y:
            fy_hi = math.ceil(ctr_y + NSIG_RG * sig_y)
        r_x = NSIG_RG2 * math.sqrt(gal[i, 2]) + NSIG_RG * sig_x
        r_y = NSIG_RG2 * math.sqrt(gal[i, 4]) + NSIG_RG * sig_y
        qx_lo = int(max(math.floor(psf[j, 0] - r_x), 0.0))
        qx_hi = int(min(math.ceil(psf[j, 0] + r_x), px - 1.0))
        qy_lo = int(max(math.floor(psf[j, 1] - r_y), 0.0))
        qy_hi = int(min(math.ceil(psf[j, 1] + r_y), py - 1.0))
        s1 = max(int(fx_hi) - int(fx_lo), int(fy_hi) - int(fy_lo)) + 1
        s2b = max(qx_hi - qx_lo, qy_hi - qy_lo) + 1
        n3 = max(bounds[i, 1] - bounds[i, 0], bounds[i, 3] - bounds[i, 2]) + 1
        plan[i, 0] = _good_fft_size(max(max(s1 * 4 // 3, s2b * 4 // 3), n3))
        plan[i, 1], plan[i, 2], plan[i, 3], plan[i, 4] = int(fx_lo), int(fx_hi), int(fy_lo), int(fy_hi)
        plan[i, 5], plan[i, 6], plan[i, 7], plan[i, 8] = qx_lo, qx_hi, qy_lo, qy_hi
        fpar[i, 0], fpar[i, 1], fpar[i, 2], fpar[i, 3], fpar[i, 4] = fxx, fxy, fyy, ctr_x, ctr_y


@_jit
def _gaussian_box(mxx, mxy, myy, cx, cy, x_lo, y_lo, out):
    """``out[v, u] = exp(-rho^2 / 2)`` of covariance M at ``(x_lo + u - cx, y_lo + v - cy)``
    for the whole of ``out``; returns its sum."""
    det = mxx * myy - mxy * mxy
    ixx, ixy, iyy = myy / det, -mxy / det, mxx / det
    total = 0.0
    for v in range(out.shape[0]):
        dy = y_lo + v - cy
        for u in range(out.shape[1]):
            dx = x_lo + u - cx
            w = math.exp(-0.5 * (ixx * dx * dx + 2.0 * ixy * dx * dy + iyy * dy * dy))
            out[v, u] = w
            total += w
    return total


@_jit
def _fill_deconvolved(sel, plan, fpar, scale, fg):
    """G_f of the images ``sel`` on their boxes (cut to the FFT size), zero-padded into
    ``fg (k, Ly, Lx)`` and normalised to sum to ``scale[i]`` (flux_gal / flux_psf)."""
    for k in range(sel.size):
        i = sel[k]
        big_n = plan[i, 0]
        lx = min(big_n, plan[i, 2] - plan[i, 1] + 1)
        ly = min(big_n, plan[i, 4] - plan[i, 3] + 1)
        fg[k] = 0.0
        box = fg[k, :ly, :lx]
        total = _gaussian_box(fpar[i, 0], fpar[i, 1], fpar[i, 2], fpar[i, 3], fpar[i, 4],
                              plan[i, 1], plan[i, 3], box)
        norm = scale[i] / total
        for v in range(ly):
            for u in range(lx):
                box[v, u] *= norm


@_jit
def _fill_residual(psf_img, pmom, amp, big_n, qx_lo, qx_hi, qy_lo, qy_hi, out):
    """``G_P - P`` on the PSF box (cut to the FFT size), zero-padded into ``out``."""
    lx = min(big_n, qx_hi - qx_lo + 1)
    ly = min(big_n, qy_hi - qy_lo + 1)
    out[:] = 0.0
    box = out[:ly, :lx]
    _gaussian_box(pmom[2], pmom[3], pmom[4], pmom[0], pmom[1], qx_lo, qy_lo, box)
    for v in range(ly):
        for u in range(lx):
            box[v, u] = amp * box[v, u] - psf_img[qy_lo + v, qx_lo + u]


@_jit
def _add_convolution(out, sel, conv, row0, size_y, size_x, plan, bounds):
    """``out[i, p] += conv[k, p - o - (row0, 0)]`` for the images ``sel`` (``i = sel[k]``), where
    ``o = (fy_lo + qy_lo, fx_lo + qx_lo)`` is the origin of the circular convolution
    on the galaxy grid, over the part of the non-zero bounding box that its
    ``size_y x size_x`` grid covers."""
    for k in range(sel.size):
        i = sel[k]
        oy = plan[i, 3] + plan[i, 7]
        ox = plan[i, 1] + plan[i, 5]
        ylo = max(oy, bounds[i, 0])
        yhi = min(oy + size_y - 1, bounds[i, 1])
        xlo = max(ox, bounds[i, 2])
        xhi = min(ox + size_x - 1, bounds[i, 3])
        for y in range(ylo, yhi + 1):
            for x in range(xlo, xhi + 1):
                out[i, y, x] += conv[k, y - oy - row0, x - ox]


@_jit
def _multiply_spectra(spec, kres, which):
    """``spec[k] *= kres[which[k]]`` in place."""
    for k in range(spec.shape[0]):
        kr = kres[which[k]]
        sk = spec[k]
        for a in range(sk.shape[0]):
            for b in range(sk.shape[1]):
                sk[a, b] *= kr[a, b]


def _regaussianized(images, bounds, psfs, psf_index, gal, psf):
    """Re-Gaussianized images ``I' = I + G_f * (G_P - P)`` (Hirata & Seljak 2003, section 2.3).

    ``G_P`` is the PSF's best-fitting Gaussian, ``G_f`` the Gaussian of
    covariance ``M_gal - M_PSF`` (eigenvalues floored at 0.25 px^2) normalised
    to the galaxy's flux; both are truncated to the boxes HSM uses
    (``NSIG_RG`` sigma of G_f, ``NSIG_RG2`` galaxy sigma for the PSF residual).
    The convolution is HSM's circular one (see below); I' lives on each image's
    non-zero bounding box.

    Parameters
    ----------
    images : ndarray (n, ny, nx)
        Galaxy images; overwritten with I' (pass a copy).
    bounds : int ndarray (n, 4)
        Non-zero bounding boxes (ymin, ymax, xmin, xmax).
    psfs : ndarray (m, py, px)
        PSF images; image k uses ``psfs[psf_index[k]]``.
    gal : ndarray (n, 6)
        Galaxy adaptive moments ``x0, y0, Mxx, Mxy, Myy`` and ``flux`` (the
        Gaussian-quartic flux that normalises G_f).
    psf : ndarray (m, 6)
        PSF adaptive moments ``x0, y0, Mxx, Mxy, Myy`` and ``flux`` (pixel sum).

    Returns
    -------
    ndarray (n, ny, nx)
        ``images``, holding I'.
    """
    n = images.shape[0]
    py, px = psfs.shape[1:]
    fpar = np.empty((n, 5))
    plan = np.empty((n, 9), dtype=np.int64)
    _regauss_plan(gal, psf, psf_index, bounds, py, px, fpar, plan)
    scale = gal[:, 5] / psf[psf_index, 5]
    amp = psf[:, 5] / (2.0 * np.pi * np.sqrt(psf[:, 2] * psf[:, 4] - psf[:, 3] ** 2))

    # I' = I + G_f (*) (G_P - P), computed as HSM does: a circular convolution on an
    # N x N grid with both boxes at its origin, N = goodFFTSize(max(4/3 box sizes,
    # galaxy image size)); where the two boxes together exceed N the tails wrap
    # around, and reproducing that keeps I' identical to HSM's.  Along an axis where
    # they do not (the boxes' lengths l_f + l_r - 1 <= N), the circular convolution
    # is the linear one, which any transform length >= l_f + l_r - 1 gives exactly
    # (to rounding): that axis uses the shortest fast length instead of N.  The
    # transforms are done axis by axis so that the zero rows of the padded G_f boxes
    # and the output rows off the image are skipped.
    big = plan[:, 0]
    lfx = np.minimum(big, plan[:, 2] - plan[:, 1] + 1)
    lfy = np.minimum(big, plan[:, 4] - plan[:, 3] + 1)
    lin_x = lfx + np.minimum(big, plan[:, 6] - plan[:, 5] + 1) - 1
    lin_y = lfy + np.minimum(big, plan[:, 8] - plan[:, 7] + 1) - 1
    if _SHORTEN_LINEAR_AXES:
        group = big * 4 + 2 * (lin_x > big) + (lin_y > big)
    else:
        group = big * 4 + 3
    for key in np.unique(group):
        g = np.flatnonzero(group == key)
        big_n = int(key // 4)
        size_x = big_n if key & 2 else scipy.fft.next_fast_len(int(lin_x[g].max()), real=True)
        size_y = big_n if key & 1 else scipy.fft.next_fast_len(int(lin_y[g].max()))
        lx = int(lfx[g].max())
        ly = int(lfy[g].max())
        fg = np.empty((g.size, ly, lx))
        _fill_deconvolved(g, plan, fpar, scale, fg)
        # G_P - P: one per distinct (PSF, box).
        # (box coordinates < 2^12 and PSF index < 2^15 pack into one int64 key)
        keys = psf_index[g] << 48
        for c, shift in zip(range(5, 9), (36, 24, 12, 0)):
            keys |= plan[g, c] << shift
        uniq, first, which = np.unique(keys, return_index=True, return_inverse=True)
        which = which.reshape(-1)
        ub = plan[g[first]]
        rx = int(min(big_n, (ub[:, 6] - ub[:, 5]).max() + 1))
        ry = int(min(big_n, (ub[:, 8] - ub[:, 7]).max() + 1))
        resid = np.empty((uniq.size, ry, rx))
        for u in range(uniq.size):
            j = psf_index[g[first[u]]]
            _fill_residual(psfs[j], psf[j], amp[j], big_n, *ub[u, 5:9], resid[u])
        kres = scipy.fft.rfft2(resid, s=(size_y, size_x), workers=1)
        spec = np.zeros((g.size, size_y, size_x // 2 + 1), dtype=complex)
        spec[:, :ly] = scipy.fft.rfft(fg, n=size_x, axis=-1, workers=1)
        spec = scipy.fft.fft(spec, axis=-2, workers=1, overwrite_x=True)
        _multiply_spectra(spec, kres, which)
        spec = scipy.fft.ifft(spec, axis=-2, workers=1, overwrite_x=True)
        # Only the rows that land on the non-zero bounding box are needed.
        oy = plan[g, 3] + plan[g, 7]
        row_lo = int(max(0, (np.maximum(oy, bounds[g, 0]) - oy).min()))
        row_hi = int(min(size_y - 1, (np.minimum(oy + size_y - 1, bounds[g, 1]) - oy).max()))
        if row_hi < row_lo:
            continue
        conv = scipy.fft.irfft(spec[:, row_lo:row_hi + 1], n=size_x, axis=-1, workers=1)
        _add_convolution(images, g, conv, row_lo, size_y, size_x, plan, bounds)
    return images


# --------------------------------------------------------------------------------------
# input handling
# --------------------------------------------------------------------------------------

def _prepare(images, psf, sky_variance):
    """Validate and flatten the inputs.

    Returns ``(stack (N, ny, nx), lead_shape, psfs (m, py, px), psf_index (N,),
    sky (N,), shared_psf)``; raises :class:`InputError` on unusable arguments.
    """
    images = np.asarray(images)
    if images.ndim < 2:
        raise InputError(f"images must have at least 2 dimensions (..., y, x); got shape {images.shape}")
    if not (np.issubdtype(images.dtype, np.floating) or np.issubdtype(images.dtype, np.integer)):
        raise InputError(f"images must be real numbers; got dtype {images.dtype}")
    lead = images.shape[:-2]
    ny, nx = images.shape[-2:]
    if ny < 1 or nx < 1:
        raise InputError(f"images have an empty pixel grid {images.shape[-2:]}")
    stack = images.reshape((-1, ny, nx)).astype(float, copy=False)
    n = stack.shape[0]

    psf = np.asarray(psf)
    if not (np.issubdtype(psf.dtype, np.floating) or np.issubdtype(psf.dtype, np.integer)):
        raise InputError(f"psf must be real numbers; got dtype {psf.dtype}")
    if psf.ndim == 2:
        shared = True
        psfs = psf.astype(float)[None]
        psf_index = np.zeros(n, dtype=np.int64)
    elif psf.ndim >= 3 and psf.shape[:-2] == lead:
        shared = False
        psfs = psf.reshape((-1,) + psf.shape[-2:]).astype(float, copy=False)
        psf_index = np.arange(n, dtype=np.int64)
    else:
        raise InputError(
            f"psf must be one 2-D image or one per image with the images' leading shape {lead}; "
            f"got psf shape {psf.shape} for images of shape {images.shape}")
    if min(psfs.shape[1:]) < 1:
        raise InputError(f"psf has an empty pixel grid {psfs.shape[1:]}")
    if shared:
        if not np.all(np.isfinite(psfs)):
            raise InputError("psf has NaN or infinite pixels")
        total = psfs.sum()
        if not total > 0:
            raise InputError(f"psf must have a positive sum; its pixels sum to {total!r}")

    sky = np.asarray(sky_variance, dtype=float)
    try:
        sky = np.broadcast_to(sky, lead).reshape(n)
    except ValueError:
        raise InputError(f"sky_variance of shape {sky.shape} does not broadcast to the images' "
                         f"leading shape {lead}") from None
    if not np.all(np.isfinite(sky) & (sky >= 0)):
        raise InputError("sky_variance must be finite and >= 0")
    return stack, lead, psfs, psf_index, sky, shared


def _empty_results(n):
    out = {k: np.full(n, np.nan) for k in _FLOAT_KEYS}
    out["flag"] = np.zeros(n, dtype=np.uint32)
    return out


def _finish(out, sky):
    """Fill ``snr`` (shared by both backends) from flux, sigma and the sky variance."""
    with np.errstate(invalid="ignore", divide="ignore"):
        noise = out["sigma"] * np.sqrt(4.0 * np.pi * sky)
        out["snr"] = np.where(np.isfinite(out["flux"]), out["flux"] / noise, np.nan)
    return out


# --------------------------------------------------------------------------------------
# native backend
# --------------------------------------------------------------------------------------

def _measure_native(stack, psfs, psf_index, sky):
    n, ny, nx = stack.shape
    out = _empty_results(n)
    flag = out["flag"]
    if n == 0:
        return out

    stack = np.ascontiguousarray(stack, dtype=np.float64)
    # A sum is finite exactly when all its terms are (barring overflow near 1e308).
    finite = np.isfinite(stack.sum(axis=(1, 2)))
    flag[~finite] |= FLAGS["NAN_INPUT"]
    work = np.where(finite[:, None, None], stack, 0.0) if not finite.all() else stack
    bounds = np.empty((n, 4), dtype=np.int64)
    _nonzero_bounds(work, bounds)
    empty = finite & (bounds[:, 1] < 0)
    flag[finite & empty] |= FLAGS["NO_FLUX"]
    ok = finite & ~empty

    # PSFs: check each distinct one.
    m, py, px = psfs.shape
    psf_good = np.isfinite(psfs).all(axis=(1, 2))
    psf_flux = np.where(psf_good, np.where(psf_good[:, None, None], psfs, 0.0).sum(axis=(1, 2)), np.nan)
    psf_good &= psf_flux > 0
    bad_psf = ~psf_good[psf_index]
    flag[bad_psf] |= FLAGS["BAD_PSF"]
    psf_work = np.where(psf_good[:, None, None], psfs, 0.0)
    used = np.zeros(m, dtype=bool)
    used[psf_index[ok & ~bad_psf]] = True

    # Adaptive moments of the galaxies from a round weight of sigma 5 px at the stamp's
    # true centre, and of the PSFs from sigma 3 px (HSM's defaults).
    xc, yc = 0.5 * (nx - 1), 0.5 * (ny - 1)
    g2, gp2 = GUESS_SIGMA ** 2, GUESS_SIGMA_PSF ** 2
    gal_start = (np.full(n, xc), np.full(n, yc), np.full(n, g2), np.zeros(n), np.full(n, g2))
    psf_start = (np.full(m, 0.5 * (px - 1)), np.full(m, 0.5 * (py - 1)), np.full(m, gp2),
                 np.zeros(m), np.full(m, gp2))
    want_rho4 = not _REPEAT_GALAXY_PASS
    mom = adaptive_moments(work, *gal_start, active=ok, want_rho4=want_rho4, accelerate=_ACCELERATE_GALAXY)
    pm = adaptive_moments(psf_work, *psf_start, active=psf_good & used, accelerate=_ACCELERATE_PSF)
    st = np.where(ok, mom["status"], 0)
    flag |= st.astype(np.uint32)
    ok &= st == 0
    with np.errstate(invalid="ignore"):
        mxx, mxy, myy = mom["Mxx"], mom["Mxy"], mom["Myy"]
        t = mxx + myy
        sel = {"flux": 2.0 * mom["A"], "x0": mom["x0"], "y0": mom["y0"], "Mxx": mxx, "Myy": myy,
               "Mxy": mxy, "sigma": (mxx * myy - mxy * mxy) ** 0.25, "e1": (mxx - myy) / t,
               "e2": 2.0 * mxy / t}
    for k, v in sel.items():
        out[k] = np.where(ok, v, np.nan)

    psf_ok = pm["status"] == 0
    failed_psf = ~psf_ok[psf_index] & ~bad_psf
    flag[ok & failed_psf] |= FLAGS["PSF_MOMENTS_FAILED"]
    corr = ok & psf_ok[psf_index] & ~bad_psf
    if not corr.any():
        return _finish(out, sky)

    # HSM's REGAUSS measures the galaxy again from a round weight of the measured
    # size; its moments, amplitude and rho4 (Gaussian-quartic flux) feed REGAUSS.
    if _REPEAT_GALAXY_PASS:
        sig2 = np.where(corr, out["sigma"] ** 2, 1.0)
        gal = adaptive_moments(work, np.where(corr, mom["x0"], xc), np.where(corr, mom["y0"], yc),
                               sig2, np.zeros(n), sig2, want_rho4=True, active=corr,
                               accelerate=_ACCELERATE_REGAUSS_GALAXY)
        bad = corr & (gal["status"] != 0)
        flag[bad] |= FLAGS["REGAUSS_FAILED"]
        corr &= ~bad
        if not corr.any():
            return _finish(out, sky)
    else:
        gal = mom

    idx = np.flatnonzero(corr)
    names = ("x0", "y0", "Mxx", "Mxy", "Myy")
    galsub = np.stack([gal[k][idx] for k in names] + [gal["rho4"][idx] * gal["A"][idx]], axis=1)
    # Only the distinct PSFs that are used go into the residual computation.
    if psfs.shape[0] == 1:
        uniq, inv = np.zeros(1, dtype=np.int64), np.zeros(idx.size, dtype=np.int64)
    else:
        uniq, inv = np.unique(psf_index[idx], return_inverse=True)
        inv = inv.reshape(-1)
    psfd = np.stack([pm[k][uniq] for k in names] + [psf_flux[uniq]], axis=1)
    prime = _regaussianized(work[idx], bounds[idx], psf_work[uniq], inv, galsub, psfd)

    rg = adaptive_moments(prime, *galsub[:, :5].T, want_rho4=True, accelerate=_ACCELERATE_REGAUSS)
    with np.errstate(invalid="ignore", divide="ignore"):
        gxx, gxy, gyy = rg["Mxx"], rg["Mxy"], rg["Myy"]
        good = (rg["status"] == 0) & (gxx > 0) & (gyy > 0) & (gxx * gyy > gxy * gxy)
        tg = gxx + gyy
        pxx, pxy, pyy = psfd[inv, 2], psfd[inv, 3], psfd[inv, 4]
        tp = pxx + pyy
        e1c, e2c = _corrected_distortion(tp / tg, (pxx - pyy) / tp, 2.0 * pxy / tp,
                                         (gxx - gyy) / tg, 2.0 * gxy / tg, 0.5 * rg["rho4"] - 1.0)
        r2 = 1.0 - tp / tg
        sig_prime = (gxx * gyy - gxy * gxy) ** 0.25
        sig_e = np.sqrt(4.0 * np.pi * sky[idx]) * sig_prime / (r2 * galsub[:, 5])
    good &= np.isfinite(e1c) & np.isfinite(e2c)
    small = good & ~(r2 > 0)
    f = np.zeros(idx.size, dtype=np.uint32)
    f[~good] = FLAGS["REGAUSS_FAILED"]
    f[small] = FLAGS["SMALLER_THAN_PSF"]
    flag[idx] |= f
    fine = f == 0
    for k, v in (("e1_corr", e1c), ("e2_corr", e2c), ("R2", r2), ("sigma_e", sig_e)):
        out[k][idx] = np.where(fine, v, np.nan)
    return _finish(out, sky)


# --------------------------------------------------------------------------------------
# galsim backend (reference)
# --------------------------------------------------------------------------------------

def _galsim_flag(message, stage):
    msg = message.lower()
    if "all 0" in msg:
        return FLAGS["NO_FLUX"]
    if stage == "moments":
        if "too many iterations" in msg:
            return FLAGS["NOT_CONVERGED"]
        if "positive definite" in msg or "positive-definite" in msg or "singular" in msg:
            return FLAGS["NON_POSITIVE_DEFINITE"]
        if ("adaptive moment failed" in msg or "bounds" in msg or "nan" in msg
                or "min/max" in msg):
            return FLAGS["MOMENTS_FAILED"]
        return FLAGS["GALSIM_ERROR"]
    if "unphysical" in msg:
        return FLAGS["SMALLER_THAN_PSF"]
    return FLAGS["REGAUSS_FAILED"]


def _measure_galsim(stack, psfs, psf_index, sky):
    try:
        import galsim
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise InputError("method='galsim' needs GalSim: pip install 'shera-dask[galsim]'") from err
    n = stack.shape[0]
    out = _empty_results(n)
    flag = out["flag"]
    psf_images = {}
    psf_status = {}
    for i in range(n):
        img = stack[i]
        if not np.all(np.isfinite(img)):
            flag[i] |= FLAGS["NAN_INPUT"]
            continue
        gimg = galsim.Image(np.ascontiguousarray(img, dtype=float))
        res = galsim.hsm.FindAdaptiveMom(gimg, strict=False)
        if res.error_message:
            flag[i] |= _galsim_flag(res.error_message, "moments")
            continue
        # Recover M from sigma and the distortion: T = 2 sigma^2 / sqrt(1 - e^2).
        e1, e2 = res.observed_shape.e1, res.observed_shape.e2
        tr = 2.0 * res.moments_sigma ** 2 / math.sqrt(1.0 - e1 * e1 - e2 * e2)
        mxx, myy, mxy = 0.5 * tr * (1.0 + e1), 0.5 * tr * (1.0 - e1), 0.5 * tr * e2
        out["flux"][i] = res.moments_amp
        out["x0"][i] = res.moments_centroid.x - gimg.xmin
        out["y0"][i] = res.moments_centroid.y - gimg.ymin
        out["Mxx"][i], out["Myy"][i], out["Mxy"][i] = mxx, myy, mxy
        out["sigma"][i] = res.moments_sigma
        out["e1"][i], out["e2"][i] = e1, e2

        j = int(psf_index[i])
        if j not in psf_images:
            p = psfs[j]
            good = bool(np.all(np.isfinite(p)) and p.sum() > 0)
            psf_images[j] = galsim.Image(np.ascontiguousarray(p, dtype=float)) if good else None
            if good:
                pr = galsim.hsm.FindAdaptiveMom(psf_images[j], guess_sig=GUESS_SIGMA_PSF, strict=False)
                psf_status[j] = 0 if not pr.error_message else FLAGS["PSF_MOMENTS_FAILED"]
            else:
                psf_status[j] = FLAGS["BAD_PSF"]
        if psf_status[j]:
            flag[i] |= psf_status[j]
            continue
        sh = galsim.hsm.EstimateShear(gimg, psf_images[j], sky_var=float(sky[i]),
                                      shear_est="REGAUSS", strict=False)
        if sh.error_message:
            flag[i] |= _galsim_flag(sh.error_message, "regauss")
            continue
        out["e1_corr"][i], out["e2_corr"][i] = sh.corrected_e1, sh.corrected_e2
        out["R2"][i] = sh.resolution_factor
        out["sigma_e"][i] = sh.corrected_shape_err
    return _finish(out, sky)


# --------------------------------------------------------------------------------------
# public interface
# --------------------------------------------------------------------------------------

def measure_arrays(images, psf, *, sky_variance=0.0, method="native"):
    """Adaptive moments and re-Gaussianization PSF correction of a stack of images.

    Parameters
    ----------
    images : array_like (..., ny, nx)
        Images in counts per pixel, ``[y, x]``.
    psf : array_like (py, px) or (..., py, px)
        One PSF image for the whole stack (any normalisation, positive sum), or
        one per image with the same leading shape as ``images``.  It must be
        the PSF as it appears in the images (pixel response included).
    sky_variance : float or array_like broadcastable to ``images.shape[:-2]``
        Variance of the white sky noise per pixel, counts^2; sets ``sigma_e``
        and ``snr`` (0 gives ``sigma_e = 0``, ``snr = inf``).
    method : {"native", "galsim"}
        ``"native"``: the vectorised implementation here.  ``"galsim"``: call
        ``galsim.hsm.FindAdaptiveMom`` and ``galsim.hsm.EstimateShear(REGAUSS)``
        image by image (reference; needs GalSim).

    Returns
    -------
    dict of ndarray, each of shape ``images.shape[:-2]``
        ``flux, x0, y0, Mxx, Myy, Mxy, sigma, e1, e2, e1_corr, e2_corr, R2,
        sigma_e, snr`` (float64; see the module docstring for definitions and
        units) and ``flag`` (uint32 bit field, :data:`FLAGS`).

    Raises
    ------
    InputError
        Images with fewer than 2 dimensions; a PSF whose shape matches neither
        one image nor one per image; a shared PSF with NaN pixels or a
        non-positive sum; a negative or mismatched ``sky_variance``; an unknown
        ``method``.  Bad individual images (NaN, all zero) and bad per-image
        PSFs are flagged instead.
    """
    if method not in ("native", "galsim"):
        raise InputError(f"method must be 'native' or 'galsim'; got {method!r}")
    stack, lead, psfs, psf_index, sky, _ = _prepare(images, psf, sky_variance)
    if method == "native":
        out = _measure_native(stack, psfs, psf_index, sky)
    else:
        out = _measure_galsim(stack, psfs, psf_index, sky)
    return {k: out[k].reshape(lead) for k in KEYS}


def measure(images, psf, *, sky_variance=0.0, method="native"):
    """Measure a stack of images and return an ``xarray.Dataset``.

    Same arguments and numbers as :func:`measure_arrays`.  The dataset's dims
    are the leading dims of ``images``: named ``image_0, image_1, ...``, or
    taken (with their coordinates) from ``images`` when it is an
    ``xarray.DataArray`` whose last two dims are the pixel axes.  Each variable
    carries ``units`` and ``description`` attributes; the dataset attributes
    document the flag bits (``flag_<NAME>`` = bit value and ``flag_meanings``),
    the method and the conventions.
    """
    import xarray as xr

    dims = None
    coords = {}
    data = images
    if isinstance(images, xr.DataArray):
        dims = tuple(images.dims[:-2])
        coords = {name: c for name, c in images.coords.items()
                  if set(c.dims) <= set(dims)}
        data = images.values
    if isinstance(psf, xr.DataArray):
        psf = psf.values
    res = measure_arrays(data, psf, sky_variance=sky_variance, method=method)
    lead = res["flag"].shape
    if dims is None:
        dims = tuple(f"image_{i}" for i in range(len(lead)))
    # fastpath: the results are plain numpy arrays, and xarray's general path would import
    # dask.array (when installed) to check for dask arrays: 0.2-0.3 s of the first call
    variables = {k: xr.Variable(dims, np.ascontiguousarray(res[k]),
                                {"units": VARIABLES[k][0], "description": VARIABLES[k][1]}, fastpath=True)
                 for k in KEYS}
    ds = xr.Dataset(variables, coords=coords)
    ds.attrs.update({
        "method": method,
        "centroid_convention": "0-based numpy pixel coordinates, x = column, y = row; "
                               "GalSim moments_centroid = (x0 + 1, y0 + 1) for bounds starting at 1",
        "ellipticity": "distortion (Mxx - Myy, 2 Mxy) / (Mxx + Myy)",
        "psf_correction": "re-Gaussianization (Hirata & Seljak 2003), GalSim hsm defaults",
        "flag_meanings": "; ".join(f"{name}={bit}: {FLAG_DOC[name]}" for name, bit in FLAGS.items()),
        **{f"flag_{name}": bit for name, bit in FLAGS.items()},
    })
    return ds
