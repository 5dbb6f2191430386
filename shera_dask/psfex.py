"""PSFEx PSF models (``.psf`` files), read natively with astropy and evaluated at any position.

A PSFEx model is a FITS binary table (HDU 1) with one row whose ``PSF_MASK`` column holds the
basis images ``B_t`` (``PSFAXIS3`` of them, each ``PSFAXIS2`` x ``PSFAXIS1``), and a header
that says how they combine: the PSF at image position ``(x, y)`` is

    PSF(x, y) = sum_t  P_t(X, Y) B_t,      X = (x - POLZERO1) / POLSCAL1,  Y = (y - POLZERO2) / POLSCAL2

with ``P_t`` the monomials of the polynomial PSFEx fitted (``POLNAXIS`` = 2 context variables
``POLNAME1, POLNAME2`` = X*_IMAGE, Y*_IMAGE, in ``POLNGRP`` groups ``POLGRP1, POLGRP2`` of
degrees ``POLDEG1[, POLDEG2]``).  The terms are in PSFEx's order: an odometer over the
variables in file order, the first turning fastest, each variable's power raised while its
group's total degree allows.  For the usual single group of degree d that is, for each power
j of Y, the powers i = 0..d-j of X -- 1, X, ..., X^d, Y, XY, ..., Y^d -- the order GalSim's
``DES_PSFEx`` and Piff read; for X and Y in groups of their own (degrees d1, d2) the tensor
product X^i Y^j, i = 0..d1 fastest.  Positions are in the model's own pixel coordinates (those
of the catalogue PSFEx was run on: SExtractor's, 1-based), exactly as ``POLZERO`` is.

PSFEx sets ``POLZERO`` to the middle and ``POLSCAL`` to the extent of the stars it fitted, so
the fitted range is ``|X|, |Y| <= 1/2`` (:meth:`PSFExModel.outside_fit`).  The samples are the
effective PSF (the pixel response included) at ``PSF_SAMP`` image pixels, centred on sample
``(PSFAXIS2 // 2, PSFAXIS1 // 2)`` (0-based, the convention of SExtractor's vignets and of
this package); :class:`shera_dask.psf.StampPSF` takes them with ``sampling = PSF_SAMP``.
Pure numpy after the read; :func:`write_psfex` writes a model (for tests and examples).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from astropy.io import fits

from .errors import DataError

#: header keywords a PSFEx model must have (HDU 1)
REQUIRED_KEYWORDS = ("POLNAXIS", "POLNGRP", "PSFNAXIS", "PSFAXIS1", "PSFAXIS2", "PSFAXIS3", "PSF_SAMP")
#: the fitted range of the scaled context variables (POLZERO the middle, POLSCAL the extent)
FIT_HALF_RANGE = 0.5


def term_exponents(groups, degrees) -> np.ndarray:
    """Exponents of the polynomial's terms, in PSFEx's order.

    Parameters
    ----------
    groups : sequence of int
        The group (1-based, ``POLGRPi``) of each context variable, in file order.
    degrees : sequence of int
        The total degree of each group (``POLDEGg``).

    Returns
    -------
    ndarray (T, n_variables) of int
        Row t: the power of each variable in term t.  Term 0 is the constant; the first
        variable's power turns fastest, a variable's power rises while its group's
        remaining degree allows, and when it cannot, it returns to 0 and the next
        variable's power rises (an odometer).
    """
    groups = [int(g) - 1 for g in groups]
    degrees = [int(d) for d in degrees]
    n = len(groups)
    expo = [0] * n
    budget = list(degrees)
    out = [tuple(expo)]
    while True:
        for d in range(n):
            g = groups[d]
            if budget[g] > 0:
                budget[g] -= 1
                expo[d] += 1
                break
            budget[g] += expo[d]
            expo[d] = 0
        else:
            break  # every variable wrapped around: all terms listed
        out.append(tuple(expo))
    return np.array(out, dtype=np.int64).reshape(-1, n)


@dataclass(frozen=True)
class PSFExModel:
    """A PSFEx model read by :func:`read_psfex`.

    Attributes
    ----------
    path : str
    basis : ndarray (T, ny, nx) float64
        ``PSF_MASK``, one image per polynomial term.
    exponents : ndarray (T, 2) int
        Powers of (X, Y) in each term (:func:`term_exponents`, reordered to x, y).
    zero, scale : ndarray (2,)
        ``POLZERO``, ``POLSCAL`` of x and y.
    sampling : float
        ``PSF_SAMP``: sample spacing in image pixels.
    """

    path: str
    basis: np.ndarray
    exponents: np.ndarray
    zero: np.ndarray
    scale: np.ndarray
    sampling: float

    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx) of the PSF images."""
        return tuple(self.basis.shape[1:])

    def scaled(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """The context variables ``X = (x - POLZERO1) / POLSCAL1``, ``Y`` likewise (broadcast)."""
        return ((np.asarray(x, float) - self.zero[0]) / self.scale[0],
                (np.asarray(y, float) - self.zero[1]) / self.scale[1])

    def terms(self, x, y) -> np.ndarray:
        """The polynomial terms at positions ``x, y`` (G,): (G, T)."""
        sx, sy = self.scaled(np.atleast_1d(x), np.atleast_1d(y))
        return sx[:, None] ** self.exponents[None, :, 0] * sy[:, None] ** self.exponents[None, :, 1]

    def arrays_at(self, x, y) -> np.ndarray:
        """The PSF samples at positions ``x, y`` (G,) in the model's pixel coordinates: (G, ny, nx), not normalised.

        The terms are added in their order, element by element, so that a galaxy's PSF is the same to
        the last bit whichever other positions share the call (a matrix product's rounding depends on
        the shapes it is given).
        """
        terms = self.terms(x, y)
        out = np.zeros((terms.shape[0],) + self.shape)
        for t in range(terms.shape[1]):
            out += terms[:, t, None, None] * self.basis[t]
        return out

    def fitted_range(self) -> np.ndarray:
        """The range of the fitted stars, ``[[x_lo, x_hi], [y_lo, y_hi]]`` in pixels (POLZERO -+ POLSCAL / 2)."""
        half = FIT_HALF_RANGE * np.abs(self.scale)
        return np.stack([self.zero - half, self.zero + half], axis=1)

    def outside_fit(self, x, y) -> np.ndarray:
        """How far (pixels, >= 0) each position ``x, y`` (G,) is outside the fitted range: (G, 2) for x and y."""
        lo_hi = self.fitted_range()
        pos = np.stack([np.atleast_1d(np.asarray(x, float)), np.atleast_1d(np.asarray(y, float))], axis=1)
        return np.maximum(np.maximum(lo_hi[:, 0] - pos, pos - lo_hi[:, 1]), 0.0)

    def describe(self) -> dict:
        return {"path": self.path, "shape": list(self.shape), "terms": int(len(self.exponents)),
                "polzero": self.zero.tolist(), "polscal": self.scale.tolist(), "psf_samp": self.sampling}


def _keyword(header, key, path):
    if key not in header:
        raise DataError(f"{path!r} is not a PSFEx model: HDU 1 has no {key} keyword")
    return header[key]


def read_psfex(path) -> PSFExModel:
    """Read a PSFEx ``.psf`` file (cached per path and modification time).

    Raises
    ------
    DataError
        With one line saying why: not FITS, not a PSFEx model (no binary table with a
        ``PSF_MASK`` column and the PSFEx keywords in HDU 1), ``POLNAXIS`` other than 2,
        context variables other than X*_IMAGE / Y*_IMAGE, a basis whose shape disagrees with
        the header or the polynomial, a non-positive ``PSF_SAMP`` or ``POLSCAL``, non-finite samples.
    """
    p = Path(path)
    try:
        mtime = p.stat().st_mtime_ns
    except OSError as exc:
        raise DataError(f"cannot read PSFEx model {str(path)!r}: {exc.strerror or exc}") from None
    return _read(str(p), mtime)


@functools.lru_cache(maxsize=8)
def _read(path: str, mtime_ns: int) -> PSFExModel:
    try:
        hdul = fits.open(path, memmap=False)
    except OSError as exc:
        raise DataError(f"{path!r} is not a PSFEx model: not a FITS file ({exc})") from None
    except Exception as exc:  # astropy raises several types for a file that is not FITS
        raise DataError(f"{path!r} is not a PSFEx model: not a FITS file ({exc})") from None
    with hdul:
        if len(hdul) < 2 or not isinstance(hdul[1], fits.BinTableHDU):
            raise DataError(f"{path!r} is not a PSFEx model: HDU 1 is not a binary table")
        hdu = hdul[1]
        header = hdu.header
        names = [n.upper() for n in (hdu.columns.names or [])]
        if "PSF_MASK" not in names:
            raise DataError(f"{path!r} is not a PSFEx model: HDU 1 has no PSF_MASK column")
        for key in REQUIRED_KEYWORDS:
            _keyword(header, key, path)
        naxis = int(header["POLNAXIS"])
        if naxis != 2:
            raise DataError(f"PSFEx model {path!r}: POLNAXIS = {naxis}; only models of the two image "
                            "coordinates (POLNAXIS = 2) can be evaluated at a galaxy's position")
        ngroup = int(header["POLNGRP"])
        names_xy = [str(_keyword(header, f"POLNAME{i}", path)).strip().upper() for i in (1, 2)]
        groups = [int(_keyword(header, f"POLGRP{i}", path)) for i in (1, 2)]
        if not (1 <= ngroup <= 2) or any(not 1 <= g <= ngroup for g in groups):
            raise DataError(f"PSFEx model {path!r}: POLNGRP = {ngroup} with POLGRP1, POLGRP2 = {groups}: "
                            "the two context variables must be in 1 or 2 groups")
        degrees = [int(_keyword(header, f"POLDEG{g}", path)) for g in range(1, ngroup + 1)]
        if any(d < 0 for d in degrees):
            raise DataError(f"PSFEx model {path!r}: negative polynomial degree {degrees}")
        axis_of = []
        for name in names_xy:
            if name.startswith("X") and name.endswith("IMAGE"):
                axis_of.append(0)
            elif name.startswith("Y") and name.endswith("IMAGE"):
                axis_of.append(1)
            else:
                axis_of.append(-1)
        if sorted(axis_of) != [0, 1]:
            raise DataError(f"PSFEx model {path!r}: context variables {names_xy}; only the image "
                            "coordinates X*_IMAGE and Y*_IMAGE can be evaluated at a galaxy's position")
        zero = np.array([float(_keyword(header, f"POLZERO{i}", path)) for i in (1, 2)])
        scale = np.array([float(_keyword(header, f"POLSCAL{i}", path)) for i in (1, 2)])
        if not np.all(np.isfinite(zero)) or not np.all(np.isfinite(scale) & (scale > 0)):
            raise DataError(f"PSFEx model {path!r}: POLZERO {zero.tolist()} / POLSCAL {scale.tolist()} must be "
                            "finite, POLSCAL positive")
        sampling = float(header["PSF_SAMP"])
        if not (sampling > 0 and math.isfinite(sampling)):
            raise DataError(f"PSFEx model {path!r}: PSF_SAMP must be positive, got {sampling}")
        if int(header["PSFNAXIS"]) != 3:
            raise DataError(f"PSFEx model {path!r}: PSFNAXIS = {header['PSFNAXIS']}, expected 3")
        shape = (int(header["PSFAXIS3"]), int(header["PSFAXIS2"]), int(header["PSFAXIS1"]))
        basis = np.asarray(hdu.data["PSF_MASK"][0], dtype=np.float64)
    exponents = term_exponents(groups, degrees)
    if basis.shape != shape or shape[0] != len(exponents):
        raise DataError(f"PSFEx model {path!r}: PSF_MASK has shape {basis.shape}, the header says {shape} "
                        f"and the polynomial has {len(exponents)} terms")
    if not np.all(np.isfinite(basis)):
        raise DataError(f"PSFEx model {path!r}: PSF_MASK has non-finite values")
    # columns of the exponents in file order -> (x, y)
    xy = np.empty_like(exponents)
    xy[:, axis_of[0]] = exponents[:, 0]
    xy[:, axis_of[1]] = exponents[:, 1]
    order = np.argsort(axis_of)
    basis.flags.writeable = False
    xy.flags.writeable = False
    zero, scale = zero[order], scale[order]
    zero.flags.writeable = False
    scale.flags.writeable = False
    return PSFExModel(path, basis, xy, zero, scale, sampling)


def write_psfex(path, basis, *, degree=None, zero=(0.0, 0.0), scale=(1.0, 1.0), sampling=1.0,
                groups=(1, 1), degrees=None, names=("X_IMAGE", "Y_IMAGE"), overwrite=False) -> str:
    """Write a PSFEx model file with the layout :func:`read_psfex` (and PSFEx's readers) expect.

    Parameters
    ----------
    basis : array_like (T, ny, nx)
        One image per term, in :func:`term_exponents` order.
    degree : int, optional
        The degree of the single group (``groups = (1, 1)``).
    zero, scale : (float, float)
        ``POLZERO``, ``POLSCAL`` (pixels).
    sampling : float
        ``PSF_SAMP``.
    groups, degrees : optional
        ``POLGRP1, POLGRP2`` and the degree of each group (instead of ``degree``).
    names : (str, str)
        ``POLNAME1, POLNAME2``.

    Returns
    -------
    str
        The path written.
    """
    basis = np.asarray(basis, dtype=np.float32)
    if degrees is None:
        degrees = (int(degree),)
    ngroup = len(degrees)
    hdr = fits.Header()
    hdr["LOADED"] = (1, "stars loaded")
    hdr["ACCEPTED"] = (1, "stars accepted")
    hdr["POLNAXIS"] = 2
    for i in (1, 2):
        hdr[f"POLGRP{i}"] = int(groups[i - 1])
        hdr[f"POLNAME{i}"] = names[i - 1]
        hdr[f"POLZERO{i}"] = float(zero[i - 1])
        hdr[f"POLSCAL{i}"] = float(scale[i - 1])
    hdr["POLNGRP"] = ngroup
    for g in range(ngroup):
        hdr[f"POLDEG{g + 1}"] = int(degrees[g])
    hdr["PSF_FWHM"] = 0.0
    hdr["PSF_SAMP"] = float(sampling)
    hdr["PSFNAXIS"] = 3
    hdr["PSFAXIS1"] = basis.shape[2]
    hdr["PSFAXIS2"] = basis.shape[1]
    hdr["PSFAXIS3"] = basis.shape[0]
    column = fits.Column(name="PSF_MASK", format=f"{basis.size}E", dim=str(basis.shape[::-1]),
                         array=basis[np.newaxis])
    table = fits.BinTableHDU.from_columns([column], header=hdr, name="PSF_DATA")
    fits.HDUList([fits.PrimaryHDU(), table]).writeto(path, overwrite=overwrite)
    return str(path)


def fit_basis(psf_images, x, y, *, degree: int, zero, scale) -> np.ndarray:
    """The PSFEx basis of degree ``degree`` that fits PSF images at positions by least squares.

    Parameters
    ----------
    psf_images : array_like (G, ny, nx)
        The PSF (samples) at each position.
    x, y : array_like (G,)
        Positions in pixels.
    zero, scale : (float, float)
        ``POLZERO``, ``POLSCAL`` of the model.

    Returns
    -------
    ndarray (T, ny, nx)
        The basis, in :func:`term_exponents` order (one group).
    """
    exps = term_exponents((1, 1), (degree,))
    sx = (np.asarray(x, float) - zero[0]) / scale[0]
    sy = (np.asarray(y, float) - zero[1]) / scale[1]
    design = sx[:, None] ** exps[None, :, 0] * sy[:, None] ** exps[None, :, 1]
    images = np.asarray(psf_images, float)
    coef, *_ = np.linalg.lstsq(design, images.reshape(len(images), -1), rcond=None)
    return coef.reshape((len(exps),) + images.shape[1:])
