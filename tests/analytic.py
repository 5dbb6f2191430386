"""Closed-form elliptical Gaussians sampled on pixel grids (the analytic truth of the kernel tests)."""

import numpy as np


def gaussian_stamp(size, scale, cov, flux=1.0, centre=(0.0, 0.0)):
    """Point samples of a 2-D Gaussian of covariance ``cov`` (arcsec^2) times the pixel area.

    Parameters
    ----------
    size : int or (ny, nx)
        Stamp shape; the origin is pixel (ny//2, nx//2).
    scale : float
        Pixel scale, arcsec.
    cov : ndarray (2, 2)
        Covariance in arcsec^2, (x, y) order.
    flux : float
        Total flux of the continuous profile.
    centre : (x, y)
        Offset of the profile's centre from the origin, arcsec.
    """
    ny, nx = (size, size) if np.isscalar(size) else size
    x = (np.arange(nx) - nx // 2) * scale - centre[0]
    y = (np.arange(ny) - ny // 2) * scale - centre[1]
    xx, yy = np.meshgrid(x, y)
    inv = np.linalg.inv(cov)
    quad = inv[0, 0] * xx**2 + 2 * inv[0, 1] * xx * yy + inv[1, 1] * yy**2
    return flux * scale**2 * np.exp(-0.5 * quad) / (2 * np.pi * np.sqrt(np.linalg.det(cov)))


def rotation(theta):
    return np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
