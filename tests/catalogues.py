"""Small RealGalaxyCatalog files for tests, written next to the test's other files."""

from __future__ import annotations

from shera_dask.catalog import bundled_path

COSMOS26 = "cosmos/real_galaxy_catalog_26_extension_example.fits"


def catalogue_with_columns(path, n=6, rows=None, **columns) -> str:
    """Write the first ``n`` rows (or the rows ``rows``) of the bundled cosmos26 catalogue, plus
    ``columns``, to ``path``.

    The image and PSF file names are made absolute (they point at the bundled stamps), so the
    copy works from any folder.  ``columns``: name -> values (one per row, any FITS-storable type).
    """
    from astropy.table import Table

    src = bundled_path(COSMOS26)
    t = Table.read(src, hdu=1)
    t = t[:n] if rows is None else t[list(rows)]
    for key in ("GAL_FILENAME", "PSF_FILENAME"):
        t[key] = [str(src.parent / str(name).strip()) for name in t[key]]
    for name, values in columns.items():
        t[name] = values
    t.write(path, format="fits", overwrite=True)
    return str(path)


def fits_companion(catalogue_path, ident, **columns) -> str:
    """Write the parametric-fits companion of ``catalogue_path`` (GalSim's ``<name>_fits.fits``).

    ``ident``: the IDENT of each row (any order, any subset of the catalogue's); ``columns``:
    name -> values, one per row (e.g. ``flux_radius``, ``sersicfit`` (rows, 8), ``viable_sersic``).
    """
    from astropy.table import Table

    path = str(catalogue_path)
    k = path.rfind(".fits")
    out = path[:k] + "_fits" + path[k:]
    Table({"IDENT": ident, **columns}).write(out, format="fits", overwrite=True)
    return out


def gaussian_catalogue(folder, n=24, sigma=0.3, emax=0.3, psf_sigma=0.05, scale=0.03, size=101, seed=0) -> str:
    """A RealGalaxyCatalog of ``n`` elliptical Gaussian galaxies of one size, seen through a round Gaussian
    HST-like PSF, written to ``folder`` (``gaussian.fits`` with its image and PSF files).

    Every galaxy has second moments ``sigma^2 [[1 + e1, e2], [e2, 1 - e1]] / sqrt(1 - |e|^2)``
    (arcsec^2; trace ``2 sigma^2 / sqrt(1 - |e|^2)``, determinant ``sigma^4``) with (e1, e2)
    drawn uniformly in the disc ``|e| <= emax``; the stamp is the galaxy convolved with the PSF
    (both Gaussians: the covariances add), sampled at the ``scale`` pixel centres; the PSF stamp
    is the PSF sampled the same way.  Returns the catalogue path.
    """
    import numpy as np
    from astropy.io import fits

    rng = np.random.default_rng(seed)
    r = emax * np.sqrt(rng.uniform(0, 1, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    e = np.stack([r * np.cos(phi), r * np.sin(phi)], 1)
    y, x = (np.mgrid[:size, :size] - size // 2) * scale
    psf_var = psf_sigma ** 2

    def gaussian(cov):
        inv = np.linalg.inv(cov)
        q = inv[0, 0] * x * x + 2 * inv[0, 1] * x * y + inv[1, 1] * y * y
        return np.exp(-0.5 * q) / (2 * np.pi * np.sqrt(np.linalg.det(cov))) * scale ** 2

    images = []
    for e1, e2 in e:
        cov = sigma ** 2 * np.array([[1 + e1, e2], [e2, 1 - e1]]) / np.sqrt(1 - e1 * e1 - e2 * e2)
        images.append(gaussian(cov + psf_var * np.eye(2)))
    psf = gaussian(psf_var * np.eye(2))
    folder = str(folder)
    fits.HDUList([fits.PrimaryHDU(images[0])] + [fits.ImageHDU(a) for a in images[1:]]).writeto(
        f"{folder}/gaussian_gal.fits", overwrite=True)
    fits.HDUList([fits.PrimaryHDU(psf)]).writeto(f"{folder}/gaussian_psf.fits", overwrite=True)
    cols = [
        fits.Column("IDENT", "K", array=np.arange(n) + 1000),
        fits.Column("MAG", "D", array=np.full(n, 21.0)),
        fits.Column("WEIGHT", "D", array=np.full(n, 1.0)),
        fits.Column("GAL_FILENAME", "24A", array=["gaussian_gal.fits"] * n),   # relative to the catalogue
        fits.Column("PSF_FILENAME", "24A", array=["gaussian_psf.fits"] * n),
        fits.Column("GAL_HDU", "K", array=np.arange(n)),
        fits.Column("PSF_HDU", "K", array=np.zeros(n, int)),
        fits.Column("PIXEL_SCALE", "D", array=np.full(n, scale)),
        fits.Column("NOISE_VARIANCE", "D", array=np.full(n, 1e-12)),
    ]
    path = f"{folder}/gaussian.fits"
    fits.BinTableHDU.from_columns(cols).writeto(path, overwrite=True)
    return path
