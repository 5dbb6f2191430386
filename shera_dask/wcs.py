"""The local WCS of each galaxy: the pixel grid it is observed on, and sky coordinates for its shapes.

A galaxy is observed on the pixels of a local affine WCS whose Jacobian (arcsec per pixel)

    W = [[du/dx, du/dy], [dv/dx, dv/dy]]

maps a pixel offset ``(x, y)`` to the sky offset ``(u, v) = W (x, y)``.  Sky coordinates are
those of the input (HST) stamp: ``u`` along its x axis, ``v`` along its y axis, in arcsec; the
shears of a run are applied there.  A square pixel of side ``s`` is ``W = s I``.

The kernel works on a square grid: the pixel grid itself, with pixels of side
``s = sqrt(|det W|)`` (the square pixel of the same area), in the coordinates ``x_o = s (x, y)``.
There the sky is ``u = B x_o`` with the *pixel frame* ``B = W / s`` (``|det B| = 1``;
:func:`pixel_frame`), so that

* a galaxy lensed on the sky by ``A`` (observed -> intrinsic sky coordinates,
  :func:`shera_dask.kernel.jacobians`) has the kernel Jacobian ``A B``
  (:func:`kernel_jacobians`);
* a PSF model of the pixel grid (a stamp, PSFEx, Piff) is used as it is, as a
  :class:`~shera_dask.psf.StampPSF` of pixel side ``s``; an analytic PSF, which is a profile on
  the sky, is read at ``B^(-T) k`` (its ``frame``) and multiplied by the square pixel's response
  (:func:`in_pixel_frame`);
* second moments measured on the pixel grid (pixels^2) are moments on the sky in units of
  ``s^2`` after ``M_sky = B M B^T`` (:func:`sky_moments`): distortions and shears follow from
  them (:func:`sky_distortion`, :func:`sky_shear`, :func:`sky_group`).

For ``W = s I`` (the square pixel) ``B = I`` and every map here is the identity (nothing is
converted at all).  Pure functions of arrays, and the source of each galaxy's Jacobian
(:class:`WCSSource`, built from ``target.wcs`` by :func:`shera_dask.config.wcs_source_from_config`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .distributions import check_columns, per_galaxy_values
from .errors import DataError
from .psf import AnalyticPSF, StampPSF
from .streams import WCS_STREAM
from .variables import estimate_keys

#: the keys of ``target.wcs``, in the draw slots of :data:`WCS_STREAM`
WCS_KEYS = ("dudx", "dudy", "dvdx", "dvdy")
#: a Jacobian whose |det| is below this (arcsec^2 per pixel) is singular
SINGULAR_DET = 1e-12
#: step of the central differences that propagate a shape error through the sky conversion
ERROR_STEP = 1e-5


def square_jacobian(scale: float) -> np.ndarray:
    """The Jacobian (2, 2) of square pixels of ``scale`` arcsec, axes along the sky's."""
    return np.array([[float(scale), 0.0], [0.0, float(scale)]])


def pixel_frame(jacobian) -> tuple[float, np.ndarray]:
    """The kernel's pixel side and pixel frame of a local WCS.

    Parameters
    ----------
    jacobian : array_like (2, 2)
        ``[[dudx, dudy], [dvdx, dvdy]]``, arcsec per pixel.

    Returns
    -------
    scale : float
        ``s = sqrt(|det W|)``, arcsec: the side of the square pixel of the same area.
    frame : ndarray (2, 2)
        ``B = W / s`` (``|det B| = 1``): kernel-frame coordinates -> sky coordinates.
    """
    w = np.asarray(jacobian, float).reshape(2, 2)
    if w[0, 1] == 0.0 and w[1, 0] == 0.0 and w[0, 0] == w[1, 1] and w[0, 0] > 0:
        return float(w[0, 0]), np.eye(2)  # square pixels: exactly s and I (no rounding in sqrt(s^2))
    s = math.sqrt(abs(float(np.linalg.det(w))))
    return s, w / s


def is_square(frame) -> bool:
    """Whether a pixel frame is the identity (a square pixel with the sky's axes): nothing to convert."""
    return frame is None or bool(np.array_equal(np.asarray(frame, float), np.eye(2)))


def kernel_jacobians(jac: np.ndarray, frame) -> np.ndarray:
    """The kernel's Jacobians ``A B`` (..., 2, 2) of sky-frame lensing Jacobians ``A`` (..., 2, 2) on pixel frame ``B``."""
    if is_square(frame):
        return jac
    return np.einsum("...ij,jk->...ik", np.asarray(jac, float), np.asarray(frame, float))


def frame_extent(frame) -> float:
    """The largest |u| or |v| (kernel-frame units) of the corners (+-1, +-1) seen through ``B``: 1 for B = I."""
    if is_square(frame):
        return 1.0
    corners = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]])
    return float(np.abs(corners @ np.asarray(frame, float).T).max())


def sky_moments(mxx, myy, mxy, frame):
    """Second moments on the sky ``B M B^T`` of pixel-grid moments ``M = [[mxx, mxy], [mxy, myy]]`` (broadcast)."""
    if is_square(frame):
        return mxx, myy, mxy
    (a, b), (c, d) = np.asarray(frame, float)
    mxx, myy, mxy = (np.asarray(v, float) for v in (mxx, myy, mxy))
    sxx = a * a * mxx + 2.0 * a * b * mxy + b * b * myy
    syy = c * c * mxx + 2.0 * c * d * mxy + d * d * myy
    sxy = a * c * mxx + (a * d + b * c) * mxy + b * d * myy
    return sxx, syy, sxy


def sky_distortion(e1, e2, frame):
    """The distortion on the sky of a distortion ``(e1, e2)`` measured on the pixel grid (broadcast).

    ``e = (Mxx - Myy, 2 Mxy) / (Mxx + Myy)`` of the moments ``[[1 + e1, e2], [e2, 1 - e1]]``
    (any size: e does not depend on it) after :func:`sky_moments`.  Exact for adaptive moments,
    which transform with the image; for an estimate of the PSF-corrected galaxy, the distortion of
    that galaxy on the sky.  Defined for any (e1, e2) whose sky trace stays positive, which for a
    frame within 5% of a rotation is any |e| < 20 (noisy estimates may exceed 1).
    """
    if is_square(frame):
        return e1, e2
    e1, e2 = np.asarray(e1, float), np.asarray(e2, float)
    sxx, syy, sxy = sky_moments(1.0 + e1, 1.0 - e1, e2, frame)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = sxx + syy
        return (sxx - syy) / t, 2.0 * sxy / t


def sky_shear(g1, g2, frame):
    """The reduced shear on the sky of a shear estimate ``(g1, g2)`` made on the pixel grid (broadcast).

    Through the distortion ``e = 2 g / (1 + |g|^2)`` (:func:`sky_distortion`) and back,
    ``g = e / (1 + sqrt(1 - |e|^2))``; |g| >= 1 (no ellipse) comes back NaN.
    """
    if is_square(frame):
        return g1, g2
    g1, g2 = np.asarray(g1, float), np.asarray(g2, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        f = 2.0 / (1.0 + g1 * g1 + g2 * g2)
        e1, e2 = sky_distortion(f * g1, f * g2, frame)
        back = 1.0 / (1.0 + np.sqrt(1.0 - e1 * e1 - e2 * e2))
        return e1 * back, e2 * back


def _error_factor(convert, c1, c2, frame):
    """sqrt(|det d(sky)/d(pixel)|) of a conversion at (c1, c2): how a round error ellipse's area scales."""
    h = ERROR_STEP
    a1, a2 = convert(c1 + h, c2, frame)
    b1, b2 = convert(c1 - h, c2, frame)
    c1p, c2p = convert(c1, c2 + h, frame)
    c1m, c2m = convert(c1, c2 - h, frame)
    j11, j21 = (a1 - b1) / (2 * h), (a2 - b2) / (2 * h)
    j12, j22 = (c1p - c1m) / (2 * h), (c2p - c2m) / (2 * h)
    return np.sqrt(np.abs(j11 * j22 - j12 * j21))


def sky_group(values: dict, frame, kind: str) -> dict:
    """An estimator group's values (:func:`shera_dask.measurement.results.measure_for_store`) on the sky.

    The estimate (``e1_corr, e2_corr``, or ``g1_corr, g2_corr`` for ``kind == "shear"``) through
    :func:`sky_distortion` / :func:`sky_shear`; ``e1, e2`` (the observed adaptive-moment
    distortions) through :func:`sky_distortion`; ``Mxx, Myy, Mxy`` through :func:`sky_moments`
    (pixels^2 of the square pixel of the same area); ``sigma_e`` times
    ``sqrt(|det J|)``, J the conversion's derivative at the estimate (the error of an
    isotropic error ellipse of the same area).  Everything else (``sigma = det(M)^(1/4)``, which
    B leaves unchanged, flux, centroids ``x0, y0`` on the stamp, ``R2``, S/N, flags, a plugin's
    other outputs) is returned as it is.  The identity for a square frame.
    """
    if is_square(frame):
        return values
    out = dict(values)
    convert = sky_shear if kind == "shear" else sky_distortion
    c1, c2 = estimate_keys(kind)
    if c1 in values and c2 in values:
        e1, e2 = values[c1], values[c2]
        out[c1], out[c2] = convert(e1, e2, frame)
        if "sigma_e" in values:
            out["sigma_e"] = np.asarray(values["sigma_e"], float) * _error_factor(convert, np.asarray(e1, float),
                                                                                   np.asarray(e2, float), frame)
    if "e1" in values and "e2" in values:
        out["e1"], out["e2"] = sky_distortion(values["e1"], values["e2"], frame)
    if all(k in values for k in ("Mxx", "Myy", "Mxy")):
        out["Mxx"], out["Myy"], out["Mxy"] = sky_moments(values["Mxx"], values["Myy"], values["Mxy"], frame)
    return out


def sky_psf_moments(moments: dict, frame) -> dict:
    """``psf_e1, psf_e2`` of :func:`shera_dask.workflow.psf_moments` on the sky (``psf_sigma``, ``psf_fwhm`` unchanged)."""
    if is_square(frame):
        return moments
    out = dict(moments)
    out["psf_e1"], out["psf_e2"] = (float(v) for v in sky_distortion(moments["psf_e1"], moments["psf_e2"], frame))
    return out


def in_pixel_frame(target, jacobian):
    """A galaxy's target PSF in the kernel's frame of its local WCS (the target itself where nothing changes).

    A :class:`~shera_dask.psf.StampPSF` is a PSF of the pixel grid: the same samples with pixel side
    ``s`` (:func:`pixel_frame`).  An analytic PSF is a profile on the sky: the same profile with the
    pixel frame ``B`` and the square pixel of side ``s``.
    """
    s, frame = pixel_frame(jacobian)
    same_scale = math.isclose(float(target.scale), s, rel_tol=1e-12, abs_tol=0.0)
    if isinstance(target, StampPSF):
        if same_scale:
            return target
        return StampPSF(target.array, s, name=target.name, sampling=target.sampling)
    if isinstance(target, AnalyticPSF):
        square = is_square(frame)
        own = target.frame
        if same_scale and ((square and own is None) or (own is not None and np.array_equal(own, frame))):
            return target
        params = {"fwhm": target.profile_fwhm, "scale": s, "g1": target.g1, "g2": target.g2,
                  "frame": None if square else frame}
        if hasattr(target, "beta"):
            params["beta"] = target.beta
        return type(target)(**params)
    raise DataError(f"a target PSF of type {type(target).__name__} cannot be put on a local WCS")


# ------------------------------------------------------------------ configuration

@dataclass(eq=False)
class WCSSource:
    """The ``target.wcs`` of a run: each Jacobian entry a number, a distribution or a catalogue column.

    Attributes
    ----------
    params : dict
        ``{key: Distribution}`` for every key of :data:`WCS_KEYS`.
    """

    params: dict

    @property
    def fixed(self) -> bool:
        """One Jacobian for every galaxy."""
        return all(d.kind == "fixed" for d in self.params.values())

    def typical(self) -> np.ndarray:
        """A representative Jacobian (2, 2): the values, mid-ranges and means (NaN for a column)."""
        return np.array([self.params[k].typical for k in WCS_KEYS], float).reshape(2, 2)

    def check(self, catalog, rows) -> None:
        """CatalogMismatch for a catalogue column that is missing or not numeric (before any work)."""
        check_columns(self.params, catalog, "target.wcs")

    def jacobians(self, catalog, rows, seed: int) -> np.ndarray:
        """The Jacobian (G, 2, 2) of each galaxy of catalogue ``rows``; entry p of galaxy IDENT drawn from
        ``SeedSequence((seed, IDENT, WCS_STREAM, p))``, p the index in :data:`WCS_KEYS`."""
        return per_galaxy_values([self.params[k] for k in WCS_KEYS], catalog, rows, seed, WCS_STREAM).reshape(-1, 2, 2)

    def describe(self) -> dict:
        return {k: self.params[k].to_config() for k in WCS_KEYS}


def jacobian_error(jacobian) -> str | None:
    """Why a drawn Jacobian cannot be a galaxy's pixel grid (non-finite, singular), or None."""
    w = np.asarray(jacobian, float)
    if not np.all(np.isfinite(w)):
        return f"local WCS Jacobian {w.tolist()} is not finite"
    if abs(float(np.linalg.det(w))) < SINGULAR_DET:
        return f"local WCS Jacobian {w.tolist()} is singular (det {float(np.linalg.det(w)):.3g} arcsec^2)"
    return None


