"""FITS binary tables (HDU 1 of a catalogue): whole tables, column formats, single columns."""

from __future__ import annotations

import functools
import os

import numpy as np

from ..errors import DataError
from .fits_headers import fits_hdu, open_fits


def read_table(path: str | os.PathLike, what: str = "catalogue") -> dict[str, np.ndarray]:
    """A FITS binary table (HDU 1) as a dict of plain numpy arrays (original column names)."""
    with open_fits(path, what) as hdul:
        hdu = fits_hdu(hdul, 1, path)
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
    with open_fits(path, "catalogue") as hdul:
        hdu = fits_hdu(hdul, 1, path)
        if not hasattr(hdu, "columns"):
            raise DataError(f"{path} HDU 1 is not a binary table")
        return {c.name: str(c.format) for c in hdu.columns}


def table_column_formats(path: str) -> dict[str, str]:
    """Column name -> FITS format (TFORM) of a catalogue's table, from its header only."""
    try:
        mtime = os.stat(path).st_mtime_ns
    except OSError:
        mtime = 0
    return _table_column_formats_cached(os.fspath(path), mtime)


def match_column(name: str, columns) -> str | None:
    """The column called ``name``: an exact match, else the first case-insensitive one; None if none."""
    if name in columns:
        return name
    return next((c for c in columns if c.lower() == name.lower()), None)


def read_column(path: str, name: str) -> np.ndarray:
    """One column of a catalogue's table (memory-mapped: only its bytes are read), native byte order."""
    with open_fits(path, "catalogue") as hdul:
        values = np.array(hdul[1].data.field(name))
    return values.astype(values.dtype.newbyteorder("=")) if values.dtype.kind in "iuf" else values
