"""The :class:`Catalog` (metadata plus where each galaxy's pixels are), :class:`Galaxy`, and the reader of
GalSim RealGalaxyCatalog FITS files.

A :class:`Catalog` holds only the per-galaxy metadata table and *where* each
galaxy's pixels live (file, HDU).  Pixels are read on demand by
:meth:`Catalog.galaxy` (or :meth:`Catalog.read_batch`), so a Dask worker can be
handed a small, cheaply pickled catalogue (a :meth:`Catalog.subset` of the
batch) and read only its own galaxies.  No open file handles are kept.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import pathlib
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from ..errors import DataError, InputError
from ..stamps import validate_image
from .bundled import COSMOS_PIXEL_SCALE
from .fits_headers import fits_hdu, open_fits, read_pixels
from .fits_tables import match_column, read_column, read_table, table_column_formats
from .parametric import companion_by_ident, fits_companion
from .stamp_files import checked_psf, read_stamp

# float metadata columns of every Catalog.table (NaN when a catalogue lacks them; weight 1.0)
FLOAT_COLUMNS = ("ra", "dec", "mag", "weight", "pixel_scale", "noise_mean", "noise_variance",
                  "stamp_flux", "r_half")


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
            names += [c for c in table_column_formats(path) if c not in names]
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
                column = match_column(name, table_column_formats(path))
                if column is None or mine.size == 0:
                    found = found or column is not None
                    continue
                found = True
                values = read_column(path, column)
                if values.dtype.kind not in "fiu" or values.ndim != 1:
                    raise DataError(f"catalogue column {column!r} of {path} is not a numeric column with one "
                                    f"value per galaxy (FITS format {table_column_formats(path)[column]})")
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

        A file's headers are parsed once per process (:mod:`~shera_dask.catalog.fits_headers`, about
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
                    stamps[(kind, f, h)] = read_pixels(self._files[f], h, what)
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
        return checked_psf(read_stamp(path, hdu), self._name(j))

    def stamp_shapes(self) -> np.ndarray:
        """(ny, nx) of every galaxy image, int64 shape (n, 2), from the FITS headers (no pixels read)."""
        shapes = np.zeros((len(self), 2), dtype=np.int64)
        for f in np.unique(self._location["gal_file"]):
            rows = np.flatnonzero(self._location["gal_file"] == f)
            with open_fits(self._files[f], "image file") as hdul:
                for j in rows:
                    header = fits_hdu(hdul, int(self._location["gal_hdu"][j]), self._files[f]).header
                    shapes[j] = header.get("NAXIS2", 0), header.get("NAXIS1", 0)
        return shapes

    def _make_galaxy(self, j: int, image: np.ndarray, psf_raw: np.ndarray) -> Galaxy:
        name = self._name(j)
        image = validate_image(image, f"{name} image")
        psf, psf_sum = checked_psf(psf_raw, name)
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


def concat_catalogs(catalogs: Sequence[Catalog]) -> Catalog:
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


_REQUIRED = ("IDENT", "GAL_FILENAME", "PSF_FILENAME", "GAL_HDU", "PSF_HDU")


def read_real_galaxy_catalog(path: str | os.PathLike, *, source: str | None = None,
                             rows: Sequence[int] | None = None,
                             fits_file: str | os.PathLike | None = None) -> Catalog:
    """A GalSim RealGalaxyCatalog FITS file; image/PSF file names are relative to its folder.

    ``r_half`` and ``sersic_n`` come from the parametric-fits companion (GalSim's naming:
    ``<name>_fits.fits`` beside it), then from ``fits_file``, matched by IDENT (the first
    file with a value for a galaxy wins); ``sersic_n`` is a table column only when one of
    them has Sérsic fits (``sersicfit`` and ``viable_sersic``)."""
    path = pathlib.Path(path).resolve()
    cols = read_table(path)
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
    for candidate in (fits_companion(path), fits_file):
        if candidate is not None and pathlib.Path(candidate).is_file():
            companions.append(os.fspath(pathlib.Path(candidate).resolve()))
            for key, values in companion_by_ident(candidate).items():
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
