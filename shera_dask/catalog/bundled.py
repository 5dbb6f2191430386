"""The bundled samples (package data in ``shera_dask/data``): their names, files and :func:`bundled_path`.

See the package docstring for what each sample holds.
"""

from __future__ import annotations

import importlib.resources
import os
import pathlib

import numpy as np

from ..errors import DataError
from .stamp_files import read_stamp

#: COSMOS ACS/WFC drizzled pixel scale (arcsec/pixel)
COSMOS_PIXEL_SCALE = 0.03

# The pieces of the bundled sample: catalogue file (inside shera_dask/data), the rows
# to keep (None = all) and a fall-back parametric-fits file for r_half and sersic_n.
RGC_PIECES: dict[str, tuple[str, list[int] | None, str | None]] = {
    "cosmos26": ("cosmos/real_galaxy_catalog_26_extension_example.fits", None, None),
    # same galaxy as row 2 of the bright 23.5 sample, whose fits give its flux_radius and Sersic n
    "test100533": ("cosmos/test_catalog.fits", [0], "cosmos/real_galaxy_catalog_23.5_example_fits.fits"),
    "aegis": ("cosmos/AEGIS_F814w_catalog.fits", None, None),
    "cosmos23.5": ("cosmos/real_galaxy_catalog_23.5_example.fits", None, None),
}
SHERA_PIECES = {"shera147246": "shera/147246.0_150.416558_1.998697"}

#: names accepted by :func:`open_catalog` besides a path
BUNDLED_SAMPLES = ("bundled", "cosmos26", "test100533", "aegis", "shera147246", "cosmos23.5")
#: bundled samples without images (metadata, PSFs and fits only): nothing to simulate
METADATA_ONLY_SAMPLES = ("cosmos23.5",)
#: other spellings accepted by :func:`open_catalog` (names used in docs/interfaces.md)
SAMPLE_ALIASES = {"test": "test100533", "cosmos23.5-psf": "cosmos23.5"}
#: the pieces that make up ``"bundled"`` (real galaxies whose pixels are bundled)
BUNDLED_ORDER = ("cosmos26", "test100533", "aegis", "shera147246")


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


#: the bundled parametric-fits files :func:`~shera_dask.catalog.parametric.parametric_fits` opens by name
FITS_SOURCES = {"cosmos23.5": "cosmos/real_galaxy_catalog_23.5_example_fits.fits",
                "cosmos26": "cosmos/real_galaxy_catalog_26_extension_example_fits.fits"}
