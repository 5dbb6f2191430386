"""References for the kernel tests: the kernel written out plainly, one variant at a time
(:func:`reference_reconvolve`), the DTFT as a direct sum (:func:`direct_dtft`) and what the kernel
subtracted as its wrap correction (:func:`wrapped_back`).

The plain kernel, per variant: the DTFTs of the image and the PSF at every sheared output frequency (aliases of an
analytic target included, |G_T| >= GT_NEGLIGIBLE), ``I_C / G_C`` (``Y / G_C`` where Y < Y_FLOOR),
times G_T / |det A|, folded onto the rfft bins of the internal grid and inverted, the far-field wrap-around
(:func:`shera_dask.kernel.wrap_correction_terms`, weighted by the sheared galaxy's flux, centroid and
second moments) subtracted.  No grouping of variants by quarter turns or opposite shears, no compiled
assembly; the galaxy's moments from its normalised cumulants (the image's minus the PSF's), not from the
kernel's raw-moment ratio.
"""

import numpy as np

from shera_dask import kernel
from shera_dask.fourier import dtft_stack
from shera_dask.kernel.grid import output_frequencies_with_aliases, stamps_from_spectra


def reference_reconvolve(image, psf, target, jac, *, pixel_scale, size, wrap_margin=kernel.WRAP_MARGIN_FWHM):
    """Images (..., size, size) of the original kernel design for the Jacobians ``jac`` (..., 2, 2)."""
    jac = np.asarray(jac, float)
    lead = jac.shape[:-2]
    flat = jac.reshape(-1, 2, 2)
    grid = kernel.internal_grid_size(np.shape(image), jac, pixel_scale=pixel_scale, target=target, size=size,
                                     wrap_margin=wrap_margin)
    k_all, gt_all = output_frequencies_with_aliases(target, grid)
    n_freq = grid * (grid // 2 + 1)
    keep = np.flatnonzero(np.abs(gt_all) >= kernel.GT_NEGLIGIBLE)
    k, gt, bins = k_all[keep], gt_all[keep], keep % n_freq
    spectra = np.zeros((len(flat), n_freq), complex)
    for v, a in enumerate(flat):
        q = (np.linalg.inv(a).T @ k.T) * pixel_scale  # (2, P)
        img_ft, psf_ft = dtft_stack([image, psf], q[0], q[1])
        factor, _ = kernel.deconvolution_factor(psf_ft, kernel.PD_THRESHOLD, kernel.PD_EXPONENT)
        np.add.at(spectra[v], bins, img_ft * factor * gt / abs(np.linalg.det(a)))
    spectra = spectra.reshape(lead + (grid, grid // 2 + 1))
    images = stamps_from_spectra(spectra, grid, size)
    if wrap_margin is None:
        return images
    # the far-field wrap correction: per unit of each variant's total flux (the zero-frequency bin), W
    # expanded to second order about the stamp centre in the sheared galaxy's centroid and covariance
    terms = kernel.wrap_correction_terms(target, grid, size)
    (_, mu_i, c_i), (_, mu_g, c_g) = _cumulants(image), _cumulants(psf)
    ratio = pixel_scale / target.scale
    flux = spectra[..., 0, 0].real.reshape(-1)
    wrapped = np.empty((len(flat), size, size))
    for v, a in enumerate(flat):
        inv = np.linalg.inv(a) * ratio
        mu = inv @ (mu_i - mu_g)
        second = inv @ (c_i - c_g) @ inv.T + np.outer(mu, mu)
        wrapped[v] = flux[v] * (terms[0] - mu[0] * terms[1] - mu[1] * terms[2] + 0.5 * second[0, 0] * terms[3]
                                + second[0, 1] * terms[4] + 0.5 * second[1, 1] * terms[5])
    return images - wrapped.reshape(images.shape)


def _cumulants(stamp):
    """Flux, centroid (x, y) and covariance of a stamp, pixels from its centre pixel (x = column)."""
    ny, nx = stamp.shape
    y, x = np.mgrid[:ny, :nx]
    x, y = x - nx // 2, y - ny // 2
    flux = stamp.sum()
    mu = np.array([(stamp * x).sum(), (stamp * y).sum()]) / flux
    dx, dy = x - mu[0], y - mu[1]
    cov = np.array([[(stamp * dx * dx).sum(), (stamp * dx * dy).sum()],
                    [(stamp * dx * dy).sum(), (stamp * dy * dy).sum()]]) / flux
    return flux, mu, cov


def wrapped_back(res, target, size):
    """What ``reconvolve`` subtracted from the central ``size`` x ``size`` stamp of its periodic grid."""
    terms = kernel.wrap_correction_terms(target, res.grid_size, size)
    return np.einsum("...t,tyx->...yx", res.wrap_coefficients, terms)


def direct_dtft(array, qx, qy):
    """The DTFT of ``array`` (origin at its centre pixel) at ``(qx, qy)`` rad/pixel, as a direct sum."""
    ny, nx = array.shape
    ys, xs = np.indices(array.shape)
    phase = np.exp(-1j * (np.multiply.outer(qx, xs - nx // 2) + np.multiply.outer(qy, ys - ny // 2)))
    return (phase * array).sum(axis=(-2, -1))
