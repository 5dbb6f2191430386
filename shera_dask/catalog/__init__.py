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

Submodules, one per concept (each imports only those listed before it):

* :mod:`~shera_dask.catalog.fits_headers`: raw FITS access: lazy opening
  (``open_fits``, ``fits_hdu``), the header-block scanner that finds every image
  HDU's byte offset once per process and file, and direct pixel reads
  (``read_pixels``, ``stamp_from_hdul``);
* :mod:`~shera_dask.catalog.stamp_files`: single stamps: :func:`parse_path_hdu`,
  :func:`read_stamp`, the PSF sum check (``checked_psf``, ``PSF_SUM_TOLERANCE``,
  :class:`PSFNormalisationWarning`);
* :mod:`~shera_dask.catalog.fits_tables`: catalogue FITS tables (:func:`read_table`,
  column formats and single columns);
* :mod:`~shera_dask.catalog.bundled`: the bundled samples: :data:`BUNDLED_SAMPLES`,
  :data:`METADATA_ONLY_SAMPLES`, :data:`SAMPLE_ALIASES`, the files of each piece,
  :func:`bundled_path`, :func:`cosmos_noise_correlation`, ``COSMOS_PIXEL_SCALE``;
* :mod:`~shera_dask.catalog.parametric`: parametric Sérsic / bulge+disk fits
  (:func:`parametric_fits`) and the ``<name>_fits.fits`` companion of a catalogue
  (``fits_companion``, ``companion_by_ident``);
* :mod:`~shera_dask.catalog.real_galaxy`: :class:`Catalog`, :class:`Galaxy`,
  joining catalogues (``concat_catalogs``) and the GalSim RealGalaxyCatalog reader
  (``read_real_galaxy_catalog``);
* :mod:`~shera_dask.catalog.shera_files`: the IDL SHERA per-galaxy files
  (:func:`read_shera_galaxy`, ``shera_catalog``);
* :mod:`~shera_dask.catalog.sources`: :func:`open_catalog` (a bundled name, a
  RealGalaxyCatalog file, SHERA files or a folder of them).
"""

from .bundled import (
    BUNDLED_SAMPLES,
    METADATA_ONLY_SAMPLES,
    SAMPLE_ALIASES,
    bundled_path,
    cosmos_noise_correlation,
)
from .fits_tables import read_table
from .parametric import parametric_fits
from .real_galaxy import Catalog, Galaxy
from .shera_files import read_shera_galaxy
from .sources import open_catalog
from .stamp_files import PSFNormalisationWarning, parse_path_hdu, read_stamp

__all__ = [
    "BUNDLED_SAMPLES",
    "Catalog",
    "Galaxy",
    "METADATA_ONLY_SAMPLES",
    "PSFNormalisationWarning",
    "SAMPLE_ALIASES",
    "bundled_path",
    "cosmos_noise_correlation",
    "open_catalog",
    "parametric_fits",
    "parse_path_hdu",
    "read_shera_galaxy",
    "read_stamp",
    "read_table",
]
