"""Propagation of the input's correlated noise through the linear reconvolution kernel.

The expected output power (:func:`propagated_noise_power`, from the DTFT of the input
correlation function, :func:`correlation_power`, and on a finite stamp the alias cross
terms, :func:`cross_power`), the power of a finite cut-out (:func:`cropped_noise_power`),
the output correlation function and the per-variant summary stored by the workflow
(:func:`output_correlation`, :func:`noise_summary`, :func:`rfft_weights`), and a noise
field itself through the kernel's transfer function (:func:`noise_field_through_transfer`).

Normalisation used throughout
-----------------------------
For an output image ``o`` of ``M x M`` pixels, ``F = rfft2(ifftshift(o))``
(shape ``(M, M//2+1)``).  "Power" always means the expectation ``E|F(k)|^2``
in counts^2, *not* divided by ``M^2``.  White noise of variance ``s2`` per pixel
has power ``M^2 s2`` at every k.  So ``power / M^2`` is a spectral density in
variance units and whitening to ``s2`` is possible iff ``max_k power/M^2 <= s2``.

``T`` is computed at the output stamp size M (not the kernel's internal grid):
the stationary power ``M^2 P_out`` on the stamp's own frequencies is what
whitening tops up.  It describes the noise correctly where the (padded) noisy
input covers the preimage of the output stamp plus the kernel's reach; with
zero padding of a smaller stamp the output noise is not stationary and cannot
be whitened.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from .correlated import check_correlation

try:
    import finufft
except ImportError:  # pragma: no cover - finufft is a dependency of the kernel
    finufft = None

__all__ = [
    "TRANSFER_NEGLIGIBLE",
    "CROSS_TERM_NEGLIGIBLE",
    "correlation_power",
    "cross_power",
    "propagated_noise_power",
    "cropped_noise_power",
    "rfft_weights",
    "output_correlation",
    "noise_summary",
    "noise_field_through_transfer",
]


def correlation_power(correlation, qx, qy, n_input=None, *, chunk: int = 8192) -> np.ndarray:
    """DTFT of a correlation function at arbitrary frequencies.

    ``P(q) = sum_d xi(d) w(d) cos(qx dx + qy dy)`` with ``w = 1`` or, given
    ``n_input = (ny, nx)``, the triangle weights ``(1 - |dx|/nx)_+ (1 - |dy|/ny)_+``
    that make ``n_x n_y P(q)`` the *exact* expectation of ``|DTFT[N](q)|^2`` for
    stationary noise ``N`` with covariance ``xi`` on an ``ny x nx`` stamp
    (the number of pixel pairs at lag d is ``(nx - |dx|)(ny - |dy|)``).

    Parameters
    ----------
    correlation : ndarray (odd, odd)
    qx, qy : ndarray (...)
        Radians per pixel of the correlation function's grid.
    n_input : int or (int, int), optional

    Returns
    -------
    ndarray (...) float64
    """
    xi = check_correlation(correlation)
    qx, qy = np.broadcast_arrays(np.asarray(qx, dtype=np.float64), np.asarray(qy, dtype=np.float64))
    cy, cx = xi.shape[0] // 2, xi.shape[1] // 2
    dy = np.arange(-cy, cy + 1, dtype=np.float64)
    dx = np.arange(-cx, cx + 1, dtype=np.float64)
    if n_input is not None:
        nyi, nxi = (n_input, n_input) if np.ndim(n_input) == 0 else tuple(n_input)
        xi = xi * np.clip(1 - np.abs(dy) / nyi, 0, None)[:, None] * np.clip(1 - np.abs(dx) / nxi, 0, None)[None, :]
        keep_y, keep_x = np.abs(dy) < nyi, np.abs(dx) < nxi
        xi, dy, dx = xi[np.ix_(keep_y, keep_x)], dy[keep_y], dx[keep_x]
    fx, fy = qx.ravel(), qy.ravel()
    if fx.size == 0:
        return np.zeros(qx.shape)
    if finufft is not None and fx.size > 64:
        # type-2 NUFFT: xi's lags are the centred modes (odd sizes), the points fold into [-pi, pi)
        fold = lambda v: np.remainder(v + np.pi, 2 * np.pi) - np.pi  # noqa: E731
        out = finufft.nufft2d2(fold(fy), fold(fx), np.ascontiguousarray(xi, dtype=np.complex128),
                               eps=1e-13, isign=-1, nthreads=1).real
        return out.reshape(qx.shape)
    out = np.empty(fx.shape)
    for start in range(0, fx.size, chunk):
        sl = slice(start, start + chunk)
        ey = np.exp(-1j * fy[sl, None] * dy[None, :])
        ex = np.exp(-1j * fx[sl, None] * dx[None, :])
        out[sl] = np.einsum("jx,jx->j", ey @ xi, ex).real
    return out.reshape(qx.shape)


def _shifted_window_sum(q, delta, lags, n):
    """``exp(-i q d) sum_u exp(-i delta u)`` over centred positions u with u, u + d in an n-pixel axis.

    ``u = x' - n//2`` runs over ``[lo, lo + count)`` with ``lo = max(-c, -c - d)``
    and ``count = n - |d|``; a geometric sum, ``count`` where ``delta = 0`` mod
    2 pi.  Shapes: ``q, delta`` (P,), ``lags`` (L,) -> (P, L) complex.
    """
    c = n // 2
    lo = np.maximum(-c, -c - lags)[None, :].astype(np.float64)
    count = np.clip(n - np.abs(lags), 0, None)[None, :].astype(np.float64)
    q, delta = q[:, None], delta[:, None]
    phase0 = q * lags[None, :] + delta * lo            # angle of the first term (times -1)
    phase1 = phase0 + delta * count                    # angle one past the last term
    denom = 1.0 - np.exp(-1j * delta)
    small = np.abs(denom) < 1e-9
    num = (np.cos(phase0) - np.cos(phase1)) - 1j * (np.sin(phase0) - np.sin(phase1))
    geo = num / np.where(small, 1.0, denom)
    flat = count * (np.cos(phase0) - 1j * np.sin(phase0))
    return np.where(small, flat, geo)


def cross_power(correlation, qx_a, qy_a, qx_b, qy_b, n_input, *, chunk: int = 4096) -> np.ndarray:
    """``E[DTFT[N](q_a) conj(DTFT[N](q_b))]`` for stationary noise on a finite stamp, exactly.

    With ``d = x - x'`` and ``u = x' - c``:
    ``sum_d xi(d) exp(-i q_a.d) prod_axes sum_u exp(-i (q_a - q_b) u)``, the inner
    sums running over the positions where both pixels are inside the
    ``ny x nx`` stamp (:func:`_shifted_window_sum`).  For ``q_a = q_b`` this is
    ``ny nx`` times :func:`correlation_power` with triangle weights.

    Parameters
    ----------
    correlation : ndarray (odd, odd)
    qx_a, qy_a, qx_b, qy_b : ndarray (P,)
        Radians per input pixel.
    n_input : int or (int, int)

    Returns
    -------
    ndarray (P,) complex, counts^2
    """
    xi = check_correlation(correlation)
    nyi, nxi = (int(n_input), int(n_input)) if np.ndim(n_input) == 0 else (int(n_input[0]), int(n_input[1]))
    cy, cx = xi.shape[0] // 2, xi.shape[1] // 2
    dy, dx = np.arange(-cy, cy + 1, dtype=np.float64), np.arange(-cx, cx + 1, dtype=np.float64)
    keep_y, keep_x = np.abs(dy) < nyi, np.abs(dx) < nxi
    xi, dy, dx = xi[np.ix_(keep_y, keep_x)], dy[keep_y], dx[keep_x]
    qxa, qya, qxb, qyb = (np.asarray(v, dtype=np.float64).ravel() for v in (qx_a, qy_a, qx_b, qy_b))
    out = np.empty(qxa.shape, complex)
    for start in range(0, qxa.size, chunk):
        sl = slice(start, start + chunk)
        ey = _shifted_window_sum(qya[sl], qya[sl] - qyb[sl], dy, nyi)
        ex = _shifted_window_sum(qxa[sl], qxa[sl] - qxb[sl], dx, nxi)
        out[sl] = np.einsum("jx,jx->j", ey @ xi, ex)
    return out


#: terms with |T_a|^2 below this fraction of max |T|^2 are left out of the propagated power
TRANSFER_NEGLIGIBLE = 1e-12
#: alias cross terms whose upper bound is below this fraction of the peak power are left out
CROSS_TERM_NEGLIGIBLE = 1e-9


def _area_factor(qx, qy) -> np.ndarray:
    """Input pixels per output pixel, ``1 / |det dq/dk|``, from the frequency grid of one alias.

    ``q = B k`` is linear in the output frequency ``k`` (radians per output
    pixel); ``B = A^(-T) / R_pix``, so the factor is ``R_pix^2 |det A|``.
    Shapes (..., M, M//2+1) -> (...).
    """
    M = qx.shape[-2]
    if qx.shape[-1] < 2 or M < 2:
        raise InputError("propagated_noise_power: the output grid must be at least 2 x 2")
    step = 2.0 * np.pi / M
    bxx = (qx[..., 0, 1] - qx[..., 0, 0]) / step
    byx = (qy[..., 0, 1] - qy[..., 0, 0]) / step
    bxy = (qx[..., 1, 0] - qx[..., 0, 0]) / step
    byy = (qy[..., 1, 0] - qy[..., 0, 0]) / step
    return 1.0 / np.abs(bxx * byy - bxy * byx)


def propagated_noise_power(correlation, T, qx, qy, n_input=None, *, flux_scale=1.0,
                           aliased: bool = True) -> np.ndarray:
    """Expected output noise power of the input's correlated noise, per variant.

    The kernel is linear (``shera_dask.kernel.transfer_function``): on the
    grid of ``T`` (M x M), ``F(k) = rfft2(ifftshift(out))(k) = sum_a T_a(k)
    D(q_a(k))`` with ``D`` the input's DTFT and ``a`` the aliases of the
    target PSF.

    ``n_input=None`` (the usual case): stationary input noise covering the
    output footprint (noise padding).  The output noise is then stationary
    with the spectral density (DTFT of its correlation function, output
    counts^2)

        ``P_out(k) = R_pix^2 |det A| sum_a |T_a(k)|^2 P_in(q_a(k))``,

    ``P_in`` the DTFT of ``xi`` (:func:`correlation_power`), ``R_pix^2 |det
    A|`` the input pixels per output pixel (from the q grid).  Alias cross
    terms vanish for infinite noise (``q_a != q_b`` mod 2 pi for non-integer
    pixel ratios).  Returned is ``M^2 P_out(k)``, the power a periodic M x M
    image of this noise has, which is what whitening must top up
    (:func:`whitening_noise`) and whose mean over k is the pixel variance.  A
    finite M x M cut-out of the noise (the kernel's output stamp) has the
    slightly smoother ``E|F|^2`` of :func:`cropped_noise_power`.

    ``n_input=(ny, nx)``: noise only on an ``ny x nx`` input stamp, and the
    output *is* the periodic M x M grid of ``T`` (no cut-out).  Returned is
    the exact ``E|F(k)|^2 = sum_{a,b} T_a T_b^* E[D(q_a) D(q_b)^*]``: the
    diagonal ``ny nx P_w(q)`` (triangle weights) and the finite-stamp alias
    cross terms (:func:`cross_power`); terms below ``TRANSFER_NEGLIGIBLE`` /
    ``CROSS_TERM_NEGLIGIBLE`` of the peak are skipped.

    Assumptions: ``xi`` is the covariance of the input noise on the input
    grid, stationary, with no power beyond its lags.  Only ``E|F(k)|^2`` at
    each k is computed, not the covariance between different k.

    Parameters
    ----------
    correlation : ndarray (odd, odd)
        Input correlation function (counts^2 of the input image).
    T : complex ndarray (..., A, M, M//2+1), or (..., M, M//2+1) with ``aliased=False``
        Transfer function; leading dims = variants, A = aliases.
    qx, qy : ndarray, same shape as ``T``
        Input-grid frequencies, radians per input pixel.
    n_input : None or int or (int, int)
        See above.
    flux_scale : float or ndarray (...)
        Factor applied to the output after the kernel (flux normalisation),
        if ``T`` does not include it.
    aliased : bool
        ``T`` has the alias axis at -3 (the kernel's current form).

    Returns
    -------
    ndarray (..., M, M//2+1) float64, output counts^2.
    """
    T = np.asarray(T)
    qx, qy = np.asarray(qx, dtype=np.float64), np.asarray(qy, dtype=np.float64)
    if T.shape != qx.shape or T.shape != qy.shape:
        raise InputError(f"propagated_noise_power: T {T.shape}, qx {qx.shape}, qy {qy.shape} differ in shape")
    if not aliased:
        T, qx, qy = T[..., None, :, :], qx[..., None, :, :], qy[..., None, :, :]
    if T.ndim < 3:
        raise InputError(f"propagated_noise_power: T must be (..., A, M, M//2+1), got {T.shape}")
    M = T.shape[-2]
    A = T.shape[-3]
    absT = np.abs(T)
    use = absT ** 2 > TRANSFER_NEGLIGIBLE * float(np.max(absT)) ** 2
    scale = np.asarray(flux_scale, dtype=np.float64)[..., None, None] ** 2
    if n_input is None:
        t2P = np.zeros(T.shape)
        t2P[use] = absT[use] ** 2 * correlation_power(correlation, qx[use], qy[use])
        area = _area_factor(qx[..., 0, :, :], qy[..., 0, :, :])[..., None, None]
        return scale * np.clip(M ** 2 * area * t2P.sum(axis=-3), 0.0, None)

    nyi, nxi = (n_input, n_input) if np.ndim(n_input) == 0 else tuple(n_input)
    t2P = np.zeros(T.shape)
    t2P[use] = absT[use] ** 2 * (nyi * nxi) * correlation_power(correlation, qx[use], qy[use], (nyi, nxi))
    power = t2P.sum(axis=-3)
    if A > 1:
        # cross terms between aliases, skipped where a bound on them is negligible:
        # |E[D_a D_b^*]| <= sum|xi| prod_axes min(n, 1/|sin(delta/2)|)
        floor = CROSS_TERM_NEGLIGIBLE * float(power.max())
        abs_xi = float(np.abs(check_correlation(correlation)).sum())

        def window_bound(delta, n):
            with np.errstate(divide="ignore"):
                return np.minimum(n, 1.0 / np.abs(np.sin(0.5 * delta)))

        for a in range(A):
            for b in range(a + 1, A):
                ta, tb = absT[..., a, :, :], absT[..., b, :, :]
                bound = 2.0 * ta * tb * abs_xi
                bound = bound * window_bound(qy[..., a, :, :] - qy[..., b, :, :], nyi)
                bound = bound * window_bound(qx[..., a, :, :] - qx[..., b, :, :], nxi)
                sel = bound > floor
                if not sel.any():
                    continue
                c = cross_power(correlation, qx[..., a, :, :][sel], qy[..., a, :, :][sel],
                                qx[..., b, :, :][sel], qy[..., b, :, :][sel], (nyi, nxi))
                power[sel] += 2.0 * np.real(T[..., a, :, :][sel] * np.conj(T[..., b, :, :][sel]) * c)
    return scale * np.clip(power, 0.0, None)


def cropped_noise_power(output_correlation_function, size: int) -> np.ndarray:
    """Expected ``|rfft2(ifftshift(cut))|^2`` of a ``size x size`` cut-out of stationary noise.

    ``E|F(k)|^2 = sum_d xi(d) (size - |dx|)(size - |dy|) exp(-i k.d)`` over
    ``|dx|, |dy| < size``: the cut-out is not periodic, so this is the
    periodic power ``size^2 P(k)`` smoothed by a Fejer kernel.  The kernel's
    output stamps are such cut-outs of a larger internal grid.

    Parameters
    ----------
    output_correlation_function : ndarray (L, L)
        Stationary correlation function, zero lag at index L//2 (e.g.
        :func:`output_correlation` of the power on a grid several times
        larger than ``size``, so that it does not wrap), ``L >= 2 size - 1``.
    size : int

    Returns
    -------
    ndarray (..., size, size//2+1)
    """
    xi = np.asarray(output_correlation_function, dtype=np.float64)
    L = xi.shape[-1]
    if xi.shape[-2] != L or L < 2 * size - 1:
        raise InputError(f"cropped_noise_power: need a square correlation function of side >= {2 * size - 1}, "
                         f"got {xi.shape[-2:]}")
    c = L // 2
    lags = np.arange(-(size - 1), size)
    w = (size - np.abs(lags)).astype(np.float64)
    sub = xi[..., c + lags[:, None], c + lags[None, :]] * w[:, None] * w[None, :]
    # fold the lags onto the size-periodic DFT grid (e^{-ikd} is size-periodic on it)
    fold = (np.mod(lags, size)[None, :] == np.arange(size)[:, None]).astype(np.float64)  # (size, 2 size - 1)
    folded = fold @ sub @ fold.T
    return np.fft.rfft2(folded, axes=(-2, -1)).real


def rfft_weights(size: int) -> np.ndarray:
    """Multiplicity of each rfft2 column in the full 2-D spectrum, shape (size//2+1,).

    Summing ``w * X`` over the rfft half-plane equals summing the Hermitian
    full spectrum (1 for column 0 and, for even sizes, the Nyquist column; 2
    otherwise).
    """
    w = np.full(size // 2 + 1, 2.0)
    w[0] = 1.0
    if size % 2 == 0:
        w[-1] = 1.0
    return w


def output_correlation(power, size: int | None = None) -> np.ndarray:
    """Pixel-averaged output correlation function from an output power spectrum.

    ``xi_out(d) = M^-2 sum_x E[o(x) o(x+d)]`` (circular) ``= irfft2(power) / M^2``.

    Parameters
    ----------
    power : ndarray (..., M, M//2+1)
        Expected ``|rfft2|^2`` (:func:`propagated_noise_power`).
    size : int, optional
        M (needed when it is odd: the rfft shape does not tell).

    Returns
    -------
    ndarray (..., M, M), centred (zero lag at index M//2), counts^2.
    """
    power = np.asarray(power, dtype=np.float64)
    M = power.shape[-2] if size is None else int(size)
    xi = np.fft.irfft2(power, s=(M, M), axes=(-2, -1)) / M ** 2
    return np.fft.fftshift(xi, axes=(-2, -1))


def noise_summary(power, size: int | None = None) -> dict:
    """Small per-variant summary of an output noise power spectrum, for the store.

    Returns
    -------
    dict of ndarray (...)
        ``noise_variance``: mean per-pixel variance of the propagated noise
        (counts^2; Parseval, ``sum_k power / M^4`` over the full spectrum);
        ``noise_power_max``: ``max_k power / M^2``, the smallest white
        variance it can be whitened to (counts^2);
        ``noise_power_min``: ``min_k power / M^2`` (counts^2).
    """
    power = np.asarray(power, dtype=np.float64)
    M = power.shape[-2] if size is None else int(size)
    w = rfft_weights(M)
    density = power / M ** 2
    return {
        "noise_variance": (density * w).sum(axis=(-2, -1)) / M ** 2,
        "noise_power_max": density.max(axis=(-2, -1)),
        "noise_power_min": density.min(axis=(-2, -1)),
    }


def noise_field_through_transfer(field, T, qx, qy, *, size: int | None = None, aliased: bool = True,
                                 eps: float = 1e-13, negligible: float = 1e-12, batch: int = 32) -> np.ndarray:
    """Run an input-grid noise field through a linear kernel given as (T, qx, qy).

    ``out = fftshift(irfft2(sum_a T_a * DTFT[field](q_a)))`` with the DTFT's origin at
    the field's centre pixel (finufft type 2, requested accuracy 1e-13, as the
    kernel's own DTFT).

    Parameters
    ----------
    field : ndarray (..., ny, nx)
        Input stamps (e.g. pure COSMOS noise).
    T, qx, qy : ndarray (V..., A, G, G//2+1)
        As returned by ``shera_dask.kernel.transfer_function`` (A aliases);
        with ``aliased=False`` no alias axis.
    size : int, optional
        Cut the central ``size x size`` stamp (from index ``G//2 - size//2``)
        out of the periodic G-grid result, as ``kernel.reconvolve`` does with
        ``G = kernel.internal_grid_size(...)``.
    eps : float
        Requested accuracy of the NUFFT.
    negligible : float
        Frequencies where ``|T| <= negligible * max|T|`` are left out.
    batch : int
        Stamps per NUFFT call (bounds the memory).

    Returns
    -------
    ndarray (..., V..., M, M), M = size or G
    """
    field = np.asarray(field, dtype=np.float64)
    T = np.asarray(T)
    if not aliased:
        T, qx, qy = T[..., None, :, :], np.asarray(qx)[..., None, :, :], np.asarray(qy)[..., None, :, :]
    M = T.shape[-2]
    lead = field.shape[:-2]
    flat = field.reshape((-1,) + field.shape[-2:]).astype(np.complex128)
    # alias axis first, so that each alias's selected points are contiguous in the NUFFT output
    T = np.moveaxis(T, -3, 0)
    qx = np.moveaxis(np.asarray(qx, dtype=np.float64), -3, 0)
    qy = np.moveaxis(np.asarray(qy, dtype=np.float64), -3, 0)
    absT = np.abs(T)
    sel = absT > negligible * float(absT.max()) if absT.size else absT.astype(bool)
    # fold into [-pi, pi) (the DTFT is 2 pi periodic); finufft's first mode axis is the
    # stamp's y axis, modes centred (index n//2 = mode 0)
    x = np.remainder(qy[sel] + np.pi, 2 * np.pi) - np.pi
    y = np.remainder(qx[sel] + np.pi, 2 * np.pi) - np.pi
    counts = sel.reshape(sel.shape[0], -1).sum(axis=1)
    bounds = np.concatenate([[0], np.cumsum(counts)])
    side = M if size is None else int(size)
    first = M // 2 - side // 2
    out = np.zeros((flat.shape[0],) + T.shape[1:-2] + (side, side))
    for start in range(0, flat.shape[0] if x.size else 0, batch):
        stack = flat[start:start + batch]
        dtft = finufft.nufft2d2(x, y, stack, eps=eps, isign=-1, nthreads=1).reshape(stack.shape[0], -1)
        spectrum = np.zeros((stack.shape[0],) + T.shape[1:], complex)
        for a in range(T.shape[0]):
            if counts[a]:
                spectrum[:, sel[a]] += T[a][sel[a]] * dtft[:, bounds[a]:bounds[a + 1]]
        full = np.fft.fftshift(np.fft.irfft2(spectrum, s=(M, M), axes=(-2, -1)), axes=(-2, -1))
        out[start:start + batch] = full[..., first:first + side, first:first + side]
    return out.reshape(lead + out.shape[1:])
