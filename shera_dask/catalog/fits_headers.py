"""Raw FITS access: lazy opening, the HDU layout scanner, direct pixel reads.

A Dask worker reads only a few HDUs of files that may hold thousands of
extensions.  :func:`_hdu_layouts` finds where every plain 2-D image's pixels are
(byte offset, shape, dtype, BSCALE/BZERO/BLANK) by scanning the header blocks
once per process and file; :func:`read_pixels` then reads a stamp straight from
its offset.  Anything unusual (tile-compressed images, malformed or truncated
files) goes through astropy, which also reports what is wrong.
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np
from astropy.io import fits

from ..errors import DataError


def open_fits(path: str | os.PathLike, what: str = "FITS file", *, raw_images: bool = False):
    """Open a FITS file lazily (headers parsed on access, pixels memory-mapped).

    ``raw_images=True`` leaves integer images unscaled (BZERO/BSCALE not applied): astropy
    cannot memory-map scaled data, and :func:`stamp_from_hdul` applies the scaling itself.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise DataError(f"{what} not found: {path}")
    try:
        return fits.open(path, memmap=True, lazy_load_hdus=True, do_not_scale_image_data=raw_images)
    except OSError as exc:
        raise DataError(f"cannot read {what} {path}: {exc}") from exc


def fits_hdu(hdul, index: int, path: str | os.PathLike):
    """HDU ``index`` of an open HDUList; only the headers up to it are parsed."""
    try:
        if index < 0:
            raise IndexError
        return hdul[index]
    except IndexError:
        raise DataError(f"{os.fspath(path)} has no HDU {index}: it has {len(hdul)} HDUs "
                        f"(0..{len(hdul) - 1})") from None


def stamp_from_hdul(hdul, index: int, path, bias: float = 0.0) -> np.ndarray:
    """Pixels of one image HDU as a new float64 array, integer data cast before subtracting ``bias``."""
    hdu = fits_hdu(hdul, index, path)
    try:
        data = hdu.data
    except (TypeError, ValueError, OSError) as exc:  # e.g. a file cut short: "buffer is too small"
        raise DataError(f"cannot read {os.fspath(path)} HDU {index}: truncated or corrupt pixel data ({exc})") from None
    if data is None or getattr(data, "ndim", 0) != 2 or hasattr(hdu, "columns"):
        shape = None if data is None else getattr(data, "shape", None)
        raise DataError(f"{os.fspath(path)} HDU {index} is not a 2-D image (data shape {shape})")
    header = hdu.header
    image = _physical_values(data, header.get("BLANK") if data.dtype.kind in "iu" else None,
                             float(header.get("BSCALE", 1.0)), float(header.get("BZERO", 0.0)))
    if bias:
        image -= float(bias)
    return image


def _physical_values(data: np.ndarray, blank, bscale: float, bzero: float) -> np.ndarray:
    """Stored pixels as float64 physical values: BLANK (integer data) -> NaN, then ``bscale * x + bzero``.

    The cast comes first: an unsigned 16-bit pixel (stored as int16 + BZERO 32768) below a
    soft bias must become negative, not wrap around to ~65000.
    """
    image = np.array(data, dtype=np.float64, copy=True)
    if blank is not None:
        image[np.asarray(data) == blank] = np.nan
    if bscale != 1.0:
        image *= bscale
    if bzero != 0.0:
        image += bzero
    return image


#: FITS BITPIX -> big-endian numpy dtype of the stored pixels
_BITPIX_DTYPES = {8: ">u1", 16: ">i2", 32: ">i4", 64: ">i8", -32: ">f4", -64: ">f8"}
#: files whose HDU layout a process keeps (see :func:`_hdu_layouts`)
LAYOUT_CACHE_FILES = 64
_LAYOUTS: dict = {}


@dataclasses.dataclass(frozen=True)
class _ImageLayout:
    """Where a plain 2-D image HDU's pixels are in its file, and how to scale them."""

    offset: int
    shape: tuple[int, int]
    dtype: str
    bscale: float
    bzero: float
    blank: int | None


def _hdu_layouts(path: str | os.PathLike, what: str) -> list:
    """The layout of every HDU of a FITS file: an :class:`_ImageLayout` for plain 2-D images, else None.

    astropy finds HDU k by parsing the k headers before it, so a batch of
    galaxies near the end of a file with thousands of extensions would cost
    thousands of header parses.  Every header is parsed once per process and
    file (keyed by path, size and modification time, so a rewritten file is
    indexed again); the pixels are then read directly from their offset.
    """
    path = os.fspath(path)
    try:
        st = os.stat(path)
    except OSError:
        st = None
    key = (os.path.abspath(path), st.st_size, st.st_mtime_ns) if st else None
    if key in _LAYOUTS:
        return _LAYOUTS[key]
    layouts = _scanned_layouts(path) if st else None
    if layouts is None:  # not a plain, complete FITS file: astropy reads it (and reports what is wrong)
        layouts = _astropy_layouts(path, what)
    if key is not None:
        if len(_LAYOUTS) >= LAYOUT_CACHE_FILES:
            _LAYOUTS.pop(next(iter(_LAYOUTS)))
        _LAYOUTS[key] = layouts
    return layouts


#: header keywords :func:`_scanned_layouts` reads
_LAYOUT_KEYS = {b"SIMPLE", b"XTENSION", b"BITPIX", b"NAXIS", b"PCOUNT", b"GCOUNT", b"GROUPS", b"BSCALE",
                b"BZERO", b"BLANK"}
_BLOCK = 2880


def _card_value(text: bytes):
    """Value of a FITS card's value field (bytes 10-80): str, bool, int or float."""
    text = text.strip()
    if text.startswith(b"'"):
        return text[1:].split(b"'", 1)[0].decode("ascii", "replace").rstrip()
    token = text.split(b"/", 1)[0].strip()
    if token in (b"T", b"F"):
        return token == b"T"
    try:
        return int(token)
    except ValueError:
        return float(token.replace(b"D", b"E"))


def _scanned_layouts(path: str) -> list | None:
    """The HDU layouts of a FITS file from its header blocks alone, or None for anything unusual.

    Reads each header's 2880-byte blocks and skips each data unit by its size
    (``|BITPIX|/8 * GCOUNT * (PCOUNT + NAXIS1 * ... * NAXISn)``): ~0.02 ms per HDU,
    where astropy parses every card of every header (~3 ms per HDU, 3 s for a
    1,000-galaxy file of GalSim's COSMOS layout).  Same result as astropy for
    standard files; None (astropy decides) for a file that does not start with
    ``SIMPLE = T``, a malformed card or a truncated header or data unit.
    """
    layouts = []
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            pos = 0
            while pos < size:
                cards: dict = {}
                ended = False
                while not ended:
                    block = f.read(_BLOCK)
                    if len(block) < _BLOCK:
                        return None
                    pos += _BLOCK
                    for i in range(0, _BLOCK, 80):
                        name = block[i:i + 8].rstrip()
                        if name == b"END":
                            ended = True
                            break
                        if block[i + 8:i + 10] == b"= " and (name in _LAYOUT_KEYS or name.startswith(b"NAXIS")):
                            cards[name.decode()] = _card_value(block[i + 10:i + 80])
                first = not layouts
                if first and cards.get("SIMPLE") is not True:
                    return None
                naxis = cards["NAXIS"]
                dims = [cards[f"NAXIS{k}"] for k in range(1, naxis + 1)]
                groups = bool(cards.get("GROUPS", False))
                count = 0
                if naxis:
                    count = math.prod(dims[1:] if groups and dims[0] == 0 else dims)
                nbytes = abs(cards["BITPIX"]) // 8 * cards.get("GCOUNT", 1) * (cards.get("PCOUNT", 0) + count)
                image = first or cards.get("XTENSION") == "IMAGE"
                if image and naxis == 2 and cards["BITPIX"] in _BITPIX_DTYPES and not groups:
                    blank = cards.get("BLANK") if cards["BITPIX"] > 0 else None
                    layouts.append(_ImageLayout(offset=pos, shape=(int(dims[1]), int(dims[0])),
                                                dtype=_BITPIX_DTYPES[cards["BITPIX"]],
                                                bscale=float(cards.get("BSCALE", 1.0)),
                                                bzero=float(cards.get("BZERO", 0.0)),
                                                blank=None if blank is None else int(blank)))
                else:
                    layouts.append(None)
                pos += -(-nbytes // _BLOCK) * _BLOCK
                if pos > size:
                    return None
                f.seek(pos)
    except (OSError, KeyError, ValueError, TypeError):
        return None
    return layouts


def _astropy_layouts(path: str, what: str) -> list:
    """:func:`_hdu_layouts` through astropy (any file astropy reads)."""
    layouts = []
    with open_fits(path, what, raw_images=True) as hdul:
        try:
            hdul.readall()
        except (OSError, ValueError) as exc:
            raise DataError(f"cannot read {what} {path}: {exc}") from exc
        for index, hdu in enumerate(hdul):
            header = hdu.header
            plain = type(hdu) in (fits.PrimaryHDU, fits.ImageHDU) and header.get("NAXIS") == 2 \
                and header.get("BITPIX") in _BITPIX_DTYPES and not header.get("GROUPS", False)
            if not plain:
                layouts.append(None)
                continue
            blank = header.get("BLANK") if header["BITPIX"] > 0 else None
            # the HDU's own fileinfo(): HDUList.fileinfo(index) re-serialises every header of the
            # file to check for resizing (O(n) per call: 35 s for a 1,000-extension file)
            layouts.append(_ImageLayout(offset=int(hdu.fileinfo()["datLoc"]),
                                        shape=(int(header["NAXIS2"]), int(header["NAXIS1"])),
                                        dtype=_BITPIX_DTYPES[header["BITPIX"]],
                                        bscale=float(header.get("BSCALE", 1.0)), bzero=float(header.get("BZERO", 0.0)),
                                        blank=None if blank is None else int(blank)))
    return layouts


def read_pixels(path: str | os.PathLike, index: int, what: str) -> np.ndarray:
    """HDU ``index`` of a FITS file as a new float64 array (BLANK -> NaN, BSCALE/BZERO applied).

    Plain images are read straight from their byte offset (:func:`_hdu_layouts`);
    anything else (e.g. tile-compressed images) goes through astropy.
    """
    layouts = _hdu_layouts(path, what)
    if not 0 <= index < len(layouts):
        raise DataError(f"{os.fspath(path)} has no HDU {index}: it has {len(layouts)} HDUs "
                        f"(0..{len(layouts) - 1})")
    layout = layouts[index]
    if layout is None:
        with open_fits(path, what, raw_images=True) as hdul:
            return stamp_from_hdul(hdul, index, path)
    count = layout.shape[0] * layout.shape[1]
    with open(path, "rb") as f:
        f.seek(layout.offset)
        data = np.fromfile(f, dtype=layout.dtype, count=count)
    if data.size != count:
        raise DataError(f"{os.fspath(path)} HDU {index} is truncated: {data.size} of {count} pixels")
    return _physical_values(data.reshape(layout.shape), layout.blank, layout.bscale, layout.bzero)
