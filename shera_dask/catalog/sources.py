"""Opening a catalogue by what the user names: a bundled sample, a RealGalaxyCatalog file, SHERA files."""

from __future__ import annotations

import os
import pathlib

from ..errors import DataError
from .bundled import (
    BUNDLED_ORDER,
    BUNDLED_SAMPLES,
    RGC_PIECES,
    SAMPLE_ALIASES,
    SHERA_PIECES,
    bundled_path,
)
from .real_galaxy import Catalog, concat_catalogs, read_real_galaxy_catalog
from .shera_files import shera_catalog


def _bundled_piece(name: str) -> Catalog:
    if name in RGC_PIECES:
        rel, rows, fallback = RGC_PIECES[name]
        return read_real_galaxy_catalog(bundled_path(rel), source=name, rows=rows,
                                        fits_file=bundled_path(fallback) if fallback else None)
    if name in SHERA_PIECES:
        stem = bundled_path(SHERA_PIECES[name] + "_masknoise.fits")
        return shera_catalog([stem], source=name)
    raise AssertionError(name)  # pragma: no cover


def open_catalog(source: str | os.PathLike = "bundled", *, indices=None) -> Catalog:
    """Open a galaxy catalogue (metadata only; pixels are read by :meth:`Catalog.galaxy`).

    Parameters
    ----------
    source : str or path-like
        A bundled sample name (see :data:`BUNDLED_SAMPLES` and the package docstring), the path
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
    key = SAMPLE_ALIASES.get(key, key)
    if key == "bundled":
        catalog = concat_catalogs([_bundled_piece(name) for name in BUNDLED_ORDER])
    elif key in BUNDLED_SAMPLES:
        catalog = _bundled_piece(key)
    else:
        path = pathlib.Path(key)
        if path.is_dir():
            stamps = sorted(path.glob("*_masknoise.fits"))
            if not stamps:
                raise DataError(f"{path}: folder holds no SHERA *_masknoise.fits stamps")
            catalog = shera_catalog(stamps, source=path.name)
        elif path.name.endswith("_masknoise.fits") or (not path.exists() and
                                                       pathlib.Path(f"{key}_masknoise.fits").is_file()):
            catalog = shera_catalog([path], source="shera")
        elif path.is_file():
            catalog = read_real_galaxy_catalog(path)
        else:
            raise DataError(f"catalogue not found: {key!r} is neither a bundled sample "
                            f"({', '.join(BUNDLED_SAMPLES)}) nor an existing file")
    return catalog if indices is None else catalog.subset(indices)

