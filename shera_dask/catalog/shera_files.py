"""Galaxies in the original IDL SHERA per-galaxy layout (``<IDENT>.0_<RA>_<DEC>`` file stems)."""

from __future__ import annotations

import math
import os
import pathlib
import re
from collections.abc import Sequence

import numpy as np

from ..errors import DataError
from .bundled import COSMOS_PIXEL_SCALE
from .real_galaxy import FLOAT_COLUMNS, Catalog, Galaxy

#: SDSS pixel scale (arcsec/pixel) and soft bias (counts/pixel) of SHERA's ``.sdsspsf.fits`` files
SDSS_PIXEL_SCALE = 0.396
SDSS_SOFT_BIAS = 1000.0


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


def shera_catalog(stems: Sequence[str | os.PathLike], *, source: str | None = None,
                  pixel_scale: float = COSMOS_PIXEL_SCALE) -> Catalog:
    """A :class:`~shera_dask.catalog.real_galaxy.Catalog` of SHERA per-galaxy files, one row per stem.

    Parameters
    ----------
    stems : sequence of path-like
        Each a stem, one of its files or its folder (as :func:`read_shera_galaxy` takes).
    source : str, optional
        ``table["source"]`` of every row (default ``"shera"``).
    pixel_scale : float
        arcsec/pixel of the COSMOS stamps and PSFs.
    """
    stems = [_shera_stem(s).resolve() for s in stems]
    n = len(stems)
    table = {k: np.full(n, math.nan) for k in FLOAT_COLUMNS}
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
    return shera_catalog([stem_or_dir], pixel_scale=pixel_scale).galaxy(0)
