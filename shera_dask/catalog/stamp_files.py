"""Single stamps: ``file.fits:N`` specifications, one image HDU as float64, the PSF sum check."""

from __future__ import annotations

import os
import pathlib
import re
import warnings

import numpy as np

from ..stamps import normalised_psf
from .fits_headers import open_fits, stamp_from_hdul

#: relative tolerance on a PSF stamp's sum beyond which renormalising it warns
PSF_SUM_TOLERANCE = 0.05


class PSFNormalisationWarning(UserWarning):
    """A PSF stamp's sum was more than :data:`PSF_SUM_TOLERANCE` away from 1 (it was renormalised)."""


def parse_path_hdu(spec: str | os.PathLike, default_hdu: int = 0) -> tuple[pathlib.Path, int]:
    """Split ``"file.fits:2"`` into ``(Path("file.fits"), 2)``; without ``:N`` the HDU is ``default_hdu``.

    ``"file.fits[2]"`` is accepted too.  Only a trailing non-negative integer counts as an HDU, so
    paths containing colons elsewhere are left alone.
    """
    text = os.fspath(spec)
    match = re.fullmatch(r"(.+?)(?::(\d+)|\[(\d+)\])", text)
    if match and not os.path.exists(text):
        return pathlib.Path(match.group(1)), int(match.group(2) or match.group(3))
    return pathlib.Path(text), int(default_hdu)


def read_stamp(path: str | os.PathLike, hdu: int = 0, *, bias: float = 0.0) -> np.ndarray:
    """Read one image HDU of a FITS file as float64, subtracting a soft bias.

    Parameters
    ----------
    path : path-like
        The FITS file; ``"file.fits:N"`` also selects HDU ``N`` (overriding ``hdu``).
    hdu : int
        0-based HDU index.
    bias : float
        Soft bias (counts/pixel) subtracted *after* casting to float64, so unsigned integer
        stamps (e.g. SDSS PSFs, uint16 with BZERO=32768 and a bias of 1000) keep their
        negative noise excursions.

    Returns
    -------
    ndarray, float64, shape (ny, nx)

    Raises
    ------
    DataError
        Missing file, missing HDU (the message gives the number of HDUs), or a non-image HDU.
    """
    path, hdu = parse_path_hdu(path, hdu)
    with open_fits(path, raw_images=True) as hdul:
        return stamp_from_hdul(hdul, hdu, path, bias)


def checked_psf(psf: np.ndarray, name: str) -> tuple[np.ndarray, float]:
    """:func:`shera_dask.stamps.normalised_psf`, warning when the sum is far from 1."""
    psf, total = normalised_psf(psf, f"{name} PSF")
    if abs(total - 1.0) > PSF_SUM_TOLERANCE:
        warnings.warn(f"{name}: PSF sums to {total:.4f}, more than {PSF_SUM_TOLERANCE:.0%} from 1; "
                      "renormalised to 1", PSFNormalisationWarning, stacklevel=3)
    return psf, total
