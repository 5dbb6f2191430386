"""Parametric (Sérsic and bulge+disk) fits: the ``<name>_fits.fits`` companion of a RealGalaxyCatalog.

:func:`parametric_fits` reads a whole fits table; :func:`fits_companion` is
GalSim's naming rule for the companion, and :func:`companion_by_ident` gives the
per-galaxy ``r_half`` and ``sersic_n`` a catalogue takes from it.
"""

from __future__ import annotations

import os
import pathlib

import numpy as np

from .bundled import FITS_SOURCES, bundled_path
from .fits_tables import read_table


def _sersic_index(cols: dict[str, np.ndarray]) -> np.ndarray | None:
    """Sérsic index of each row of a parametric-fits table (lower-case column names): ``sersicfit[:, 2]``
    where ``viable_sersic`` is 1, NaN elsewhere; None when the table lacks either column."""
    if "sersicfit" not in cols or "viable_sersic" not in cols:
        return None
    fit = np.asarray(cols["sersicfit"], dtype=np.float64)
    return np.where(np.asarray(cols["viable_sersic"]).astype(bool), fit[:, 2], np.nan)


def companion_by_ident(fits_path: str | os.PathLike) -> dict[str, dict[int, float]]:
    """The per-galaxy values a parametric-fits table gives, by IDENT: ``"r_half"`` (its
    ``flux_radius``) and ``"sersic_n"`` (:func:`_sersic_index`), each only when the table has them."""
    cols = {name.lower(): v for name, v in read_table(fits_path, "parametric-fits catalogue").items()}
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


def fits_companion(path: pathlib.Path) -> pathlib.Path:
    """GalSim's naming rule: ``cat.fits`` -> ``cat_fits.fits``."""
    name = path.name
    k = name.find(".fits")
    return path.with_name(name[:k] + "_fits" + name[k:]) if k >= 0 else path.with_name(name + "_fits")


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
    path = bundled_path(FITS_SOURCES[key]) if key in FITS_SOURCES else pathlib.Path(key)
    cols = {name.lower(): value for name, value in read_table(path, "parametric-fits catalogue").items()}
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
