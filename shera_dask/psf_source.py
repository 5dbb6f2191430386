"""The interface of a per-galaxy target-PSF source: what the run asks of every kind of ``target.psf``.

Implemented by the one-PSF, population and per-galaxy-file sources (:mod:`shera_dask.survey`) and by
the PSF models evaluated at positions (:mod:`shera_dask.psf_models`).
"""

from __future__ import annotations


class PSFSource:
    """Where each galaxy's target PSF comes from.

    Attributes
    ----------
    scale : float
        Target pixel scale, arcsec/pixel (the same for every galaxy; NaN where the
        pixel geometry comes from a WCS).
    shared : bool
        One PSF object for every galaxy (the kernel's frequency plans are then reused).
    uses_positions : bool
        The PSFs depend on each galaxy's position on the chip (:meth:`galaxy_positions`).
    """

    scale: float
    shared: bool = False
    uses_positions: bool = False

    def check(self, catalog, rows, seed: int = 0) -> None:
        """Raise ConfigError before any work when the source cannot serve these catalogue rows."""

    def galaxy_positions(self, catalog, rows, seed: int):
        """Each galaxy's position (G, 2) on the chip (pixels), or None for a source without positions."""
        return None

    def own_jacobians(self, catalog, rows, seed: int):
        """The local WCS Jacobian (G, 2, 2) the source itself knows (a Piff model's), or None."""
        return None

    def psfs(self, catalog, rows, positions, seed: int, wcs=None) -> list:
        """The target PSF of each galaxy: a list of TargetPSF, or of InputError for a galaxy without one.

        ``wcs`` (G, 2, 2): each galaxy's local WCS Jacobian, for a source that draws its PSFs
        on the pixel grid; the others return their PSFs as they are (the caller puts them in the
        pixel frame, :func:`shera_dask.wcs.in_pixel_frame`).
        """
        raise NotImplementedError

    def describe(self) -> dict:
        raise NotImplementedError
