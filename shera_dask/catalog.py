"""Galaxy catalogues: GalSim RealGalaxyCatalog FITS files, SHERA per-galaxy files, bundled samples.

A :class:`Catalog` holds only the per-galaxy metadata table and *where* each
galaxy's pixels live (file, HDU).  Pixels are read on demand by
:meth:`Catalog.galaxy` (or :meth:`Catalog.read_batch`), so a Dask worker can be
handed a small, cheaply pickled catalogue (a :meth:`Catalog.subset` of the
batch) and read only its own galaxies.  No open file handles are kept.

Bundled samples (package data in ``shera_dask/data``, see its README):

==============  ==========================================================================
name            what
==============  ==========================================================================
``bundled``     every bundled real galaxy with pixels: the four pieces below, in this order
``cosmos26``    100 COSMOS galaxies, F814W 20.2-26 (``real_galaxy_catalog_26_extension_example``)
``test100533``  the bright COSMOS galaxy 100533 (``test_catalog.fits`` entry 0 only; entry 1
                is an analytic Gaussian test case and is not a real galaxy)
``aegis``       5 AEGIS galaxies in the same layout
``shera147246`` COSMOS galaxy 147246 exactly as the original IDL SHERA read it
                (543x543 ``_masknoise`` stamp and its 101x101 COSMOS PSF)
``cosmos23.5``  100 bright COSMOS galaxies whose *images are not bundled*: its PSFs
                (:meth:`Catalog.psf`) and metadata are usable, :meth:`Catalog.galaxy`
                raises :class:`~shera_dask.errors.DataError`
==============  ==========================================================================

Galaxy identifiers.  The combined ``bundled`` sample keeps every galaxy's
native catalogue IDENT (COSMOS and AEGIS numbering): they are unique across
the four pieces, and combining catalogues checks this and raises
:class:`~shera_dask.errors.DataError` naming the duplicates if a future piece
collides.  ``table["source"]`` says which piece (survey) a galaxy came from.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import importlib.resources
import math
import os
import pathlib
import re
import warnings
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from .errors import DataError, InputError
from .stamps import normalised_psf, validate_image

__all__ = [
    "BUNDLED_SAMPLES",
    "Catalog",
    "Galaxy",
    "PSFNormalisationWarning",
    "bundled_path",
    "cosmos_noise_correlation",
    "open_catalog",
    "parametric_fits",
    "parse_path_hdu",
    "read_shera_galaxy",
    "read_stamp",
]

#: relative tolerance on a PSF stamp's sum beyond which renormalising it warns
PSF_SUM_TOLERANCE = 0.05

#: COSMOS ACS/WFC drizzled pixel scale (arcsec/pixel)
COSMOS_PIXEL_SCALE = 0.03

#: SDSS pixel scale (arcsec/pixel) and soft bias (counts/pixel) of SHERA's ``.sdsspsf.fits`` files
SDSS_PIXEL_SCALE = 0.396
SDSS_SOFT_BIAS = 1000.0

# The pieces of the bundled sample: catalogue file (inside shera_dask/data), the rows
# to keep (None = all) and a fall-back parametric-fits file for r_half and sersic_n.
_RGC_PIECES: dict[str, tuple[str, list[int] | None, str | None]] = {
    "cosmos26": ("cosmos/real_galaxy_catalog_26_extension_example.fits", None, None),
    # same galaxy as row 2 of the bright 23.5 sample, whose fits give its flux_radius and Sersic n
    "test100533": ("cosmos/test_catalog.fits", [0], "cosmos/real_galaxy_catalog_23.5_example_fits.fits"),
    "aegis": ("cosmos/AEGIS_F814w_catalog.fits", None, None),
    "cosmos23.5": ("cosmos/real_galaxy_catalog_23.5_example.fits", None, None),
}
_SHERA_PIECES = {"shera147246": "shera/147246.0_150.416558_1.998697"}

#: names accepted by :func:`open_catalog` besides a path
BUNDLED_SAMPLES = ("bundled", "cosmos26", "test100533", "aegis", "shera147246", "cosmos23.5")
#: bundled samples without images (metadata, PSFs and fits only): nothing to simulate
METADATA_ONLY_SAMPLES = ("cosmos23.5",)
#: other spellings accepted by :func:`open_catalog` (names used in docs/interfaces.md)
_ALIASES = {"test": "test100533", "cosmos23.5-psf": "cosmos23.5"}
#: the pieces that make up ``"bundled"`` (real galaxies whose pixels are bundled)
_BUNDLED_ORDER = ("cosmos26", "test100533", "aegis", "shera147246")

# float metadata columns of every Catalog.table (NaN when a catalogue lacks them; weight 1.0)
_FLOAT_COLUMNS = ("ra", "dec", "mag", "weight", "pixel_scale", "noise_mean", "noise_variance",
                  "stamp_flux", "r_half")


class PSFNormalisationWarning(UserWarning):
    """A PSF stamp's sum was more than :data:`PSF_SUM_TOLERANCE` away from 1 (it was renormalised)."""


@dataclasses.dataclass
class Galaxy:
    """One galaxy's pixels and metadata.

    Attributes
    ----------
    ident : int
        Catalogue IDENT.
    image : ndarray, float64, shape (ny, nx)
        The high-resolution stamp, counts per pixel (COSMOS: counts/s), sky subtracted.
    psf : ndarray, float64, shape (my, mx)
        Its PSF on the same pixel grid, normalised to sum 1.
    psf_sum : float
        The PSF stamp's sum before normalisation.
    pixel_scale : float
        arcsec/pixel of ``image`` and ``psf``.
    mag : float
        Catalogue magnitude (F814W AB); NaN when unknown.
    weight : float
        Catalogue weight (the paper's w_COSMOS); 1.0 when the catalogue has none.
    noise_variance : float
        Variance per pixel of the stamp's noise (counts^2); NaN when unknown.
    r_half : float
        Half-light radius in pixels of ``image`` (SExtractor FLUX_RADIUS); NaN when unknown.
    meta : dict
        Everything else: ``source``, ``image_file``/``image_hdu``, ``psf_file``/``psf_hdu``,
        ``ra``/``dec`` (deg), ``band``, ``noise_mean``, ``stamp_flux`` and, for SHERA galaxies,
        ``sdss_psf`` (path), ``sdss_psf_scale`` (0.396), ``sdss_psf_bias`` (1000),
        ``shera_outputs`` (paths of IDL SHERA outputs found beside the stamp).
    """

    ident: int
    image: np.ndarray
    psf: np.ndarray
    psf_sum: float
    pixel_scale: float
    mag: float = math.nan
    weight: float = 1.0
    noise_variance: float = math.nan
    r_half: float = math.nan
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)


# --------------------------------------------------------------------------------------
# paths and single stamps


def bundled_path(name: str | os.PathLike = "") -> pathlib.Path:
    """Path of a file (or folder) inside the bundled package data ``shera_dask/data``.

    Parameters
    ----------
    name : str
        Relative path, e.g. ``"cosmos/test_images.fits"``; ``""`` gives the data folder.

    Raises
    ------
    DataError
        If no such file is installed.
    """
    root = importlib.resources.files("shera_dask.data")
    path = pathlib.Path(os.fspath(root.joinpath(os.fspath(name)))) if name else pathlib.Path(os.fspath(root))
    if not path.exists():
        raise DataError(f"bundled data file not found: {name} (looked in {pathlib.Path(os.fspath(root))})")
    return path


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


def _open_fits(path: str | os.PathLike, what: str = "FITS file", *, raw_images: bool = False):
    """Open a FITS file lazily (headers parsed on access, pixels memory-mapped).

    ``raw_images=True`` leaves integer images unscaled (BZERO/BSCALE not applied): astropy
    cannot memory-map scaled data, and :func:`_stamp_from_hdul` applies the scaling itself.
    """
    from astropy.io import fits

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise DataError(f"{what} not found: {path}")
    try:
        return fits.open(path, memmap=True, lazy_load_hdus=True, do_not_scale_image_data=raw_images)
    except OSError as exc:
        raise DataError(f"cannot read {what} {path}: {exc}") from exc


def _hdu(hdul, index: int, path: str | os.PathLike):
    """HDU ``index`` of an open HDUList; only the headers up to it are parsed."""
    try:
        if index < 0:
            raise IndexError
        return hdul[index]
    except IndexError:
        raise DataError(f"{os.fspath(path)} has no HDU {index}: it has {len(hdul)} HDUs "
                        f"(0..{len(hdul) - 1})") from None


def _stamp_from_hdul(hdul, index: int, path, bias: float = 0.0) -> np.ndarray:
    """Pixels of one image HDU as a new float64 array, integer data cast before subtracting ``bias``."""
    hdu = _hdu(hdul, index, path)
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
    from astropy.io import fits

    layouts = []
    with _open_fits(path, what, raw_images=True) as hdul:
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


def _read_pixels(path: str | os.PathLike, index: int, what: str) -> np.ndarray:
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
        with _open_fits(path, what, raw_images=True) as hdul:
            return _stamp_from_hdul(hdul, index, path)
    count = layout.shape[0] * layout.shape[1]
    with open(path, "rb") as f:
        f.seek(layout.offset)
        data = np.fromfile(f, dtype=layout.dtype, count=count)
    if data.size != count:
        raise DataError(f"{os.fspath(path)} HDU {index} is truncated: {data.size} of {count} pixels")
    return _physical_values(data.reshape(layout.shape), layout.blank, layout.bscale, layout.bzero)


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
    with _open_fits(path, raw_images=True) as hdul:
        return _stamp_from_hdul(hdul, hdu, path, bias)


def _normalised_psf(psf: np.ndarray, name: str) -> tuple[np.ndarray, float]:
    """:func:`shera_dask.stamps.normalised_psf`, warning when the sum is far from 1."""
    psf, total = normalised_psf(psf, f"{name} PSF")
    if abs(total - 1.0) > PSF_SUM_TOLERANCE:
        warnings.warn(f"{name}: PSF sums to {total:.4f}, more than {PSF_SUM_TOLERANCE:.0%} from 1; "
                      "renormalised to 1", PSFNormalisationWarning, stacklevel=3)
    return psf, total


# --------------------------------------------------------------------------------------
# the catalogue


def _nice_float(values: np.ndarray) -> np.ndarray:
    """Undo float32 storage of short decimals: 0.029999999329 (float32 0.03) -> 0.03.

    Only applied when every value is exactly a float32 (as in catalogues that stored the
    pixel scale in single precision); other values are returned unchanged.
    """
    values = np.asarray(values, dtype=np.float64)
    as32 = values.astype(np.float32)
    if np.array_equal(as32.astype(np.float64), values, equal_nan=True):
        return np.array([float(str(v)) for v in as32], dtype=np.float64)
    return values


class Catalog:
    """Lazily read galaxy catalogue: metadata table plus the file/HDU of each galaxy's pixels.

    Build one with :func:`open_catalog`.  Cheap to pickle: it stores the table (numpy
    arrays), a tuple of file paths and integer indices into it, never open files.

    Attributes
    ----------
    table : dict[str, ndarray]
        Per-galaxy metadata, each array of length ``len(catalog)``: ``ident`` (int64),
        ``ra``, ``dec`` (deg), ``mag`` (F814W AB), ``band`` (str), ``weight``,
        ``pixel_scale`` (arcsec/pixel), ``noise_mean``, ``noise_variance`` (counts^2 per pixel),
        ``stamp_flux`` (counts), ``r_half`` (pixels of the stamp: catalogue FLUX_RADIUS, NaN
        where unknown), ``source`` (str: bundled piece or catalogue file stem) and, only
        when the catalogue has parametric Sérsic fits (a ``<name>_fits.fits`` companion with
        ``sersicfit`` and ``viable_sersic``, GalSim's layout), ``sersic_n`` (the single-Sérsic
        index, matched by IDENT; NaN where the fit is not viable or the galaxy has none).
        Unknown values are NaN (weight: 1.0).  Any other column of the catalogue's FITS table
        is read on demand by :meth:`column`.
    """

    def __init__(self, table: dict[str, np.ndarray], files: Sequence[str], location: dict[str, np.ndarray],
                 extra: dict[int, dict[str, Any]] | None = None, tables: Sequence[str] = (),
                 companions: Sequence[str] = ()):
        self.table = table
        self._files = tuple(files)
        self._companions = tuple(companions)  # other files the table was read from (parametric fits)
        n = len(table["ident"])
        # gal_file/psf_file index self._files; gal_hdu/psf_hdu are HDU numbers; table_file
        # indexes self._tables (the catalogue FITS file of the row, -1: none) and table_row is
        # the row in it
        location = dict(location)
        location.setdefault("table_file", np.full(n, -1, np.int32))
        location.setdefault("table_row", np.zeros(n, np.int64))
        self._location = location
        self._tables = tuple(tables)
        self._extra = dict(extra or {})  # IDENT -> extra Galaxy.meta entries
        self._columns: dict[str, np.ndarray] = {}  # column() cache, by the name asked for
        for key, column in (*table.items(), *location.items()):
            if len(column) != n:
                raise DataError(f"catalogue column {key!r} has {len(column)} rows, expected {n}")

    # -- basic container protocol
    def __len__(self) -> int:
        return len(self.table["ident"])

    @property
    def ids(self) -> np.ndarray:
        """Catalogue IDENTs, int64, shape (n,)."""
        return self.table["ident"]

    def __iter__(self) -> Iterator[Galaxy]:
        chunk = 64  # open each file once per chunk of galaxies
        for start in range(0, len(self), chunk):
            yield from self.read_batch(range(start, min(start + chunk, len(self))))

    def __repr__(self) -> str:
        sources = ", ".join(dict.fromkeys(self.table["source"].tolist()))
        return f"<Catalog: {len(self)} galaxies from {sources or 'nothing'}>"

    def _index(self, i) -> int:
        n = len(self)
        try:
            j = int(i)
        except (TypeError, ValueError):
            raise InputError(f"galaxy index must be an integer, got {i!r}") from None
        if not -n <= j < n:
            raise InputError(f"galaxy index {j} out of range for a catalogue of {n} galaxies")
        return j % n

    def index_of(self, ident: int) -> int:
        """Row of the galaxy with catalogue IDENT ``ident``."""
        rows = np.flatnonzero(self.ids == int(ident))
        if rows.size == 0:
            raise InputError(f"no galaxy with IDENT {ident} in this catalogue")
        return int(rows[0])

    def subset(self, indices) -> "Catalog":
        """A new catalogue of the rows ``indices`` (int array, boolean mask or slice), in that order."""
        n = len(self)
        if isinstance(indices, slice):
            rows = np.arange(n)[indices]
        else:
            arr = np.asarray(indices)
            if arr.dtype == bool:
                if arr.shape != (n,):
                    raise InputError(f"boolean mask of shape {arr.shape} for a catalogue of {n} galaxies")
                rows = np.flatnonzero(arr)
            else:
                if arr.size and arr.dtype.kind not in "iu":
                    raise InputError(f"indices must be integers or a boolean mask, got dtype {arr.dtype}")
                rows = np.atleast_1d(arr).astype(np.int64)
                if rows.ndim != 1:
                    raise InputError(f"indices must be 1-D, got shape {rows.shape}")
                if rows.size and (rows.min() < -n or rows.max() >= n):
                    raise InputError(f"indices out of range for a catalogue of {n} galaxies: "
                                     f"min {rows.min()}, max {rows.max()}")
                rows = rows % n if n else rows
        table = {k: v[rows] for k, v in self.table.items()}
        loc = {k: v[rows] for k, v in self._location.items()}
        # keep only the files still referenced
        used = np.unique(np.concatenate([loc["gal_file"], loc["psf_file"]])) if rows.size else np.zeros(0, int)
        remap = np.full(len(self._files), -1, dtype=np.int32)
        remap[used] = np.arange(used.size, dtype=np.int32)
        loc["gal_file"] = remap[loc["gal_file"]]
        loc["psf_file"] = remap[loc["psf_file"]]
        files = [self._files[k] for k in used]
        ids = set(table["ident"].tolist())
        extra = {k: v for k, v in self._extra.items() if k in ids}
        return Catalog(table, files, loc, extra, self._tables, self._companions)

    # -- catalogue columns
    def column_names(self) -> list[str]:
        """The names :meth:`column` accepts: the numeric :attr:`table` columns, then every
        column of the catalogue FITS tables (header only; no values are read)."""
        names = [k for k, v in self.table.items() if k != "ident" and np.asarray(v).dtype.kind in "fiu"]
        for path in self._tables:
            names += [c for c in _table_column_formats(path) if c not in names]
        return names

    def column(self, name: str) -> np.ndarray:
        """One numeric per-galaxy column, float64 shape (n,), read on first use.

        ``name`` is a :attr:`table` column (``mag``, ``noise_variance``, ...) or any
        column of the RealGalaxyCatalog FITS table(s) the catalogue was read from,
        matched case-insensitively as FITS column names are (an exact match wins).
        Only that column is read (the table is memory-mapped), once per catalogue
        object.  Rows from a catalogue file without the column (e.g. the SHERA piece
        of ``bundled``) are NaN.

        Raises
        ------
        DataError
            No such column (the message suggests close names), or a column that is not
            numeric with one value per galaxy.
        """
        if name in self._columns:
            return self._columns[name]
        if name in self.table:
            values = np.asarray(self.table[name])
            if values.dtype.kind not in "fiu":
                raise DataError(f"catalogue column {name!r} is not numeric (dtype {values.dtype})")
            out = values.astype(np.float64)
        else:
            out = np.full(len(self), np.nan)
            found = False
            for k, path in enumerate(self._tables):
                mine = np.flatnonzero(self._location["table_file"] == k)
                column = _match_column(name, _table_column_formats(path))
                if column is None or mine.size == 0:
                    found = found or column is not None
                    continue
                found = True
                values = _read_column(path, column)
                if values.dtype.kind not in "fiu" or values.ndim != 1:
                    raise DataError(f"catalogue column {column!r} of {path} is not a numeric column with one "
                                    f"value per galaxy (FITS format {_table_column_formats(path)[column]})")
                out[mine] = values[self._location["table_row"][mine]]
            if not found:
                names = self.column_names()
                lower = list(dict.fromkeys(n.lower() for n in names))  # FITS names: case-insensitive
                close = difflib.get_close_matches(name.lower(), lower, n=3, cutoff=0.6)
                close = [next(n for n in names if n.lower() == c) for c in close]
                hint = (f"did you mean {' or '.join(repr(c) for c in close)}?" if close
                        else f"its columns: {', '.join(names)}")
                raise DataError(f"the catalogue has no column {name!r}; {hint}")
        self._columns[name] = out
        return out

    # -- locations
    def image_location(self, i) -> tuple[pathlib.Path, int]:
        """(file, HDU) of galaxy ``i``'s image."""
        j = self._index(i)
        return pathlib.Path(self._files[self._location["gal_file"][j]]), int(self._location["gal_hdu"][j])

    def input_files(self, rows=None) -> list[pathlib.Path]:
        """Every file the galaxies ``rows`` (default: all) are read from, each once, in a fixed order.

        The catalogue FITS table(s) and their parametric-fits companions, then the
        image and PSF files of those rows in order of first use.
        """
        rows = np.arange(len(self)) if rows is None else np.asarray(rows, np.int64)
        used = np.stack([self._location["gal_file"][rows], self._location["psf_file"][rows]], -1).ravel()
        _, first = np.unique(used, return_index=True)
        names = [*self._tables, *self._companions, *(self._files[k] for k in used[np.sort(first)])]
        return [pathlib.Path(n) for n in dict.fromkeys(names)]

    def psf_location(self, i) -> tuple[pathlib.Path, int]:
        """(file, HDU) of galaxy ``i``'s PSF."""
        j = self._index(i)
        return pathlib.Path(self._files[self._location["psf_file"][j]]), int(self._location["psf_hdu"][j])

    def _name(self, j: int) -> str:
        return f"galaxy {int(self.table['ident'][j])} ({self.table['source'][j]})"

    # -- reading pixels
    def galaxy(self, i) -> Galaxy:
        """Read galaxy ``i`` (row index, not IDENT): image and normalised PSF, as float64.

        Raises
        ------
        DataError
            Image/PSF file or HDU missing.
        InputError
            Non-finite pixels or a PSF summing to <= 0 (the message names the galaxy).
        """
        return self.read_batch([i])[0]

    def read_batch(self, indices) -> list[Galaxy]:
        """Read several galaxies; returns them in the order given.

        A file's headers are parsed once per process (:func:`_hdu_layouts`, about
        0.25 ms per HDU); after that a galaxy costs two direct reads of its pixels.
        """
        rows = [self._index(i) for i in indices]
        stamps: dict[tuple[str, int, int], np.ndarray] = {}
        for j in rows:
            for kind in ("gal", "psf"):
                f = int(self._location[f"{kind}_file"][j])
                h = int(self._location[f"{kind}_hdu"][j])
                if (kind, f, h) not in stamps:
                    what = f"{'image' if kind == 'gal' else 'PSF'} file of {self._name(j)}"
                    stamps[(kind, f, h)] = _read_pixels(self._files[f], h, what)
        out = []
        for j in rows:
            image = stamps[("gal", int(self._location["gal_file"][j]), int(self._location["gal_hdu"][j]))]
            psf_raw = stamps[("psf", int(self._location["psf_file"][j]), int(self._location["psf_hdu"][j]))]
            out.append(self._make_galaxy(j, image.copy(), psf_raw))
        return out

    def psf(self, i) -> tuple[np.ndarray, float]:
        """Only galaxy ``i``'s PSF: (float64 stamp normalised to sum 1, original sum)."""
        j = self._index(i)
        path, hdu = self.psf_location(j)
        return _normalised_psf(read_stamp(path, hdu), self._name(j))

    def stamp_shapes(self) -> np.ndarray:
        """(ny, nx) of every galaxy image, int64 shape (n, 2), from the FITS headers (no pixels read)."""
        shapes = np.zeros((len(self), 2), dtype=np.int64)
        for f in np.unique(self._location["gal_file"]):
            rows = np.flatnonzero(self._location["gal_file"] == f)
            with _open_fits(self._files[f], "image file") as hdul:
                for j in rows:
                    header = _hdu(hdul, int(self._location["gal_hdu"][j]), self._files[f]).header
                    shapes[j] = header.get("NAXIS2", 0), header.get("NAXIS1", 0)
        return shapes

    def _make_galaxy(self, j: int, image: np.ndarray, psf_raw: np.ndarray) -> Galaxy:
        name = self._name(j)
        image = validate_image(image, f"{name} image")
        psf, psf_sum = _normalised_psf(psf_raw, name)
        t = self.table
        gal_path, gal_hdu = self.image_location(j)
        psf_path, psf_hdu = self.psf_location(j)
        ident = int(t["ident"][j])
        meta = {
            "source": str(t["source"][j]),
            "image_file": str(gal_path), "image_hdu": gal_hdu,
            "psf_file": str(psf_path), "psf_hdu": psf_hdu,
            "ra": float(t["ra"][j]), "dec": float(t["dec"][j]), "band": str(t["band"][j]),
            "noise_mean": float(t["noise_mean"][j]), "stamp_flux": float(t["stamp_flux"][j]),
        }
        meta.update(self._extra.get(ident, {}))
        return Galaxy(ident=ident, image=image, psf=psf, psf_sum=psf_sum,
                      pixel_scale=float(t["pixel_scale"][j]), mag=float(t["mag"][j]),
                      weight=float(t["weight"][j]), noise_variance=float(t["noise_variance"][j]),
                      r_half=float(t["r_half"][j]), meta=meta)


def _concat(catalogs: Sequence[Catalog]) -> Catalog:
    """Join catalogues; IDENTs must stay unique (DataError naming the duplicates otherwise)."""
    ids = np.concatenate([c.ids for c in catalogs])
    unique, counts = np.unique(ids, return_counts=True)
    if (counts > 1).any():
        dup = unique[counts > 1]
        raise DataError(f"duplicate galaxy IDENTs when combining catalogues: {dup[:10].tolist()}"
                        f"{' ...' if dup.size > 10 else ''}")
    files: list[str] = []
    tables: list[str] = []
    companions: list[str] = []
    loc: dict[str, list[np.ndarray]] = {k: [] for k in ("gal_file", "gal_hdu", "psf_file", "psf_hdu",
                                                         "table_file", "table_row")}
    extra: dict[int, dict] = {}
    for c in catalogs:
        offset, table_offset = len(files), len(tables)
        files.extend(c._files)
        tables.extend(c._tables)
        companions.extend(c._companions)
        for k in loc:
            v = c._location[k]
            if k == "table_file":
                v = np.where(v >= 0, v + table_offset, -1)
            elif k.endswith("_file"):
                v = v + offset
            loc[k].append(v)
        extra.update(c._extra)
    # a column only some pieces have (sersic_n: parametric fits) is NaN in the others
    keys = list(dict.fromkeys(k for c in catalogs for k in c.table))
    table = {}
    for k in keys:
        table[k] = np.concatenate([c.table[k] if k in c.table else np.full(len(c), np.nan) for c in catalogs])
    return Catalog(table, files, {k: np.concatenate(v).astype(np.int32 if k.endswith("_file") else np.int64)
                                  for k, v in loc.items()}, extra, tables, companions)


# --------------------------------------------------------------------------------------
# readers


def _read_table(path: str | os.PathLike, what: str = "catalogue") -> dict[str, np.ndarray]:
    """A FITS binary table (HDU 1) as a dict of plain numpy arrays (original column names)."""
    with _open_fits(path, what) as hdul:
        hdu = _hdu(hdul, 1, path)
        if not hasattr(hdu, "columns"):
            raise DataError(f"{os.fspath(path)} HDU 1 is not a binary table")
        data = hdu.data
        out = {}
        for name in hdu.columns.names:
            col = np.array(data[name])
            if col.dtype.kind in "SU":
                # plain str array only as wide as its longest entry (keeps pickles small)
                col = np.array([str(v).strip() for v in col.tolist()] or [""])[: len(col)]
            elif col.dtype.kind in "iuf":
                col = col.astype(col.dtype.newbyteorder("="))
            out[name] = col
    return out


@functools.lru_cache(maxsize=16)
def _table_column_formats_cached(path: str, mtime_ns: int) -> dict[str, str]:
    with _open_fits(path, "catalogue") as hdul:
        hdu = _hdu(hdul, 1, path)
        if not hasattr(hdu, "columns"):
            raise DataError(f"{path} HDU 1 is not a binary table")
        return {c.name: str(c.format) for c in hdu.columns}


def _table_column_formats(path: str) -> dict[str, str]:
    """Column name -> FITS format (TFORM) of a catalogue's table, from its header only."""
    try:
        mtime = os.stat(path).st_mtime_ns
    except OSError:
        mtime = 0
    return _table_column_formats_cached(os.fspath(path), mtime)


def _match_column(name: str, columns) -> str | None:
    """The column called ``name``: an exact match, else the first case-insensitive one; None if none."""
    if name in columns:
        return name
    return next((c for c in columns if c.lower() == name.lower()), None)


def _read_column(path: str, name: str) -> np.ndarray:
    """One column of a catalogue's table (memory-mapped: only its bytes are read), native byte order."""
    with _open_fits(path, "catalogue") as hdul:
        values = np.array(hdul[1].data.field(name))
    return values.astype(values.dtype.newbyteorder("=")) if values.dtype.kind in "iuf" else values


def _sersic_index(cols: dict[str, np.ndarray]) -> np.ndarray | None:
    """Sérsic index of each row of a parametric-fits table (lower-case column names): ``sersicfit[:, 2]``
    where ``viable_sersic`` is 1, NaN elsewhere; None when the table lacks either column."""
    if "sersicfit" not in cols or "viable_sersic" not in cols:
        return None
    fit = np.asarray(cols["sersicfit"], dtype=np.float64)
    return np.where(np.asarray(cols["viable_sersic"]).astype(bool), fit[:, 2], np.nan)


def _companion_by_ident(fits_path: str | os.PathLike) -> dict[str, dict[int, float]]:
    """The per-galaxy values a parametric-fits table gives, by IDENT: ``"r_half"`` (its
    ``flux_radius``) and ``"sersic_n"`` (:func:`_sersic_index`), each only when the table has them."""
    cols = {name.lower(): v for name, v in _read_table(fits_path, "parametric-fits catalogue").items()}
    if "ident" not in cols:
        return {}
    ident = cols["ident"].astype(np.int64).tolist()
    out = {}
    if "flux_radius" in cols:
        out["r_half"] = dict(zip(ident, cols["flux_radius"].astype(np.float64).tolist()))
    sersic_n = _sersic_index(cols)
    if sersic_n is not None:
        out["sersic_n"] = dict(zip(ident, sersic_n.tolist()))
    return out


def _fits_companion(path: pathlib.Path) -> pathlib.Path:
    """GalSim's naming rule: ``cat.fits`` -> ``cat_fits.fits``."""
    name = path.name
    k = name.find(".fits")
    return path.with_name(name[:k] + "_fits" + name[k:]) if k >= 0 else path.with_name(name + "_fits")


_REQUIRED = ("IDENT", "GAL_FILENAME", "PSF_FILENAME", "GAL_HDU", "PSF_HDU")


def _read_real_galaxy_catalog(path: str | os.PathLike, *, source: str | None = None,
                              rows: Sequence[int] | None = None,
                              fits_file: str | os.PathLike | None = None) -> Catalog:
    """A GalSim RealGalaxyCatalog FITS file; image/PSF file names are relative to its folder.

    ``r_half`` and ``sersic_n`` come from the parametric-fits companion (GalSim's naming:
    ``<name>_fits.fits`` beside it), then from ``fits_file``, matched by IDENT (the first
    file with a value for a galaxy wins); ``sersic_n`` is a table column only when one of
    them has Sérsic fits (``sersicfit`` and ``viable_sersic``)."""
    path = pathlib.Path(path).resolve()
    cols = _read_table(path)
    missing = [c for c in _REQUIRED if c not in cols]
    if missing:
        raise DataError(f"{path} is not a RealGalaxyCatalog: missing columns {', '.join(missing)}")
    n = len(cols["IDENT"])
    sel = np.arange(n) if rows is None else np.asarray(rows, dtype=np.int64)
    if sel.size and (sel.min() < 0 or sel.max() >= n):
        raise DataError(f"{path} has {n} rows; rows {list(sel)} requested")

    def col(name, fill=math.nan, dtype=np.float64):
        return cols[name][sel].astype(dtype) if name in cols else np.full(sel.size, fill, dtype=dtype)

    by_ident: dict[str, dict[int, float]] = {"r_half": {}}
    companions = []
    for candidate in (_fits_companion(path), fits_file):
        if candidate is not None and pathlib.Path(candidate).is_file():
            companions.append(os.fspath(pathlib.Path(candidate).resolve()))
            for key, values in _companion_by_ident(candidate).items():
                known = by_ident.setdefault(key, {})
                for k, v in values.items():
                    known.setdefault(k, v)
    ident = cols["IDENT"][sel].astype(np.int64)
    table = {
        "ident": ident,
        "ra": col("RA"), "dec": col("DEC"), "mag": col("MAG"),
        "band": cols["BAND"][sel] if "BAND" in cols else np.full(sel.size, "", dtype="<U8"),
        "weight": col("WEIGHT", 1.0),
        "pixel_scale": _nice_float(col("PIXEL_SCALE", COSMOS_PIXEL_SCALE)),
        "noise_mean": col("NOISE_MEAN"), "noise_variance": col("NOISE_VARIANCE"),
        "stamp_flux": col("stamp_flux"),
        **{key: np.array([known.get(int(i), math.nan) for i in ident], dtype=np.float64)
           for key, known in by_ident.items()},
        "source": np.array([source or path.name.split(".fits")[0]] * sel.size, dtype=str),
    }
    files: list[str] = []
    index: dict[str, int] = {}

    def file_index(name: str) -> int:
        full = os.fspath(path.parent / name)
        if full not in index:
            index[full] = len(files)
            files.append(full)
        return index[full]

    location = {
        "gal_file": np.array([file_index(f) for f in cols["GAL_FILENAME"][sel]], dtype=np.int32),
        "gal_hdu": cols["GAL_HDU"][sel].astype(np.int64),
        "psf_file": np.array([file_index(f) for f in cols["PSF_FILENAME"][sel]], dtype=np.int32),
        "psf_hdu": cols["PSF_HDU"][sel].astype(np.int64),
        "table_file": np.zeros(sel.size, np.int32), "table_row": sel.astype(np.int64),
    }
    return Catalog(table, files, location, tables=[os.fspath(path)], companions=companions)


_SHERA_STEM = re.compile(r"(?P<ident>\d+)(?:\.\d*)?_(?P<ra>[-+\d.]+)_(?P<dec>[-+\d.]+)$")


def _shera_stem(stem_or_dir: str | os.PathLike) -> pathlib.Path:
    """Resolve a SHERA galaxy stem (``<dir>/<ident>.0_<ra>_<dec>``) from a stem, a file of it or its folder."""
    p = pathlib.Path(stem_or_dir)
    if p.is_dir():
        stamps = sorted(p.glob("*_masknoise.fits"))
        if len(stamps) != 1:
            raise DataError(f"{p}: expected exactly one *_masknoise.fits SHERA galaxy stamp, found {len(stamps)}")
        p = stamps[0]
    name = p.name
    for suffix in ("_masknoise.fits", ".sdsspsf.fits", ".psf.fits"):
        if name.endswith(suffix):
            return p.with_name(name[: -len(suffix)])
    return p


def _shera_catalog(stems: Sequence[str | os.PathLike], *, source: str | None = None,
                   pixel_scale: float = COSMOS_PIXEL_SCALE) -> Catalog:
    stems = [_shera_stem(s).resolve() for s in stems]
    n = len(stems)
    table = {k: np.full(n, math.nan) for k in _FLOAT_COLUMNS}
    table["weight"][:] = 1.0
    table["pixel_scale"][:] = pixel_scale
    idents, sources, files, extra = [], [], [], {}
    for k, stem in enumerate(stems):
        match = _SHERA_STEM.match(stem.name)
        if not match:
            raise DataError(f"{stem}: SHERA file stem must look like <IDENT>.0_<RA>_<DEC>")
        ident = int(match["ident"])
        idents.append(ident)
        table["ra"][k], table["dec"][k] = float(match["ra"]), float(match["dec"])
        sources.append(source or "shera")
        files += [f"{stem}_masknoise.fits", f"{stem}.psf.fits"]
        sdss = pathlib.Path(f"{stem}.sdsspsf.fits")
        outputs = sorted(str(p) for p in stem.parent.glob(stem.name + ".g1_*.fits"))
        extra[ident] = {
            "sdss_psf": str(sdss) if sdss.is_file() else None,
            "sdss_psf_scale": SDSS_PIXEL_SCALE,
            "sdss_psf_bias": SDSS_SOFT_BIAS,
            "shera_outputs": outputs,
            # the IDL outputs carry a soft bias of 1000 counts/pixel on a total flux of 1000
            "shera_output_bias": 1000.0,
        }
    table["ident"] = np.array(idents, dtype=np.int64)
    table["band"] = np.full(n, "F814W")
    table["source"] = np.array(sources, dtype=str)
    location = {
        "gal_file": np.arange(0, 2 * n, 2, dtype=np.int32), "gal_hdu": np.zeros(n, np.int64),
        "psf_file": np.arange(1, 2 * n, 2, dtype=np.int32), "psf_hdu": np.zeros(n, np.int64),
    }
    table = {k: table[k] for k in ("ident", "ra", "dec", "mag", "band", "weight", "pixel_scale",
                                   "noise_mean", "noise_variance", "stamp_flux", "r_half", "source")}
    return Catalog(table, files, location, extra)


def read_shera_galaxy(stem_or_dir: str | os.PathLike, *, pixel_scale: float = COSMOS_PIXEL_SCALE) -> Galaxy:
    """Read one galaxy in the original IDL SHERA per-galaxy layout.

    Parameters
    ----------
    stem_or_dir : path-like
        The common stem ``<dir>/<IDENT>.0_<RA>_<DEC>`` of ``<stem>_masknoise.fits`` (the cleaned
        COSMOS stamp), ``<stem>.psf.fits`` (its COSMOS PSF) and ``<stem>.sdsspsf.fits`` (the SDSS
        PSF, soft bias 1000, 0.396"/pixel); or one of those files; or a folder holding one galaxy.
    pixel_scale : float
        arcsec/pixel of the COSMOS stamp and PSF.

    Returns
    -------
    Galaxy
        ``mag``, ``noise_variance`` and ``r_half`` are NaN (SHERA's files do not record them);
        ``meta`` holds the SDSS PSF's path, scale and bias and any IDL outputs found beside it.
    """
    return _shera_catalog([stem_or_dir], pixel_scale=pixel_scale).galaxy(0)


def _bundled_piece(name: str) -> Catalog:
    if name in _RGC_PIECES:
        rel, rows, fallback = _RGC_PIECES[name]
        return _read_real_galaxy_catalog(bundled_path(rel), source=name, rows=rows,
                                         fits_file=bundled_path(fallback) if fallback else None)
    if name in _SHERA_PIECES:
        stem = bundled_path(_SHERA_PIECES[name] + "_masknoise.fits")
        return _shera_catalog([stem], source=name)
    raise AssertionError(name)  # pragma: no cover


def open_catalog(source: str | os.PathLike = "bundled", *, indices=None) -> Catalog:
    """Open a galaxy catalogue (metadata only; pixels are read by :meth:`Catalog.galaxy`).

    Parameters
    ----------
    source : str or path-like
        A bundled sample name (see :data:`BUNDLED_SAMPLES` and the module docstring), the path
        of a GalSim RealGalaxyCatalog FITS file (GAL_FILENAME / PSF_FILENAME resolved relative
        to its folder; ``r_half`` from a ``<name>_fits.fits`` companion's ``flux_radius`` and
        ``sersic_n`` from its single-Sérsic fit when present, matched by IDENT), or a SHERA per-galaxy file, stem or folder (every ``*_masknoise.fits`` in it).
    indices : int array, boolean mask or slice, optional
        Keep only these rows (see :meth:`Catalog.subset`).

    Raises
    ------
    DataError
        Unknown name / missing file (named in the message), or a malformed catalogue.
    """
    key = os.fspath(source)
    key = _ALIASES.get(key, key)
    if key == "bundled":
        catalog = _concat([_bundled_piece(name) for name in _BUNDLED_ORDER])
    elif key in BUNDLED_SAMPLES:
        catalog = _bundled_piece(key)
    else:
        path = pathlib.Path(key)
        if path.is_dir():
            stamps = sorted(path.glob("*_masknoise.fits"))
            if not stamps:
                raise DataError(f"{path}: folder holds no SHERA *_masknoise.fits stamps")
            catalog = _shera_catalog(stamps, source=path.name)
        elif path.name.endswith("_masknoise.fits") or (not path.exists() and
                                                       pathlib.Path(f"{key}_masknoise.fits").is_file()):
            catalog = _shera_catalog([path], source="shera")
        elif path.is_file():
            catalog = _read_real_galaxy_catalog(path)
        else:
            raise DataError(f"catalogue not found: {key!r} is neither a bundled sample "
                            f"({', '.join(BUNDLED_SAMPLES)}) nor an existing file")
    return catalog if indices is None else catalog.subset(indices)


# --------------------------------------------------------------------------------------
# auxiliary bundled data


def cosmos_noise_correlation() -> tuple[np.ndarray, float]:
    """The measured 2-D correlation function of COSMOS F814W noise (unrotated frame).

    Returns
    -------
    cf : ndarray, float64, shape (81, 81)
        ``cf[dy + 40, dx + 40]`` = <n(x) n(x + d)> in (counts/s)^2, for lags ``d`` in COSMOS
        pixels; the zero lag (the variance) is the centre pixel, index 40.  (The file's own
        header says scale 1.0: GalSim's convention of lags in pixels.)
    pixel_scale : float
        0.03 arcsec, the COSMOS pixel the lags are counted in.
    """
    return read_stamp(bundled_path("cosmos/acs_I_unrot_sci_20_cf.fits")), COSMOS_PIXEL_SCALE


_FITS_SOURCES = {"cosmos23.5": "cosmos/real_galaxy_catalog_23.5_example_fits.fits",
                 "cosmos26": "cosmos/real_galaxy_catalog_26_extension_example_fits.fits"}


def parametric_fits(source: str | os.PathLike = "cosmos23.5") -> dict[str, np.ndarray]:
    """Parametric (Sérsic and bulge+disk) fits of COSMOS galaxies, as a dict of numpy arrays.

    Parameters
    ----------
    source : str or path-like
        ``"cosmos23.5"`` (the bright 100: full fits), ``"cosmos26"`` (only ``flux_radius``,
        HSC magnitudes and photo-z) or the path of a ``*_fits.fits`` file.

    Returns
    -------
    dict
        Every column of the file, keyed by its name in lower case (``ident`` int64), rows in
        file order (the same order as the matching RealGalaxyCatalog).  For the COSMOS fit
        files (Lackner & Gunn 2012 fits, as used by GalSim's ``COSMOSCatalog``):

        ``mag_auto``      SExtractor F814W magnitude.
        ``flux_radius``   SExtractor half-light radius, pixels (0.03").
        ``zphot``         photometric redshift.
        ``sersicfit``     (n, 8) single-Sérsic fit: [0] surface brightness at the half-light
                          radius, [1] half-light radius along the major axis (pixels, 0.03"),
                          [2] Sérsic index n, [3] axis ratio q = b/a, [4] boxiness (always 0:
                          elliptical isophotes), [5] x0, [6] y0 (centre, pixels), [7] position
                          angle phi (radians, 0 = major axis along the image x axis).
        ``bulgefit``      (n, 16) two-component fit: [0:8] the disk (n fixed to 1), [8:16] the
                          bulge (n fixed to 4), each with the same 8 parameters as ``sersicfit``.
        ``fit_status``    (n, 5) fit-status codes; [0] bulge+disk, [4] Sérsic; 1..4 = success.
        ``fit_mad_s``, ``fit_mad_b``  median absolute deviation of the Sérsic / bulge+disk residuals.
        ``fit_dvc_btt``   bulge-to-total flux ratio of the bulge+disk fit.
        ``use_bulgefit``  1 where the bulge+disk model is preferred over the single Sérsic.
        ``viable_sersic`` 1 where the single-Sérsic fit is usable.
        ``hlr``           (n, 3) half-light radii in arcsec, circularised (sqrt(q) x major-axis
                          radius): [0] Sérsic, [1] bulge, [2] disk ([1], [2] are 0 where
                          ``use_bulgefit`` is 0).
        ``flux``          (n, 4) total fluxes (sum-of-pixels units of the stamps, counts/s):
                          [0] Sérsic, [1] bulge, [2] disk, [3] bulge + disk (0 where unused).

        Convenience columns derived from those (NaN where the fit is absent): ``sersic_n``,
        ``sersic_q``, ``sersic_beta`` (rad), ``sersic_hlr`` (arcsec), ``sersic_flux``;
        ``bulge_q``, ``bulge_beta``, ``bulge_hlr``, ``bulge_flux``, ``disk_q``, ``disk_beta``,
        ``disk_hlr``, ``disk_flux``.  A GalSim-equivalent profile is
        ``Sersic(n, half_light_radius=hlr, flux=flux).shear(q=q, beta=beta)``.
    """
    key = os.fspath(source)
    path = bundled_path(_FITS_SOURCES[key]) if key in _FITS_SOURCES else pathlib.Path(key)
    cols = {name.lower(): value for name, value in _read_table(path, "parametric-fits catalogue").items()}
    if "ident" in cols:
        cols["ident"] = cols["ident"].astype(np.int64)
    if "sersicfit" in cols and "hlr" in cols and "flux" in cols:
        s, b, hlr, flux = cols["sersicfit"], cols["bulgefit"], cols["hlr"], cols["flux"]
        use_b = cols["use_bulgefit"].astype(bool)
        ok_s = cols["viable_sersic"].astype(bool)
        cols.update(
            sersic_n=_sersic_index(cols), sersic_q=np.where(ok_s, s[:, 3], np.nan),
            sersic_beta=np.where(ok_s, s[:, 7], np.nan), sersic_hlr=np.where(ok_s, hlr[:, 0], np.nan),
            sersic_flux=np.where(ok_s, flux[:, 0], np.nan),
            disk_q=np.where(use_b, b[:, 3], np.nan), disk_beta=np.where(use_b, b[:, 7], np.nan),
            disk_hlr=np.where(use_b, hlr[:, 2], np.nan), disk_flux=np.where(use_b, flux[:, 2], np.nan),
            bulge_q=np.where(use_b, b[:, 11], np.nan), bulge_beta=np.where(use_b, b[:, 15], np.nan),
            bulge_hlr=np.where(use_b, hlr[:, 1], np.nan), bulge_flux=np.where(use_b, flux[:, 1], np.nan),
        )
    return cols
