"""The SHERA Fourier reconvolution kernel, evaluated exactly on the target grid.

Given a high-resolution galaxy stamp ``I_C`` and its PSF ``G_C`` (same pixel
scale ``p_C``), a target PSF ``G_T`` (pixel scale ``p_T``, including the
target pixel response) and lensing Jacobians ``A`` (observed -> intrinsic
coordinates, ``x_i = A x_o``), the simulated target image has the Fourier
transform (paper eqs. E:f, E:pdkern, E:linshearft)

    H(k) = G_T(k) / |det A| * I_C(q) T(q) / Y(q),      q = A^(-T) k,
    T(q) = Y(q) / G_C(q),    Y(q) = 1 / (1 + |c / G_C(q)|^n)   (c = 0.5, n = 20),

i.e. the pseudo-deconvolved image sheared, divided by its (sheared)
effective PSF ``Y`` and multiplied by the target PSF.  SHERA evaluated the
sheared spectrum by cubic interpolation on the big high-resolution grid and
then resampled the real-space image with ``congrid``; both steps are
interpolation errors of ~1e-3 (paper section 8.1).

Here nothing is interpolated.  ``H`` is band-limited by ``G_T``, so only the
``N_T x N_T`` frequencies of the output stamp are needed.  At each of them
``I_C(q)`` and ``G_C(q)`` are the discrete-time Fourier transforms of the
*finite* input stamps, evaluated at the sheared, off-grid frequency ``q``
with a type-2 non-uniform FFT (finufft) to ~1e-9 relative accuracy
(:data:`NUFFT_EPS`).  The DTFT of a finite stamp is the transform of that
stamp zero-padded to infinity, so no explicit padding is needed at all: the
input FFT is only as large as the stamp (rounded up to a multiple of 8 pixels,
so that similar stamps share finufft plans; times finufft's oversampling).  The
output stamp then comes from one inverse real DFT: an FFT of the internal
grid, or, where its side has a large prime factor, direct sums at the
stamp's own pixels only.

Everything is vectorised over the variants (shear x rotation): the image
and the PSF (and their exact quarter turns, for 90-degree rotations) are
transformed at all variants' frequencies in one NUFFT call per stamp, and variants
related by quarter turns of the galaxy and of the sky frame (opposite shears)
share those frequencies (:func:`rotation_classes`).  One compiled pass
(numba) then applies the deconvolution and the target PSF and folds the
aliases onto the output spectra.  The result is cut from a periodic grid
that holds the sheared input plus a margin (:func:`internal_grid_size`), and
what the wings of the grid's periodic copies still put into the stamp is
subtracted to second order in the galaxy's size over the grid period (the
target PSF's own wrap-around and its derivatives, weighted by the sheared
galaxy's flux, centroid and second moments: :func:`wrap_correction_terms`).

The band limit (paper section 5.2), for this kernel.  ``T / Y = 1 / G_C`` is
applied wherever ``Y >= Y_FLOOR`` (|G_C| >= 0.199): there the output is the
sheared galaxy times G_T exactly, whatever Y (0.999 or 0.5).  Only where
``Y < Y_FLOOR`` is the filter kept, and the output misses
``G_T(k) (1 - Y(q)) I(q)`` of the galaxy's PSF-free transform I.  With
``|I(q)| <= flux``, every output pixel is wrong by at most ``flux * B``,

    B = (1 / N^2) sum_{k: Y(q) < Y_FLOOR} |G_T(k)| (1 - Y(q))

over the ``N x N`` internal grid's frequencies (aliases included):
:attr:`Reconvolution.band_limit_excess`, flagged above :data:`BAND_LIMIT_TOL`.
The input noise is multiplied by ``|G_T(k) / G_C(q)|`` (``Y / G_C`` below the
floor); its maximum, :attr:`Reconvolution.noise_gain`, is 1 at k = 0 and
must not exceed it (:data:`NOISE_GAIN_TOL`): a larger gain means the target is
sharper than the HST PSF somewhere and the HST noise would be amplified.
"""

from __future__ import annotations

import functools
import threading
import weakref
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from .psf import TargetPSF, output_frequencies

#: SHERA's pseudo-deconvolution threshold c and exponent n of Y = 1 / (1 + |c/G_C|^n)
PD_THRESHOLD = 0.5
PD_EXPONENT = 20
#: where the filter Y is below this, the division by Y is not undone (see `reconvolve`): there the
#: output lacks the factor 1 - Y of the galaxy's true transform.  Y = 1e-8 is |G_C| = 0.5 * 10^(-8/20)
#: = 0.199 (SHERA's c = 0.5, n = 20); above it the kernel divides by G_C exactly.
Y_FLOOR = 1e-8
#: default tolerance on the band-limit bound (`Reconvolution.band_limit_excess`): the largest output
#: pixel error, as a fraction of the output's total flux, that the frequencies where the division by Y
#: is not undone can cause.  1e-7 of the flux is ~1e-6 of the peak of a PSF-sized image; a target
#: sharper than the HST PSF gives 1e-2 to 1e-1, a broad one 1e-12 or less (docs/interfaces.md).
BAND_LIMIT_TOL = 1e-7
#: default tolerance on the noise gain (`Reconvolution.noise_gain`): the largest factor by which the
#: kernel multiplies the input's Fourier amplitude, max |G_T(k) / G_C(A^(-T) k)|.  Above 1 the output
#: is sharper than the HST image at some frequency and the HST noise there is amplified.
NOISE_GAIN_TOL = 1.0 + 1e-6  # the gain is 1 at k = 0 (to round-off and NUFFT_EPS)
#: requested relative accuracy of the non-uniform FFTs.  The kernel width it needs sets the speed
#: (1e-7 is ~1.3x faster); the GalSim comparison of tests/test_simulation.py gives the same |de| and
#: shear response (to 3 digits) for 1e-9, 1e-8 and 1e-7.  1e-9 keeps the exactness tests (flux,
#: rotations, linearity) at the 1e-9 level.
NUFFT_EPS = 1e-9
#: stamps with more pixels than this use finufft's low oversampling (1.25; smaller FFT, wider kernel)
NUFFT_LOW_UPSAMPLING_PIXELS = 200 * 200
#: the internal output grid extends this many target-PSF FWHMs beyond the sheared input stamp on each side.
#: With the second-order wrap correction, 3 FWHM leaves 0.2-7e-6 of the peak on the bundled galaxies
#: (vs a 14-FWHM margin), the worst case per target below what the first-order correction left at 4 FWHM
#: (Kolmogorov 0.8": 2.9e-6 vs 4.3e-6, 0.6": 3.9e-6 vs 9.2e-6, Moffat 0.7": 6.7e-6 vs 9.0e-6), on a grid
#: ~20% smaller per side for small stamps (1.3-1.4x faster)
WRAP_MARGIN_FWHM = 3.0
#: the far wings of the target PSF that still wrap around the internal grid are subtracted (see
#: :func:`wrap_correction`); the reference they are measured against is periodic on a grid this many
#: times larger (its own wrap is 4^(-11/3) = 0.6% of the correction for Kolmogorov wings)
WRAP_REFERENCE_FACTOR = 4
#: output frequencies (aliases of an analytic target included) where |G_T| (relative to G_T(0) = 1)
#: is below this are not evaluated: each would add at most this fraction of the flux to one output
#: mode, and all of them together at most `Reconvolution.truncation_bound` of the flux to any pixel
GT_NEGLIGIBLE = 1e-8
#: Jacobians equal to this many decimals share their Fourier evaluations in `rotation_classes`
#: (a difference of 1e-12 in a shear moves the image by far less than the NUFFT tolerance)
JACOBIAN_MATCH_DECIMALS = 12


def dtft(array: np.ndarray, qx, qy, *, eps: float | None = None) -> np.ndarray:
    """Discrete-time Fourier transform of a 2-D stamp at arbitrary frequencies.

    Parameters
    ----------
    array : ndarray (ny, nx), real or complex
        The stamp; its origin is the centre pixel ``(ny // 2, nx // 2)``.
    qx, qy : array_like, broadcastable to a common shape ``S``
        Frequencies in radians per pixel (any value; the DTFT is 2 pi periodic).
    eps : float, optional
        Requested relative accuracy of the non-uniform FFT (default :data:`NUFFT_EPS`).

    Returns
    -------
    ndarray S, complex
        ``sum_{y,x} array[y, x] exp(-i (qx (x - nx//2) + qy (y - ny//2)))``.
    """
    return dtft_stack([array], qx, qy, eps=eps)[0]


def dtft_stack(arrays, qx, qy, *, eps: float | None = None) -> np.ndarray:
    """DTFTs of several stamps (any shapes) at the same frequencies, in one non-uniform FFT.

    The stamps are zero-padded to a common shape with their centre pixels
    aligned, which leaves each DTFT unchanged.

    Returns
    -------
    ndarray (len(arrays),) + S, complex
    """
    return _dtft_at(arrays, _FoldedPoints.of(qx, qy), eps=eps)


class _FoldedPoints:
    """Frequencies folded into [-pi, pi) for finufft, with where the zero frequency is; read-only.

    A kernel call reuses the same object for every galaxy with the same frequency plan and pixel
    scale (cached on the plan), so the finufft plan of a stamp shape keeps its points set between
    calls instead of sorting them again."""

    __slots__ = ("shape", "fx", "fy", "zero")

    @classmethod
    def of(cls, qx, qy):
        qx, qy = np.broadcast_arrays(np.asarray(qx, float), np.asarray(qy, float))
        self = cls()
        self.shape = qx.shape
        # folding is exact, since the DTFT is 2 pi periodic
        self.fx = np.remainder(qx.ravel() + np.pi, 2.0 * np.pi) - np.pi
        self.fy = np.remainder(qy.ravel() + np.pi, 2.0 * np.pi) - np.pi
        self.zero = np.flatnonzero((self.fx == 0.0) & (self.fy == 0.0))
        for a in (self.fx, self.fy, self.zero):
            a.flags.writeable = False
        return self


def _dtft_at(arrays, points: _FoldedPoints, *, eps: float | None = None) -> np.ndarray:
    """:func:`dtft_stack` at prepared frequencies."""
    shape = points.shape
    if points.fx.size == 0:
        return np.zeros((len(arrays),) + shape, complex)
    # stamps are padded to a multiple of NUFFT_SHAPE_STEP pixels: the DTFT is unchanged, and a run's many
    # stamp shapes share a few finufft plans, which then keep their points between galaxies
    ny = -(-max(a.shape[0] for a in arrays) // NUFFT_SHAPE_STEP) * NUFFT_SHAPE_STEP
    nx = -(-max(a.shape[1] for a in arrays) // NUFFT_SHAPE_STEP) * NUFFT_SHAPE_STEP
    coeffs = np.zeros((len(arrays), ny, nx), complex)
    for i, a in enumerate(arrays):
        y0, x0 = ny // 2 - a.shape[0] // 2, nx // 2 - a.shape[1] // 2
        coeffs[i, y0:y0 + a.shape[0], x0:x0 + a.shape[1]] = a
    plan = _nufft_plan(ny, nx, len(arrays), eps or NUFFT_EPS)
    if getattr(plan, "_shera_points", None) is not points:
        plan.setpts(points.fy, points.fx)
        plan._shera_points = points  # (finufft keeps references to the point arrays it was given)
    out = plan.execute(coeffs if len(arrays) > 1 else coeffs[0]).reshape(len(arrays), -1)
    # the zero frequency is the total flux: make it exact, so fluxes are conserved to round-off
    out[:, points.zero] = coeffs.sum(axis=(-2, -1))[:, None]
    return out.reshape((len(arrays),) + shape)


#: the stamp sides of a NUFFT plan are rounded up to a multiple of this (see `_dtft_at`)
NUFFT_SHAPE_STEP = 8
_PLANS = threading.local()
#: finufft plans kept per thread (one per stamp shape and transform count); planning costs ~1 ms a call
PLAN_CACHE_SIZE = 32


def _nufft_plan(ny: int, nx: int, n_trans: int, eps: float):
    """A reusable single-threaded type-2 finufft plan for (n_trans, ny, nx) stamps (per thread)."""
    import finufft

    cache = getattr(_PLANS, "plans", None)
    if cache is None:
        cache = _PLANS.plans = {}
    key = (ny, nx, n_trans, eps)
    plan = cache.get(key)
    if plan is None:
        if len(cache) >= PLAN_CACHE_SIZE:
            cache.pop(next(iter(cache)))
        upsampfac = 1.25 if ny * nx > NUFFT_LOW_UPSAMPLING_PIXELS else 2.0
        plan = cache[key] = finufft.Plan(2, (ny, nx), n_trans=n_trans, eps=eps, isign=-1, nthreads=1,
                                         upsampfac=upsampfac)
    return plan


def jacobians(shears, rotations=(0.0,), kappa: float = 0.0) -> np.ndarray:
    """Observed -> intrinsic coordinate maps for every shear x rotation pair (see :func:`_jacobians`).

    The result for the same shears, rotations and convergence is computed once (a loop over
    galaxies repeats them); each call gets its own copy.
    """
    g = np.asarray(shears, float)
    r = np.asarray(rotations, float)
    return _cached_jacobians(g.tobytes(), g.shape, r.tobytes(), r.shape, float(kappa)).copy()


@functools.lru_cache(maxsize=32)
def _cached_jacobians(g_bytes, g_shape, r_bytes, r_shape, kappa):
    g = np.frombuffer(g_bytes, float).reshape(g_shape)
    r = np.frombuffer(r_bytes, float).reshape(r_shape)
    return _jacobians(g, r, kappa)


def _jacobians(shears, rotations=(0.0,), kappa: float = 0.0) -> np.ndarray:
    """Observed -> intrinsic coordinate maps for every shear x rotation pair.

    The intrinsic galaxy is first rotated counter-clockwise by each angle,
    then sheared (area-preserving form of DESIGN.md section 3) and magnified
    by ``mu = 1 / (1 - kappa)^2`` (``S(g)`` has unit determinant):
    ``x_i = A x_o`` with ``A = (1 - kappa) R(-theta) S(g)``.

    Parameters
    ----------
    shears : array_like (S, 2)
        Reduced shears (g1, g2), |g| < 1.
    rotations : array_like (R,)
        Rotation angles in degrees, counter-clockwise.  Multiples of 90 are
        made exact (no rounding error in cos/sin).
    kappa : float
        Convergence; 0 for a pure, area-preserving shear.

    Returns
    -------
    ndarray (S, R, 2, 2)
        ``A[s, r]`` acting on column vectors (x, y).
    """
    from .errors import InputError

    g = np.atleast_2d(np.asarray(shears, float))
    if g.ndim != 2 or g.shape[-1] != 2:
        raise InputError(f"shears must be a sequence of (g1, g2) pairs, got shape {np.shape(shears)}")
    gsq = np.sum(g**2, axis=-1)
    if np.any(gsq >= 1.0) or not np.all(np.isfinite(g)):
        raise InputError("every shear must be finite with |g| < 1")
    theta = np.deg2rad(np.atleast_1d(np.asarray(rotations, float)))
    if theta.ndim != 1 or not np.all(np.isfinite(theta)):
        raise InputError("rotations must be a 1-D sequence of finite angles in degrees")
    cos, sin = np.cos(theta), np.sin(theta)
    quarter = np.isclose(np.remainder(np.rad2deg(theta), 90.0), 0.0, atol=1e-12)
    cos = np.where(quarter, np.round(cos), cos)
    sin = np.where(quarter, np.round(sin), sin)
    norm = 1.0 / np.sqrt(1.0 - gsq)
    shear = np.empty(g.shape[:1] + (2, 2))
    shear[:, 0, 0] = (1.0 - g[:, 0]) * norm
    shear[:, 0, 1] = -g[:, 1] * norm
    shear[:, 1, 0] = -g[:, 1] * norm
    shear[:, 1, 1] = (1.0 + g[:, 0]) * norm
    # R(-theta): rotating the galaxy counter-clockwise maps an observed point back clockwise
    rot = np.empty(theta.shape + (2, 2))
    rot[:, 0, 0] = cos
    rot[:, 0, 1] = sin
    rot[:, 1, 0] = -sin
    rot[:, 1, 1] = cos
    return (1.0 - kappa) * np.einsum("rij,sjk->srik", rot, shear)


def pseudo_deconvolution_filter(psf_ft, threshold: float = PD_THRESHOLD, exponent: float = PD_EXPONENT):
    """The filter Y(k) = 1 / (1 + |threshold / G_C(k)|^exponent) (paper eq. E:f); 0 where G_C = 0."""
    return deconvolution_factor(psf_ft, threshold, exponent)[1]


@dataclass
class Reconvolution:
    """Result of :func:`reconvolve` for one galaxy.

    Attributes
    ----------
    images : ndarray (..., size, size)
        Noiseless target images in input flux units (counts per target pixel
        if the input is in counts); leading dims are those of the Jacobians.
    band_limit_excess : ndarray (...)
        Bound on the largest output pixel error caused by the band limit, as a
        fraction of the image's total flux: ``(1 / N^2) sum_k |G_T(k)| (1 - Y(q))``
        over the output frequencies k of the ``N x N`` internal grid (aliases
        included) where the division by the sheared filter Y(q), q = A^(-T) k, is
        not undone (Y < :data:`Y_FLOOR`).  0 if there are none; NaN without
        pseudo-deconvolution.
    band_limited : ndarray (...) of bool
        ``band_limit_excess <= band_limit_tol`` and ``noise_gain <= noise_gain_tol``:
        the variant satisfies the band-limit condition of paper section 5.2 for
        this kernel.
    worst_wavenumber : ndarray (..., 2)
        (kx, ky) in rad/arcsec of the largest term of ``band_limit_excess`` (NaN if none).
    input_flux : float
        Sum of the input stamp's pixels.
    total_flux : ndarray (...)
        Flux of each simulated image on the whole internal grid (= input_flux / |det A|
        to round-off); the stamp holds this minus what falls outside it.
    grid_size : int
        Side of the internal periodic grid (see :func:`internal_grid_size`).
    noise_gain : ndarray (...)
        Largest factor by which the kernel multiplies the input's Fourier
        amplitude: ``max_k |G_T(k)| |F(q)|`` with F = 1/G_C (Y/G_C below the floor).
        At most 1 for a target broader than the HST PSF at every frequency; NaN
        without pseudo-deconvolution.
    truncation_bound : float
        Bound on the largest output pixel error, as a fraction of the total flux,
        from the frequencies not evaluated at all (|G_T| < :data:`GT_NEGLIGIBLE`):
        ``(1 / N^2) sum |G_T|`` over them (they carry at most the flux each).
    wrap_coefficients : ndarray (..., 6)
        Weights of :func:`wrap_correction_terms` in what was subtracted from the periodic output
        (:func:`wrap_coefficients`; zeros with ``wrap_margin=None``): ``images +
        wrap_coefficients @ terms`` is the periodic grid's central stamp.
    """

    images: np.ndarray
    band_limit_excess: np.ndarray
    band_limited: np.ndarray
    worst_wavenumber: np.ndarray
    input_flux: float
    total_flux: np.ndarray
    grid_size: int
    noise_gain: np.ndarray | None = None
    truncation_bound: float = 0.0
    wrap_coefficients: np.ndarray | None = None


def _sheared_frequencies(jac: np.ndarray, size: int, target: TargetPSF, pixel_scale: float):
    """Input-grid frequencies q = A^(-T) k (radians per input pixel) of the output grid and its aliases.

    Returns
    -------
    qx, qy : ndarray (..., A, size, size//2+1)
        For every variant (leading dims of ``jac``) and alias of the target PSF.
    gt : ndarray (A, size, size//2+1)
        The target PSF's transform at the same output frequencies.
    k : ndarray (A, size, size//2+1, 2)
        The output frequencies (kx, ky) in rad/arcsec, aliases included.
    """
    kx, ky = output_frequencies(size, target.scale)
    gt, offsets = target.aliased_fourier_grid(size)
    kxa = kx[np.newaxis] + offsets[:, 0, None, None]  # (A, 1, nh)
    kya = ky[np.newaxis] + offsets[:, 1, None, None]  # (A, size, 1)
    inv_t = np.linalg.inv(jac).swapaxes(-1, -2)  # A^(-T)
    a = inv_t[..., 0, 0, None, None, None]
    b = inv_t[..., 0, 1, None, None, None]
    c = inv_t[..., 1, 0, None, None, None]
    d = inv_t[..., 1, 1, None, None, None]
    qx = (a * kxa + b * kya) * pixel_scale
    qy = (c * kxa + d * kya) * pixel_scale
    k = np.stack(np.broadcast_arrays(kxa, kya), axis=-1)
    return qx, qy, gt, k


_QUARTER_TURNS = np.array([[[1, 0], [0, 1]], [[0, -1], [1, 0]], [[-1, 0], [0, -1]], [[0, 1], [-1, 0]]], float)


def quarter_turn_classes(jac: np.ndarray):
    """Group Jacobians that differ only by a counter-clockwise quarter turn of the galaxy.

    Variant v with ``A_v = R(-90 t) A_u`` is variant u applied to the galaxy
    (and its PSF) turned by ``90 t`` degrees, which is an exact permutation of
    the stamp's pixels: :func:`rotation_classes` without turns of the frame.

    Returns
    -------
    reps, rep_of, turns : ndarray
        As for :func:`rotation_classes`.
    """
    return rotation_classes(jac, frame_turns=False)[:3]


def rotation_classes(jac: np.ndarray, *, frame_turns: bool = True):
    """Group Jacobians that differ by quarter turns of the galaxy *and* of the sky frame.

    If ``QT[t] A_v QT[s]^T = A_u`` (``QT[t]`` the counter-clockwise turn by
    ``90 t`` degrees; equal to :data:`JACOBIAN_MATCH_DECIMALS` decimals), then
    ``q_v(k) = QT[t]^T q_u(QT[s] k)``:
    variant v is variant u of the galaxy (and PSF) turned by ``90 t`` degrees,
    read at the output frequencies turned by ``90 s`` degrees -- a permutation
    of the same square frequency grid.  A shear and its opposite are related
    this way (``R(90) S(g) R(-90) = S(-g)``), so the 14 default shears x
    rotations 0/90 need 7 sets of frequencies instead of 14.  Pure turns of
    the galaxy (``s = 0``, as in :func:`quarter_turn_classes`) are preferred.

    Parameters
    ----------
    jac : ndarray (V, 2, 2)
    frame_turns : bool
        False: group by turns of the galaxy only (``s = 0``).

    Returns
    -------
    reps : ndarray (U,) of int
        Indices of the representative Jacobians.
    rep_of : ndarray (V,) of int
        For each variant, the position in ``reps`` of its representative.
    turns : ndarray (V,) of int
        Quarter turns ``t`` (0..3) of the input stamps.
    frame_turns : ndarray (V,) of int
        Quarter turns ``s`` (0..3) of the output frequencies.
    """
    jac = np.asarray(jac, float)
    # candidates[v, s, t] = QT[t] A_v QT[s]^T; s = 0 first, so that pure turns of the galaxy win.
    # Matrices equal to 1e-12 (in keys rounded to 12 decimals, without negative zeros) are the same:
    # e.g. shears (g1, g2) and (-g1, -g2) written as separately rounded decimals
    candidates = np.round(np.einsum("tij,vjk,slk->vstil", _QUARTER_TURNS, jac, _QUARTER_TURNS),
                          JACOBIAN_MATCH_DECIMALS) + 0.0
    reps, keys = [], {}
    rep_of, turns, frame_of = (np.zeros(len(jac), int) for _ in range(3))
    for v in range(len(jac)):
        for s in range(4 if frame_turns else 1):
            for t in range(4):
                u = keys.get(candidates[v, s, t].tobytes())
                if u is not None:
                    rep_of[v], turns[v], frame_of[v] = u, t, s
                    break
            else:
                continue
            break
        else:
            keys[candidates[v, 0, 0].tobytes()] = len(reps)
            rep_of[v] = len(reps)
            reps.append(v)
    return np.array(reps, int), rep_of, turns, frame_of


def _frame_turn_lookup(k_int: np.ndarray, frame_turns):
    """For each frame turn s: where ``QT[s] k`` is among the evaluated frequencies ``k_int``.

    A real stamp's DTFT obeys ``F(-q) = conj F(q)``, so ``QT[s] k`` may also be
    found as ``-k'``.  Returns ``{s: (index (P,), conjugate (P,) bool)}``, or
    None if some turned frequency is not evaluated at all (a target PSF whose
    ``|G_T|`` lacks the 90-degree symmetry).
    """
    k_int = np.asarray(k_int, np.int64)
    span = 2 * int(np.abs(k_int).max(initial=0)) + 3

    def encode(kk):
        return kk[:, 0] * span + kk[:, 1]
    keys = encode(k_int)
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]

    def find(query):
        pos = np.minimum(np.searchsorted(sorted_keys, query), len(sorted_keys) - 1)
        return order[pos], sorted_keys[pos] == query

    out = {}
    for s in sorted(set(int(x) for x in frame_turns)):
        turned = k_int @ _QUARTER_TURNS[s].astype(np.int64).T
        index, found = find(encode(turned))
        neg_index, neg_found = find(encode(-turned))
        if not np.all(found | neg_found):
            return None
        out[s] = (np.where(found, index, neg_index), ~found)
    return out


def quarter_turned(stamp: np.ndarray, turns: int) -> np.ndarray:
    """The stamp turned counter-clockwise (x right, y up) by ``90 * turns`` degrees about its centre pixel.

    Even sides are first padded with one zero row/column at the far end, so
    that the centre pixel (index n//2) is the symmetry centre of the array;
    zero padding leaves the stamp's DTFT unchanged.
    """
    turns %= 4
    if turns == 0:
        return stamp
    ny, nx = stamp.shape
    # odd sides, then a square with the centre kept (rectangular stamps turn into their transpose shape)
    n = max(ny + 1 - ny % 2, nx + 1 - nx % 2)
    sq = np.zeros((n, n), stamp.dtype)
    y0, x0 = n // 2 - ny // 2, n // 2 - nx // 2
    sq[y0:y0 + ny, x0:x0 + nx] = stamp
    return np.rot90(sq, k=-turns)


def _output_frequencies_with_aliases(target: TargetPSF, size: int):
    """All output frequencies, aliases included, as flat lists.

    Returns ``k`` (A * size * (size//2+1), 2) in rad/arcsec and the target
    PSF's transform ``gt`` at them; flat index ``i`` is alias ``i // n`` and
    rfft-grid position ``i % n`` with ``n = size * (size//2+1)``.
    """
    _, _, gt, k = _sheared_frequencies(np.eye(2), size, target, 1.0)
    return k.reshape(-1, 2), np.asarray(gt).reshape(-1)


def internal_grid_size(input_shape, jac: np.ndarray, *, pixel_scale: float, target: TargetPSF,
                       size: int, wrap_margin: float = WRAP_MARGIN_FWHM) -> int:
    """Side of the periodic grid the kernel works on before cutting out the ``size`` x ``size`` stamp.

    The output of a discrete Fourier method is periodic.  If its period were
    smaller than the sheared input stamp plus the target PSF's reach, light
    (and the stamp's own truncation edge) from one side would wrap onto the
    other -- an error of ~1e-5 in the ellipticity for realistic HST stamps.
    The grid therefore covers the sheared input's bounding box plus
    ``wrap_margin`` target FWHMs on each side (default :data:`WRAP_MARGIN_FWHM`),
    and is at least ``size``; ``wrap_margin=None`` uses ``size`` itself (a
    periodic stamp, as SHERA's and GalSim's FFTs produce).  The result is odd,
    so that the centre pixel is the grid's symmetry centre.
    """
    if wrap_margin is None:
        return int(size)
    jac = np.ascontiguousarray(jac, float)
    return _cached_grid_size(tuple(int(n) for n in input_shape), jac.tobytes(), float(pixel_scale),
                             float(target.fwhm), float(target.scale), int(size), float(wrap_margin))


@functools.lru_cache(maxsize=256)
def _cached_grid_size(input_shape, jac_bytes, pixel_scale, fwhm, scale, size, wrap_margin) -> int:
    """:func:`internal_grid_size` from hashable arguments (the Jacobians as bytes)."""
    ny, nx = input_shape
    corners = np.array([[sx * (nx // 2 + 0.5), sy * (ny // 2 + 0.5)] for sx in (-1, 1) for sy in (-1, 1)]) * pixel_scale
    inv = np.linalg.inv(np.frombuffer(jac_bytes, float).reshape(-1, 2, 2))  # observed = A^-1 intrinsic
    half = np.abs(np.einsum("vij,cj->vci", inv, corners)).max()
    half += wrap_margin * fwhm
    n = max(int(size), int(np.ceil(2.0 * half / scale)) + 1)
    return n + 1 - n % 2


#: wrap corrections kept per target PSF (keyed by grid and stamp size; one small stamp each)
WRAP_CACHE_PER_TARGET = 256
_WRAP_BY_TARGET: "weakref.WeakKeyDictionary[TargetPSF, dict]" = weakref.WeakKeyDictionary()
#: reference PSFs kept per target (keyed by their period; the central part only)
REFERENCE_CACHE_PER_TARGET = 8
_REFERENCE_BY_TARGET: "weakref.WeakKeyDictionary[TargetPSF, dict]" = weakref.WeakKeyDictionary()


def _reference_periods() -> list:
    """Odd 7-smooth periods (fast FFTs), each >= 1.25 times the previous one: the few reference grids
    that all internal grids share (a workflow meets many grid sizes, each maps to one of these)."""
    smooth = sorted(n for n in (3**a * 5**b * 7**c for a in range(11) for b in range(8) for c in range(6))
                    if n < 10**5)
    ladder = [75]
    for n in smooth:
        if n >= 1.25 * ladder[-1]:
            ladder.append(n)
    return ladder


_LADDER = _reference_periods()


def _reference_period(grid: int) -> int:
    """The reference period for ``grid``: the first of :func:`_reference_periods` >= WRAP_REFERENCE_FACTOR * grid."""
    need = WRAP_REFERENCE_FACTOR * int(grid)
    for n in _LADDER:
        if n >= need:
            return n
    return need + 1 - need % 2


def _sampled_psf(target: TargetPSF, n: int, size: int, *, keep_cached: bool = True) -> np.ndarray:
    """The target PSF sampled on an ``n``-periodic grid (aliases folded), its central ``size`` x ``size``
    pixels (``size`` may exceed ``n``: the period is repeated).  All frequencies are kept (not only
    |G_T| >= :data:`GT_NEGLIGIBLE`, as the kernel does): the difference of two such grids is then the
    wrap-around alone, not a difference of truncations."""
    cache = getattr(target, "_cache", None)
    cached = isinstance(cache, dict) and n in cache
    gt, _ = target.aliased_fourier_grid(n)
    if not keep_cached and not cached and isinstance(cache, dict):
        cache.pop(n, None)  # a one-off large grid: keep the target's cache for the kernel's own grids
    image = np.fft.fftshift(np.fft.irfft2(gt.sum(axis=0), s=(n, n)))
    if size > n:
        image = np.pad(image, (size - n + 1) // 2 + 1, mode="wrap")
    start = image.shape[0] // 2 - size // 2
    return image[start:start + size, start:start + size]


def wrap_correction(target: TargetPSF, grid: int, size: int) -> np.ndarray:
    """The far-field wrap-around of the kernel's ``grid``-periodic output, per unit flux of a point source.

    The periodic output holds, besides the image, the wings of every periodic copy of it.  At the
    grid's period (the sheared input plus :data:`WRAP_MARGIN_FWHM` target FWHMs on each side) those
    copies are far from the stamp, where the image is its total flux times the target PSF to first
    order.  This first-order term is the target PSF sampled on the ``grid``-periodic grid minus the
    same PSF on a period at least :data:`WRAP_REFERENCE_FACTOR` times larger (where its own wrap is
    negligible), at the stamp's pixels; it is term 0 of :func:`wrap_correction_terms`, whose
    derivatives carry the galaxy's centroid and size.  0 for a target stamp smaller than the grid.

    Parameters
    ----------
    target : TargetPSF
    grid : int
        Side of the kernel's internal periodic grid (:func:`internal_grid_size`).
    size : int
        Side of the output stamp, <= grid.

    Returns
    -------
    ndarray (size, size)
        Per unit of total flux; read-only.
    """
    return wrap_correction_terms(target, grid, size)[0]


def wrap_correction_terms(target: TargetPSF, grid: int, size: int) -> np.ndarray:
    """The far-field wrap-around ``W`` of :func:`wrap_correction` and its derivatives, per unit flux.

    A galaxy of light ``g(y)`` (positions from the stamp centre, target pixels) puts
    ``integral g(y) W(x - y) dy`` into output pixel ``x`` through the wrap-around.  ``W`` is smooth
    over the stamp (its peaks are the copies' centres, a grid period away), so to second order in
    the galaxy's size over that distance this is

        F W - m_x dW/dx - m_y dW/dy + (M_xx d2W/dx2 + 2 M_xy d2W/dxdy + M_yy d2W/dy2) / 2

    with F, m and M the galaxy's flux and raw first and second moments (what :func:`reconvolve`
    subtracts: :func:`wrap_coefficients` times these terms).  On bundled galaxies the second-order
    terms take the wrap error at a 4-FWHM margin from 0.4-9e-6 of the peak to 0.02-1.7e-6, at the
    default 3 FWHM from 0.6-68e-6 to 0.2-6.7e-6 (Kolmogorov 0.6-0.8", Moffat 0.7", vs 14 FWHM).
    The derivatives are central differences on the pixel grid (W varies over a grid period, so their
    error is ~1/(12 d^2) of the term at distance d pixels).

    Returns
    -------
    ndarray (6, size, size)
        ``W, dW/dx, dW/dy, d2W/dx2, d2W/dxdy, d2W/dy2`` (x along columns, y along rows, per pixel);
        read-only.
    """
    if not 0 < int(size) <= int(grid):
        from .errors import InputError

        raise InputError(f"wrap_correction_terms: the stamp side must be in 1..grid ({grid}), got {size}")
    return _wrap_terms(canonical_target(target), int(grid), int(size))


def _wrap_terms(target: TargetPSF, grid: int, size: int) -> np.ndarray:
    """:func:`wrap_correction_terms` for a target that is already the canonical one of its content."""
    cache = _WRAP_BY_TARGET.setdefault(target, {})
    found = cache.get((grid, size))
    if found is not None:
        return found
    period = _reference_period(grid)
    references = _REFERENCE_BY_TARGET.setdefault(target, {})
    reference = references.get(period)
    if reference is None:
        # the central part that any grid mapped to this period can ask for (grid <= period / factor),
        # with one more pixel on each side for the derivatives
        side = period // WRAP_REFERENCE_FACTOR + 2
        side += 1 - side % 2
        reference = _sampled_psf(target, period, side, keep_cached=False)
        if len(references) >= REFERENCE_CACHE_PER_TARGET:
            references.pop(next(iter(references)))
        references[period] = reference
    wide = size + 2
    start = reference.shape[0] // 2 - wide // 2
    w = _sampled_psf(target, grid, wide) - reference[start:start + wide, start:start + wide]
    inner = w[1:-1, 1:-1]
    terms = np.stack([
        inner,
        (w[1:-1, 2:] - w[1:-1, :-2]) / 2.0,
        (w[2:, 1:-1] - w[:-2, 1:-1]) / 2.0,
        w[1:-1, 2:] - 2.0 * inner + w[1:-1, :-2],
        (w[2:, 2:] - w[2:, :-2] - w[:-2, 2:] + w[:-2, :-2]) / 4.0,
        w[2:, 1:-1] - 2.0 * inner + w[:-2, 1:-1],
    ])
    terms.flags.writeable = False
    if len(cache) >= WRAP_CACHE_PER_TARGET:
        cache.pop(next(iter(cache)))
    cache[(grid, size)] = terms
    return terms


@functools.lru_cache(maxsize=64)
def _moment_polynomials(n: int) -> np.ndarray:
    """``(1, t, t^2)`` at the pixel offsets ``t`` of a side of ``n`` pixels from its centre pixel: (n, 3)."""
    t = np.arange(n, dtype=float) - n // 2
    out = np.stack([np.ones(n), t, t * t], axis=1)
    out.flags.writeable = False
    return out


def _raw_moments(stamp: np.ndarray):
    """Sum, first and second raw moments of a stamp about its centre pixel (pixels; x = column).

    Returns ``m0`` (float), ``m1`` (2,) = (sum x I, sum y I) and ``m2`` (2, 2)."""
    m = _moment_polynomials(stamp.shape[0]).T @ stamp @ _moment_polynomials(stamp.shape[1])  # sum y^a x^b I
    return float(m[0, 0]), np.array([m[0, 1], m[1, 0]]), np.array([[m[0, 2], m[1, 1]], [m[1, 1], m[2, 0]]])


@functools.lru_cache(maxsize=64)
def _moment_map(jac_bytes: bytes, scale_ratio: float) -> np.ndarray:
    """The linear map from a galaxy's intrinsic raw moments ``(m_x, m_y, M_xx, M_xy, M_yy)`` (input pixels)
    to the weights 1-5 of :func:`wrap_coefficients` of each variant: (V * 5, 5)."""
    jac = np.frombuffer(jac_bytes, float).reshape(-1, 2, 2)
    inv = np.linalg.inv(jac) * scale_ratio       # intrinsic input pixels -> observed output pixels
    per_det = 1.0 / np.abs(np.linalg.det(jac))   # surface brightness is conserved
    out = np.zeros((len(jac), 5, 5))
    out[:, 0:2, 0:2] = -inv                      # -m = -A^-1 m_intrinsic
    a, b, c, d = inv[:, 0, 0], inv[:, 0, 1], inv[:, 1, 0], inv[:, 1, 1]
    # M = A^-1 M_intrinsic A^-T, written out for (M_xx / 2, M_xy, M_yy / 2)
    out[:, 2, 2:] = np.stack([a * a, 2 * a * b, b * b], axis=1) / 2
    out[:, 3, 2:] = np.stack([a * c, a * d + b * c, b * d], axis=1)
    out[:, 4, 2:] = np.stack([c * c, 2 * c * d, d * d], axis=1) / 2
    out *= per_det[:, None, None]
    out = out.reshape(-1, 5)
    out.flags.writeable = False
    return out


def wrap_coefficients(image: np.ndarray, psf: np.ndarray | None, jac: np.ndarray, *, scale_ratio: float,
                      total_flux: np.ndarray) -> np.ndarray:
    """The weights of :func:`wrap_correction_terms` for each variant of a galaxy.

    The galaxy is the input stamp deconvolved of its PSF (``psf=None``: not deconvolved), sheared:
    its raw moments follow from the stamps' own (the moments of a convolution add up binomially, so
    those of ``I / G`` are exact from the sums over the two stamps, whatever their noise), mapped
    through ``A^-1`` onto the output grid.

    Parameters
    ----------
    image : ndarray (ny, nx)
    psf : ndarray (my, mx) or None
    jac : ndarray (V, 2, 2)
        Observed -> intrinsic Jacobians.
    scale_ratio : float
        Input pixel scale over output pixel scale.
    total_flux : ndarray (V,)
        Each variant's flux on the internal grid (the zero-frequency bin), the weight of ``W``.

    Returns
    -------
    ndarray (V, 6)
        ``F, -m_x, -m_y, M_xx / 2, M_xy, M_yy / 2`` (output pixels).
    """
    i0, i1, i2 = _raw_moments(image)
    if psf is None:
        r0, r1, r2 = i0, i1, i2
    else:
        g0, g1, g2 = _raw_moments(psf)
        r0 = i0 / g0
        r1 = (i1 - r0 * g1) / g0
        r2 = (i2 - r0 * g2 - np.outer(r1, g1) - np.outer(g1, r1)) / g0
    jac = np.ascontiguousarray(jac, float)
    moments = np.array([r1[0], r1[1], r2[0, 0], r2[0, 1], r2[1, 1]])
    out = np.empty((len(jac), 6))
    out[:, 0] = total_flux
    out[:, 1:] = (_moment_map(jac.tobytes(), float(scale_ratio)) @ moments).reshape(-1, 5)
    return out


def transfer_function(psf: np.ndarray, target: TargetPSF, jac: np.ndarray, *, pixel_scale: float,
                      size: int, pseudo_deconvolve: bool = True, threshold: float = PD_THRESHOLD,
                      exponent: float = PD_EXPONENT):
    """The linear map from an input stamp's DTFT to the output's real FFT.

    For any input stamp ``I`` on the high-resolution grid, the periodic output on a grid of side
    ``size`` has ``numpy.fft.rfft2(numpy.fft.ifftshift(output, axes=(-2, -1)))`` equal to
    ``(T * dtft(I, qx, qy)).sum(axis=-3)`` (before flux renormalisation); T is 0 where
    |G_T| < :data:`GT_NEGLIGIBLE`, as the kernel does not evaluate those frequencies.
    :func:`reconvolve` returns that periodic image minus ``total_flux * wrap_correction(...)``
    (a rank-one term, ~1e-4 of the peak: the far-field wrap of the flux at k = 0), which this
    map leaves out.  Used to propagate the input's noise through the kernel.

    Parameters
    ----------
    psf : ndarray (my, mx)
        High-resolution PSF, normalised to unit sum.
    target : TargetPSF
        Target PSF (its ``scale`` is the output pixel scale).
    jac : ndarray (..., 2, 2)
        Observed -> intrinsic Jacobians (see :func:`jacobians`).
    pixel_scale : float
        Input pixel scale in arcsec/pixel.
    size : int
        Output stamp side in target pixels.
    pseudo_deconvolve : bool
        False: shear and convolve the input as if it were the intrinsic galaxy
        (the HST PSF is sheared along; STEP2-like, paper section 8.3).

    Returns
    -------
    T : ndarray (..., A, size, size//2+1), complex
        One slice per alias of the target PSF (A = 1 for a stamp; see
        :meth:`shera_dask.psf.TargetPSF.aliased_fourier_grid`); the output's
        real FFT is the sum over the alias axis of ``T * dtft(I, qx, qy)``.
    qx, qy : ndarray (..., A, size, size//2+1)
        Input frequencies in radians per input pixel.
    Y : ndarray (..., A, size, size//2+1) or None
        The sheared pseudo-deconvolution filter (None without pseudo-deconvolution).
    """
    jac = np.asarray(jac, float)
    qx, qy, gt, _ = _sheared_frequencies(jac, size, target, pixel_scale)
    det = np.abs(np.linalg.det(jac))[..., None, None, None]
    gt = np.broadcast_to(np.where(np.abs(gt) >= GT_NEGLIGIBLE, gt, 0.0), qx.shape)  # as the kernel evaluates
    if not pseudo_deconvolve:
        return gt / det, qx, qy, None
    factor, y = deconvolution_factor(dtft(psf, qx, qy), threshold, exponent)
    return gt * factor / det, qx, qy, y


def deconvolution_factor(gc, threshold: float, exponent: float):
    """T(q) / Y(q) = 1 / G_C(q) with T = Y / G_C, undoing Y only where it is not vanishingly small.

    Where Y < :data:`Y_FLOOR` the pseudo-deconvolution kernel T is kept as it
    is; there G_T must already be negligible, which the band-limit check verifies.

    Parameters
    ----------
    gc : array_like, complex
        The HST PSF's transform G_C at the frequencies of interest (any shape).

    Returns
    -------
    factor : ndarray, complex, shape of ``gc``
        1 / G_C (times Y where Y < :data:`Y_FLOOR`; 0 where G_C = 0).
    y : ndarray, shape of ``gc``
        The filter Y (0 where G_C = 0).
    """
    gc = np.asarray(gc, np.complex128)
    half = 0.5 * exponent
    even_power = int(half) if half == int(half) and half >= 1 else 0
    factor, y = _deconvolution_factor_flat(gc.ravel(), float(threshold) ** 2, even_power, float(half), Y_FLOOR)
    return factor.reshape(gc.shape), y.reshape(gc.shape)


@njit(cache=True, nogil=True)
def _deconvolution_factor_flat(gc, threshold2, even_power, half_exponent, y_floor):
    """:func:`deconvolution_factor` on a flat array (``threshold2`` = threshold^2; the power
    |threshold / G_C|^exponent as ``(threshold2 / |G_C|^2) ** even_power`` when exponent / 2 is an integer)."""
    factor = np.empty(gc.shape[0], np.complex128)
    filt = np.empty(gc.shape[0])
    for j in range(gc.shape[0]):
        power = gc[j].real * gc[j].real + gc[j].imag * gc[j].imag
        if power > 0.0:
            ratio = threshold2 / power
            y = 1.0 / (1.0 + (ratio ** even_power if even_power > 0 else ratio ** half_exponent))
            scale = (1.0 if y > y_floor else y) / power  # 1 / |G_C|^2 (times Y below the floor)
        else:
            y = 0.0
            scale = 0.0
        factor[j] = gc[j].conjugate() * scale
        filt[j] = y
    return factor, filt


@dataclass(frozen=True)
class _FrequencyPlan:
    """What a kernel call needs besides the stamps: the evaluated frequencies and variant classes."""

    k: np.ndarray             # (P, 2) output frequencies (aliases included) where G_T has power, rad/arcsec
    n_freq: int               # rfft bins of the internal grid
    inv_t: np.ndarray         # (U, 2, 2) A^(-T) of the class representatives
    used_turns: list          # quarter turns (0 and/or 1) of the input stamps that are transformed
    slot: np.ndarray          # (V,) position in used_turns of each variant's turn
    rep_of: np.ndarray        # (V,) class of each variant
    points: np.ndarray        # (V, P) evaluated frequency each variant reads
    conjugate: np.ndarray     # (V, P) bool: read the complex conjugate
    gt_over_det: np.ndarray   # (V, P) G_T / |det A|
    abs_gt: np.ndarray        # (P,) |G_T|
    plane_weight: np.ndarray  # (P,) 1 / grid^2 times the number of full-plane frequencies a point stands for
    bins: np.ndarray          # (P,) rfft bin (flat) each frequency folds onto (aliases share bins)
    truncation_bound: float   # (1/grid^2) sum of |G_T| over the frequencies not evaluated
    folded: dict = field(default_factory=dict, compare=False, repr=False)  # pixel scale -> _FoldedPoints


#: frequency plans kept per target PSF (keyed by grid size and Jacobians; up to a few MB each)
PLAN_CACHE_PER_TARGET = 8
_PLANS_BY_TARGET: "weakref.WeakKeyDictionary[TargetPSF, dict]" = weakref.WeakKeyDictionary()


#: targets kept by :func:`canonical_target` (with their cached transforms, moments and plans)
CANONICAL_TARGETS = 8
_CANONICAL: dict = {}
_CANONICAL_IDS: dict = {}  # id -> the canonical targets themselves (which keeps their ids unique)
_CANONICAL_LOCK = threading.Lock()


def _content_key(target: TargetPSF):
    """A hashable key of everything a target PSF is made of, or None where it cannot be formed.

    The target's type and its public instance attributes: numbers and strings as they are, arrays
    by dtype, shape and a digest of their bytes.  Cached properties (stored on the instance once
    computed, e.g. a stamp's FWHM) and private caches are not content and are skipped.
    """
    import hashlib

    cls = type(target)
    items = []
    for name, value in sorted(vars(target).items()):
        # (a value stored under the name of a class descriptor is a computed cache, e.g. a cached_property)
        if name.startswith("_") or hasattr(type(getattr(cls, name, None)), "__get__"):
            continue
        if isinstance(value, np.ndarray):
            # (a digest of the content, not a security measure; sha1 is the fastest hashlib has here)
            digest = hashlib.sha1(np.ascontiguousarray(value).view(np.uint8)).digest()
            items.append((name, value.dtype.str, value.shape, digest))
        elif isinstance(value, (bool, int, float, str, np.number)) or value is None:
            items.append((name, value))
        else:
            return None
    return (cls.__module__, cls.__qualname__, tuple(items))


def canonical_target(target: TargetPSF) -> TargetPSF:
    """The first target seen with the same content as ``target`` (else ``target`` itself, remembered).

    A workflow or a loop over ``simulate`` typically builds a new, equal target object per call
    (e.g. :class:`~shera_dask.psf.StampPSF` from the same SDSS stamp); handing the kernel the
    canonical one reuses everything cached on it -- its transforms, its FWHM (moments) and the
    frequency plans of :func:`_frequency_plan` -- instead of recomputing them every call.  Equal
    content means equal results, so the substitution changes nothing but the speed.  The last
    :data:`CANONICAL_TARGETS` contents are kept.
    """
    if _CANONICAL_IDS.get(id(target)) is target:  # already canonical (targets are not changed after use)
        return target
    key = _content_key(target)
    if key is None:
        return target
    with _CANONICAL_LOCK:
        found = _CANONICAL.pop(key, None)
        if found is None:
            found = target
            if len(_CANONICAL) >= CANONICAL_TARGETS:
                _CANONICAL_IDS.pop(id(_CANONICAL.pop(next(iter(_CANONICAL)))), None)
        _CANONICAL[key] = found  # most recently used last
        _CANONICAL_IDS[id(found)] = found
    return found


def _frequency_plan(target: TargetPSF, grid: int, flat_jac: np.ndarray) -> _FrequencyPlan:
    """The frequencies and variant classes of a kernel call, cached per target PSF.

    Everything here depends only on the target, the internal grid size and the
    Jacobians, which a workflow repeats for every galaxy with the same grid.
    (Keyed by the target object, which :func:`reconvolve` makes the canonical one of
    its content (:func:`canonical_target`): a target must not be changed after use.)
    """
    cache = _PLANS_BY_TARGET.setdefault(target, {})
    key = (int(grid), flat_jac.tobytes())
    plan = cache.get(key)
    if plan is not None:
        return plan
    k_all, gt_all = _output_frequencies_with_aliases(target, grid)
    n_freq = grid * (grid // 2 + 1)
    keep = np.abs(gt_all) >= GT_NEGLIGIBLE
    needed, dropped = np.flatnonzero(keep), np.flatnonzero(~keep)
    k, gt = k_all[needed], gt_all[needed]
    det = np.abs(np.linalg.det(flat_jac))[:, None]
    # variants that differ by quarter turns of the galaxy and of the output frame share their
    # frequencies: they are read from the input stamps turned by an exact index permutation, at
    # turned (permuted) output frequencies; a turn by 180 degrees is a complex conjugation
    reps, rep_of, turns, frame_turns = rotation_classes(flat_jac)
    lookup = _frame_turn_lookup(np.rint(k * (grid * target.scale / (2.0 * np.pi))), frame_turns)
    if lookup is None:  # |G_T| without 90-degree symmetry: turn the galaxy only
        reps, rep_of, turns = quarter_turn_classes(flat_jac)
        frame_turns = np.zeros_like(turns)
        lookup = {0: (np.arange(len(k)), np.zeros(len(k), bool))}
    used_turns = sorted(set((turns % 2).tolist()))
    plan = _FrequencyPlan(
        k=k, n_freq=n_freq,
        inv_t=np.linalg.inv(flat_jac[reps]).swapaxes(-1, -2),
        used_turns=used_turns,
        slot=np.searchsorted(used_turns, turns % 2).astype(np.int64),
        rep_of=np.asarray(rep_of, np.int64),
        points=np.stack([lookup[s][0] for s in frame_turns]).astype(np.int64),
        conjugate=np.stack([lookup[s][1] for s in frame_turns]) ^ (turns >= 2)[:, None],
        gt_over_det=gt[None, :] / det,
        abs_gt=np.abs(gt),
        plane_weight=_plane_weights(needed % n_freq, grid),
        bins=(needed % n_freq).astype(np.int64),
        truncation_bound=float(np.sum(_plane_weights(dropped % n_freq, grid) * np.abs(gt_all[dropped]))),
    )
    for array in (plan.k, plan.inv_t, plan.slot, plan.rep_of, plan.points, plan.conjugate,
                  plan.gt_over_det, plan.abs_gt, plan.plane_weight, plan.bins):
        array.flags.writeable = False
    if len(cache) >= PLAN_CACHE_PER_TARGET:
        cache.pop(next(iter(cache)))
    cache[key] = plan
    return plan


def _plane_weights(bins: np.ndarray, grid: int) -> np.ndarray:
    """Per rfft bin (flat index): 1 / grid^2 times the number of full-plane frequencies it stands for.

    A bin of the half plane stands for itself and its mirror image -k, except on the zero (and, on
    even grids, the Nyquist) column, which holds both halves already.  Summing ``weight * |X(k)|``
    over the bins is then ``(1 / grid^2) sum_k |X(k)|`` over the whole plane: a bound on the largest
    pixel of the image whose spectrum is X.
    """
    column = np.asarray(bins) % (grid // 2 + 1)
    return np.where((column == 0) | (2 * column == grid), 1.0, 2.0) / float(grid) ** 2


@njit(cache=True, nogil=True)
def _assembled_spectrum(values, filt, factor, check_band_limit, slot, rep_of, points, conjugate, gt_over_det,
                        abs_gt, plane_weight, bins, n_freq, y_floor):
    """The output spectra from the (deconvolved) transforms, in one pass over (variant, frequency).

    For variant v and evaluated frequency p: read ``values`` (the image transforms, divided by G_C
    with :func:`deconvolution_factor`) of v's stamp turn and class at
    ``points[v, p]`` (conjugated where ``conjugate``), multiply by G_T / |det A| and add it to rfft
    bin ``bins[p]`` (aliases of an analytic target share bins).  With ``check_band_limit``, also
    returns per variant the band-limit bound ``sum plane_weight |G_T| (1 - Y)`` over the
    frequencies where the filter ``filt`` < ``y_floor`` (the division by Y is not undone there),
    the frequency index of its largest term, and the noise gain ``max |G_T| |factor|``.

    Returns
    -------
    spectrum : ndarray (V, n_freq), complex
    excess : ndarray (V,)
    worst : ndarray (V,) of int
        -1 where no frequency has Y < ``y_floor``.
    gain : ndarray (V,)
    """
    n_var, n_pts = points.shape
    spectrum = np.zeros((n_var, n_freq), np.complex128)
    excess = np.zeros(n_var)
    gain = np.zeros(n_var)
    worst = np.full(n_var, -1, np.int64)
    for v in range(n_var):
        s = slot[v]
        u = rep_of[v]
        largest = 0.0
        for p in range(n_pts):
            j = points[v, p]
            value = values[s, u, j]
            if conjugate[v, p]:
                value = value.conjugate()
            if check_band_limit:
                y = filt[s, u, j]
                if y < y_floor:
                    term = abs_gt[p] * (1.0 - y)
                    excess[v] += plane_weight[p] * term
                    if term > largest:
                        largest = term
                        worst[v] = p
                f = factor[s, u, j]
                amplification = abs_gt[p] * np.sqrt(f.real * f.real + f.imag * f.imag)
                if amplification > gain[v]:
                    gain[v] = amplification
            spectrum[v, bins[p]] += value * gt_over_det[v, p]
    return spectrum, excess, worst, gain


#: grids whose sides have no prime factor above this are inverted with an FFT; others (e.g. a prime
#: side, where pocketfft's generic pass is O(n^2) per line) by direct sums at the stamp's pixels only,
#: even where the stamp is the whole grid (28 stamps of 41 x 41: 0.55 ms by sums, 0.85 ms by FFT)
FFT_FRIENDLY_PRIME = 7


def _largest_prime_factor(n: int) -> int:
    n, p, largest = int(n), 2, 1
    while p * p <= n:
        while n % p == 0:
            n //= p
            largest = p
        p += 1
    return max(largest, n) if n > 1 else largest


@functools.lru_cache(maxsize=64)
def _inverse_dft_matrices(grid: int, size: int):
    """Matrices of the inverse real DFT of a ``grid``-periodic spectrum at the stamp's pixels only.

    Returns ``ey`` (size, grid) complex and ``cx``, ``sx`` (grid//2+1, size) real such that the
    stamp is ``(ey @ S).real @ cx - (ey @ S).imag @ sx`` for an rfft-layout spectrum ``S``:
    the central ``size`` x ``size`` pixels of ``fftshift(irfft2(S))``.
    """
    offsets = np.arange(size) - size // 2
    ky = np.fft.fftfreq(grid) * grid
    ey = np.exp(2j * np.pi * np.outer(offsets, ky) / grid) / grid
    kx = np.arange(grid // 2 + 1)
    # the half plane stands for both halves, except the zero and (even grids) Nyquist columns
    weight = np.where((kx == 0) | (2 * kx == grid), 1.0, 2.0) / grid
    phase = 2.0 * np.pi * np.outer(kx, offsets) / grid
    matrices = ey, np.cos(phase) * weight[:, None], np.sin(phase) * weight[:, None]
    for m in matrices:
        m.flags.writeable = False  # cached: shared by every call with this grid and size
    return matrices


def _stamps_from_spectra(spectrum: np.ndarray, grid: int, size: int) -> np.ndarray:
    """The central ``size`` x ``size`` pixels of the images with rfft spectra ``spectrum`` (..., grid, grid//2+1)."""
    if _largest_prime_factor(grid) <= FFT_FRIENDLY_PRIME:
        full = np.fft.fftshift(np.fft.irfft2(spectrum, s=(grid, grid)), axes=(-2, -1))
        start = grid // 2 - size // 2
        return full[..., start:start + size, start:start + size]
    ey, cx, sx = _inverse_dft_matrices(grid, size)
    rows = ey @ spectrum
    return rows.real @ cx - rows.imag @ sx


#: deconvolution factors kept for the last few PSFs (keyed by content and frequencies): a stack of
#: images sharing one PSF (metacal's images, their noise fields) transforms it once; a new PSF per call
#: (the workflow's galaxies) costs a digest of its pixels (~10 us)
PSF_FACTOR_CACHE_SIZE = 4
_PSF_FACTORS: dict = {}
_PSF_FACTORS_LOCK = threading.Lock()


def _psf_factors(psf: np.ndarray, used_turns, points: _FoldedPoints, threshold: float, exponent: float):
    """:func:`deconvolution_factor` of the PSF's DTFTs (with its quarter turns) at ``points``, cached."""
    import hashlib

    arr = np.ascontiguousarray(psf)
    key = (id(points), tuple(used_turns), arr.shape, arr.dtype.str, float(threshold), float(exponent),
           hashlib.sha1(arr.view(np.uint8)).digest())
    with _PSF_FACTORS_LOCK:
        found = _PSF_FACTORS.pop(key, None)
        if found is not None and found[0] is points:  # (the points object itself: ids can be reused)
            _PSF_FACTORS[key] = found  # most recently used last
            return found[1], found[2]
    factor, filt = deconvolution_factor(_dtft_at([quarter_turned(arr, t) for t in used_turns], points),
                                         threshold, exponent)
    factor.flags.writeable = False
    filt.flags.writeable = False
    with _PSF_FACTORS_LOCK:
        while len(_PSF_FACTORS) >= PSF_FACTOR_CACHE_SIZE:
            _PSF_FACTORS.pop(next(iter(_PSF_FACTORS)))
        _PSF_FACTORS[key] = (points, factor, filt)
    return factor, filt


def reconvolve(image: np.ndarray, psf: np.ndarray, target: TargetPSF, jac: np.ndarray, *,
               pixel_scale: float, size: int, pseudo_deconvolve: bool = True,
               threshold: float = PD_THRESHOLD, exponent: float = PD_EXPONENT,
               band_limit_tol: float = BAND_LIMIT_TOL, wrap_margin: float | None = WRAP_MARGIN_FWHM,
               noise_gain_tol: float = NOISE_GAIN_TOL) -> Reconvolution:
    """Simulate the target-resolution images of one galaxy for all variants at once.

    Parameters
    ----------
    image : ndarray (ny, nx)
        High-resolution galaxy stamp (any size, need not be square), centred
        on pixel (ny//2, nx//2); finite values (see :mod:`shera_dask.stamps`).
    psf : ndarray (my, mx)
        Its PSF on the same pixel scale, centred on (my//2, mx//2), unit sum.
    target : TargetPSF
        Target PSF, including the target pixel response; ``target.scale`` is
        the output pixel scale.
    jac : ndarray (..., 2, 2)
        Observed -> intrinsic Jacobians, e.g. ``jacobians(shears, rotations)``.
    pixel_scale : float
        Input pixel scale in arcsec/pixel.
    size : int
        Output stamp side in target pixels; the galaxy centre lands on pixel size//2.
    pseudo_deconvolve : bool
        Pseudo-deconvolve the HST PSF (SHERA); False shears the PSF along (STEP2-like).
    threshold, exponent : float
        Parameters of the pseudo-deconvolution filter Y (paper eq. E:f).
    band_limit_tol : float
        Tolerance on the band-limit bound ``band_limit_excess`` (largest pixel error / total flux).
    wrap_margin : float or None
        Target FWHMs of margin around the sheared input on the internal grid
        (see :func:`internal_grid_size`); None: no internal grid, the stamp is
        periodic (faster, with the wrap-around errors of SHERA and GalSim).
    noise_gain_tol : float
        Tolerance on the noise gain max |G_T / G_C| (``noise_gain``).

    Returns
    -------
    Reconvolution
        Images (..., size, size): the central part of the simulated sky,
        computed on a periodic grid holding the sheared input and the target
        PSF's reach (:func:`internal_grid_size`), minus the far-field wrap-around
        of that grid (``wrap_coefficients`` times :func:`wrap_correction_terms`; with
        ``wrap_margin=None`` the stamp is periodic and nothing is subtracted);
        their total flux on that grid is ``sum(image) / |det A|`` exactly,
        whatever the stamp truncation.  Plus band-limit diagnostics.
    """
    jac = np.asarray(jac, float)
    lead = jac.shape[:-2]
    target = canonical_target(target)
    grid = internal_grid_size(np.shape(image), jac, pixel_scale=pixel_scale, target=target, size=size,
                              wrap_margin=wrap_margin)
    flat_jac = jac.reshape(-1, 2, 2)
    plan = _frequency_plan(target, grid, flat_jac)
    k = plan.k
    points = plan.folded.get(float(pixel_scale))
    if points is None:
        qx = (plan.inv_t[:, 0, 0, None] * k[:, 0] + plan.inv_t[:, 0, 1, None] * k[:, 1]) * pixel_scale  # (U, P)
        qy = (plan.inv_t[:, 1, 0, None] * k[:, 0] + plan.inv_t[:, 1, 1, None] * k[:, 1]) * pixel_scale
        points = plan.folded.setdefault(float(pixel_scale), _FoldedPoints.of(qx, qy))
    images_turned = [quarter_turned(image, t) for t in plan.used_turns]
    # one NUFFT per stamp (with its turn): padding the image to the PSF's size (or the reverse) for a
    # single call costs more in the larger FFT than the second call does (5-15% of the kernel on
    # COSMOS stamps, whose 65 x 51 PSFs are larger than most galaxy stamps)
    transforms = _dtft_at(images_turned, points)  # (n_slots, U, P)
    if pseudo_deconvolve:
        # per (stamp turn, class, frequency): the variants that read a frequency conjugated share it,
        # since the factor depends on G_C only through conj(G_C) / |G_C|^2
        factor, filt = _psf_factors(psf, plan.used_turns, points, threshold, exponent)
        values = transforms * factor
    else:
        values, filt, factor = transforms, np.ones((1, 1, 1)), np.ones((1, 1, 1), complex)
    spectrum, excess, worst_index, gain = _assembled_spectrum(
        values, filt, factor, bool(pseudo_deconvolve), plan.slot, plan.rep_of, plan.points, plan.conjugate,
        plan.gt_over_det, plan.abs_gt, plan.plane_weight, plan.bins, plan.n_freq, Y_FLOOR)
    spectrum = spectrum.reshape(lead + (grid, grid // 2 + 1))
    images = _stamps_from_spectra(spectrum, grid, size)
    # the image's sum over the whole periodic grid is its zero-frequency bin
    total_flux = spectrum[..., 0, 0].real.copy()
    if wrap_margin is not None:
        coefficients = wrap_coefficients(image, psf if pseudo_deconvolve else None, flat_jac,
                                         scale_ratio=pixel_scale / target.scale, total_flux=total_flux.reshape(-1))
        terms = _wrap_terms(target, grid, int(size))
        images = images - (coefficients @ terms.reshape(6, -1)).reshape(images.shape)
        coefficients = coefficients.reshape(lead + (6,))
    else:
        coefficients = np.zeros(lead + (6,))

    if not pseudo_deconvolve:
        excess = np.full(lead, np.nan)
        gain = np.full(lead, np.nan)
        worst = np.full(lead + (2,), np.nan)
    else:
        excess = excess.reshape(lead)
        gain = gain.reshape(lead)
        worst = np.full(worst_index.shape + (2,), np.nan)
        found = worst_index >= 0
        worst[found] = k[worst_index[found]]
        worst = worst.reshape(lead + (2,))
    return Reconvolution(images=images, band_limit_excess=excess,
                         band_limited=~((excess > band_limit_tol) | (gain > noise_gain_tol)),
                         worst_wavenumber=worst, noise_gain=gain, truncation_bound=plan.truncation_bound,
                         input_flux=float(np.sum(image)), total_flux=total_flux, grid_size=grid,
                         wrap_coefficients=coefficients)
