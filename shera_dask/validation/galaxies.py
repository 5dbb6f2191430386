"""The galaxies and PSFs of the paper's section 8 tests: a catalogue's usable stamps, the bundled SDSS PSF
and a rotation-invariant target."""

from __future__ import annotations

import warnings

import numpy as np

from .. import stamps
from ..catalog import bundled_path, open_catalog, read_stamp
from ..errors import InputError
from ..psf import KolmogorovPSF, StampPSF

__all__ = ["SDSS_PSF", "RoundKolmogorovPSF", "as_catalog", "sdss_psf", "usable_galaxies"]

#: the bundled file of :func:`sdss_psf` (a :func:`shera_dask.catalog.bundled_path` name)
SDSS_PSF = "shera/147246.0_150.416558_1.998697.sdsspsf.fits"


class RoundKolmogorovPSF(KolmogorovPSF):
    """Kolmogorov profile point-sampled on the target grid, without the square pixel response.

    Rotation invariant, so the rotation test has an exact expectation.
    """

    kind = "kolmogorov-nopixel"

    def fourier(self, kx, ky):
        return self.profile_fourier(np.hypot(np.asarray(kx, float), np.asarray(ky, float))).astype(complex)


def sdss_psf():
    """The bundled SDSS i-band PSF at COSMOS 147246 (0.396"/pixel, soft bias 1000), as a StampPSF."""
    return StampPSF(read_stamp(bundled_path(SDSS_PSF), bias=1000.0), 0.396)


def as_catalog(catalog):
    """A Catalog: ``catalog`` itself, or the catalogue it names (see :func:`shera_dask.catalog.open_catalog`)."""
    return open_catalog(catalog) if not hasattr(catalog, "galaxy") else catalog


def usable_galaxies(catalog, max_galaxies=None):
    """(ident, image, psf, pixel_scale) of the catalogue's usable galaxies (unusable ones skipped)."""
    cat = as_catalog(catalog)
    n = len(cat) if max_galaxies is None else min(len(cat), int(max_galaxies))
    for i in range(n):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # PSF renormalisation notes of the catalogue
                g = cat.galaxy(i)
            img = stamps.validate_image(g.image, f"galaxy {g.ident}")
            psf, _ = stamps.normalised_psf(g.psf, f"PSF of galaxy {g.ident}")
        except InputError:
            continue
        if not img.sum() > 0:
            continue
        yield int(g.ident), img, psf, float(g.pixel_scale)
