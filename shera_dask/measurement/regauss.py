"""Re-Gaussianization (Hirata & Seljak 2003, section 2.3) of image stacks, as HSM computes it.

``I' = I + G_f * (G_P - P)``: the galaxy image plus the convolution of the
Gaussian approximation of the deconvolved galaxy with the PSF's departure
from its best-fitting Gaussian, on HSM's boxes and with HSM's circular FFT
convolution (so that ``I'`` equals HSM's to rounding); the convolutions are
batched FFTs over the stack.  Pure numerics: no I/O.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.fft

from .adaptive_kernels import NSIG_RG, NSIG_RG2, kernel_jit

__all__ = ["nonzero_bounds", "regaussianized"]

# Re-Gaussianization convolution (in double precision: float32 moves e_corr of poorly
# resolved images, R2 < 0.05, by up to 1e-3): an axis along which HSM's circular
# convolution does not wrap is transformed at the shortest sufficient length instead
# of HSM's N (same numbers to rounding; False uses N everywhere, as a check).
_SHORTEN_LINEAR_AXES = True


@kernel_jit
def _first_nonzero_row(img, start, stop, step, lo, hi):
    """The first ``y`` of ``range(start, stop, step)`` whose pixels ``img[y, lo:hi]`` are not all
    zero, -1 if none (columns: pass ``img.T``)."""
    for y in range(start, stop, step):
        for x in range(lo, hi):
            if img[y, x] != 0.0:
                return y
    return -1


@kernel_jit
def _nonzero_bounds(images, bounds):
    """Inclusive ``(ymin, ymax, xmin, xmax)`` of each image's non-zero pixels, into
    ``bounds (n, 4)``; ``(0, -1, 0, -1)`` for an all-zero image.  Scans inwards from
    each edge and stops at the first non-zero pixel, so a stamp with non-zero
    edges costs a few pixels."""
    n, ny, nx = images.shape
    for i in range(n):
        img = images[i]
        ymin = _first_nonzero_row(img, 0, ny, 1, 0, nx)
        if ymin < 0:
            bounds[i, 0], bounds[i, 1], bounds[i, 2], bounds[i, 3] = 0, -1, 0, -1
            continue
        # each scan below meets a non-zero pixel: row ymin has one
        ymax = _first_nonzero_row(img, ny - 1, ymin - 1, -1, 0, nx)
        xmin = _first_nonzero_row(img.T, 0, nx, 1, ymin, ymax + 1)
        xmax = _first_nonzero_row(img.T, nx - 1, xmin - 1, -1, ymin, ymax + 1)
        bounds[i, 0], bounds[i, 1], bounds[i, 2], bounds[i, 3] = ymin, ymax, xmin, xmax


@kernel_jit
def _good_fft_size(n):
    """GalSim's goodFFTSize: the smallest 2^k or 3 * 2^k (even) that is >= n."""
    if n <= 2:
        return 2
    p2 = 1 << max(1, int(math.ceil(math.log2(n * (1 - 1e-5)))))
    k = max(1, int(math.ceil(math.log2(n * (1 - 1e-5) / 3.0))))
    return min(p2, 3 * (1 << k))


@kernel_jit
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


@kernel_jit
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


@kernel_jit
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


@kernel_jit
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


@kernel_jit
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


@kernel_jit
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


#: Public names of the two steps the estimators use.
nonzero_bounds = _nonzero_bounds
regaussianized = _regaussianized
