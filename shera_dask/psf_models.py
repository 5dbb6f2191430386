"""A survey's own PSF model files, evaluated at each galaxy's position: PSFEx and Piff sources.

``target.psf`` may name

* ``{kind: psfex, path: FILE, x: X, y: Y, scale: S}`` -- a PSFEx model
  (:mod:`shera_dask.psfex`, read natively) evaluated at the galaxy's position ``(X, Y)`` in
  the model's own pixel coordinates; its samples (``PSF_SAMP`` image pixels apart) are the
  galaxy's effective PSF on the pixel grid, a :class:`~shera_dask.psf.StampPSF` with
  ``sampling = PSF_SAMP``.  ``S`` is the pixel scale (arcsec) unless ``target.wcs`` gives the
  pixel geometry;
* ``{kind: piff, path: FILE, x: X, y: Y, chipnum: N}`` -- a Piff model (the optional extra
  ``shera-dask[piff]``), drawn at ``(X, Y)`` of chip ``N`` on the galaxy's pixel grid (its
  ``target.wcs``, else the model's own WCS at that position) with the method Piff says its model
  needs (``no_pixel`` for a model that includes the pixel, else ``auto``), centred on the stamp's
  centre pixel, ``target.stamp_size`` pixels on a side.

``X`` and ``Y`` (and ``N``) are each a number, a distribution (``{uniform: [lo, hi]}``,
``{normal: [mu, sigma]}``; coordinate p of galaxy IDENT from
``SeedSequence((seed, IDENT, POSITION_STREAM, p))``, p = 0 for x, 1 for y) or a catalogue column
(case-insensitive, as the noise columns: :meth:`shera_dask.catalog.Catalog.column`).  Both
sources record the positions (``position_x, position_y`` in the store).  The specification is
checked, and the sources built, by :mod:`shera_dask.config.target_psf`.
"""

from __future__ import annotations

import functools
import logging
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .distributions import (
    Distribution,
    check_columns,
    per_galaxy_values,
)
from .errors import CatalogMismatch, DataError, InputError
from .psf import StampPSF
from .psf_source import PSFSource
from .psfex import read_psfex
from .streams import POSITION_STREAM
from .wcs import pixel_frame

#: the keys of a PSF model source
PSFEX_KEYS = ("kind", "path", "x", "y", "scale")
PIFF_KEYS = ("kind", "path", "x", "y", "chipnum")
PIFF_EXTRA = 'pip install "shera-dask[piff]"'


@dataclass(eq=False)
class Positions:
    """Each galaxy's position ``(x, y)`` on a PSF model's chip (pixels)."""

    x: Distribution
    y: Distribution

    def check(self, catalog) -> None:
        check_columns({"x": self.x, "y": self.y}, catalog, "target.psf")

    def of(self, catalog, rows, seed: int) -> np.ndarray:
        """Positions (G, 2) of catalogue ``rows``."""
        return per_galaxy_values((self.x, self.y), catalog, rows, seed, POSITION_STREAM)

    def describe(self) -> dict:
        return {"x": self.x.to_config(), "y": self.y.to_config()}








# ------------------------------------------------------------------ PSFEx

@dataclass(eq=False)
class PSFExPSF(PSFSource):
    """A PSFEx model at each galaxy's position (:mod:`shera_dask.psfex`)."""

    path: str
    positions: Positions
    scale: float = math.nan   # NaN: the pixel geometry is target.wcs's

    uses_positions = True

    @property
    def model(self):
        return read_psfex(self.path)

    def check(self, catalog, rows, seed: int = 0) -> None:
        """Position columns must exist; positions outside the fitted range are warned about, with by how much."""
        self.positions.check(catalog)
        xy = self.positions.of(catalog, rows, seed)
        model = self.model
        outside = model.outside_fit(xy[:, 0], xy[:, 1])
        far = outside.max(axis=1)
        n = int(np.count_nonzero(far > 0))
        if n:
            worst = int(np.argmax(far))
            (xlo, xhi), (ylo, yhi) = model.fitted_range()
            warnings.warn(f"config key 'target.psf': {n} of {len(xy)} galaxy positions are outside the range PSFEx "
                          f"fitted in {self.path!r} (x {xlo:g}..{xhi:g}, y {ylo:g}..{yhi:g}); the farthest, "
                          f"({xy[worst, 0]:g}, {xy[worst, 1]:g}), by {far[worst]:.4g} pixels: the model is "
                          "extrapolated there", UserWarning, stacklevel=2)

    def galaxy_positions(self, catalog, rows, seed: int) -> np.ndarray:
        return self.positions.of(catalog, rows, seed)

    def psfs(self, catalog, rows, positions, seed, wcs=None):
        model = self.model
        xy = self.positions.of(catalog, rows, seed)
        arrays = model.arrays_at(xy[:, 0], xy[:, 1])
        out = []
        for k in range(len(xy)):
            scale = pixel_frame(wcs[k])[0] if wcs is not None else self.scale
            name = f"{self.path}@({xy[k, 0]:.6g}, {xy[k, 1]:.6g})"
            try:
                if not np.all(np.isfinite(xy[k])):
                    raise InputError(f"PSFEx model {self.path!r}: the galaxy's position {xy[k].tolist()} is not finite")
                out.append(StampPSF(arrays[k], scale, name=name, sampling=model.sampling))
            except InputError as exc:
                out.append(exc)
        return out

    def describe(self) -> dict:
        out = {"kind": "psfex", "path": self.path, **self.positions.describe(), "model": self.model.describe()}
        if math.isfinite(self.scale):
            out["scale"] = self.scale
        return out






# ------------------------------------------------------------------ Piff

def import_piff():
    """The ``piff`` module (InputError naming the optional extra where it is not installed)."""
    try:
        import piff
    except ImportError as exc:
        raise InputError(f"a Piff model needs the piff package ({exc}); install the "
                         f"optional extra: {PIFF_EXTRA}") from None
    return piff


@functools.lru_cache(maxsize=4)
def _read_piff(path: str, mtime_ns: int):
    piff = import_piff()

    try:
        return piff.read(path, logger=logging.getLogger("shera_dask.piff"))
    except Exception as exc:  # noqa: BLE001 - piff/fitsio raise many types for a file that is not a Piff model
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise DataError(f"{path!r} is not a Piff model ({type(exc).__name__}: {text})") from None


def read_piff(path):
    """The Piff PSF in ``path`` (``piff.read``, cached per path and modification time); DataError if it is not one."""
    try:
        mtime = Path(path).stat().st_mtime_ns
    except OSError as exc:
        raise DataError(f"cannot read Piff model {str(path)!r}: {exc.strerror or exc}") from None
    return _read_piff(str(path), mtime)


@dataclass(eq=False)
class PiffPSF(PSFSource):
    """A Piff model drawn at each galaxy's position on its pixel grid."""

    path: str
    positions: Positions
    chipnum: Any            # Distribution: fixed or column (None: the model's only chip)
    stamp_size: int

    uses_positions = True
    scale = math.nan         # the pixel geometry is the model's WCS (or target.wcs)

    @property
    def psf(self):
        return read_piff(self.path)

    def _chips(self, catalog, rows) -> list:
        if self.chipnum is None:
            return [None] * len(rows)
        if self.chipnum.kind == "fixed":
            return [int(self.chipnum.params[0])] * len(rows)
        values = catalog.column(self.chipnum.params[0])
        return [values[int(r)] for r in rows]

    def check(self, catalog, rows, seed: int = 0) -> None:
        self.positions.check(catalog)
        if self.chipnum is not None and self.chipnum.kind == "column":
            try:
                catalog.column(self.chipnum.params[0])
            except DataError as exc:
                raise CatalogMismatch(str(exc), key="target.psf.chipnum") from None

    def galaxy_positions(self, catalog, rows, seed: int) -> np.ndarray:
        return self.positions.of(catalog, rows, seed)

    def chip(self, value):
        """The model's chip for a configured value, or InputError."""
        chips = [int(c) if isinstance(c, (int, np.integer)) else c for c in self.psf.wcs.keys()]
        if value is None:
            if len(chips) != 1:
                raise InputError(f"Piff model {self.path!r} covers chips {chips}: give target.psf.chipnum")
            return chips[0]
        if not (isinstance(value, (int, np.integer)) or (np.isfinite(value) and float(value) == int(value))):
            raise InputError(f"Piff model {self.path!r}: chipnum {value!r} is not an integer")
        if int(value) not in chips:
            raise InputError(f"Piff model {self.path!r} has no chip {int(value)} (its chips: {chips})")
        return int(value)

    def own_jacobians(self, catalog, rows, seed: int) -> np.ndarray:
        """The model's local WCS Jacobian (G, 2, 2) at each galaxy's position (NaN where the chip is invalid)."""
        import galsim

        xy = self.positions.of(catalog, rows, seed)
        out = np.full((len(xy), 2, 2), np.nan)
        for k, value in enumerate(self._chips(catalog, rows)):
            try:
                chip = self.chip(value)
            except InputError:
                continue
            if not np.all(np.isfinite(xy[k])):
                continue
            local = self.psf.wcs[chip].local(galsim.PositionD(float(xy[k, 0]), float(xy[k, 1])))
            out[k] = local.getMatrix()
        return out

    def psfs(self, catalog, rows, positions, seed, wcs=None):
        import galsim


        psf = self.psf
        xy = self.positions.of(catalog, rows, seed)
        if wcs is None:
            wcs = self.own_jacobians(catalog, rows, seed)
        out = []
        for k, value in enumerate(self._chips(catalog, rows)):
            try:
                chip = self.chip(value)
                if not np.all(np.isfinite(xy[k])):
                    raise InputError(f"Piff model {self.path!r}: the galaxy's position {xy[k].tolist()} is not finite")
                prof, method = psf.get_profile(float(xy[k, 0]), float(xy[k, 1]), chipnum=chip)
                (dudx, dudy), (dvdx, dvdy) = np.asarray(wcs[k], float)
                image = galsim.ImageD(self.stamp_size, self.stamp_size,
                                      wcs=galsim.JacobianWCS(dudx, dudy, dvdx, dvdy))
                prof.drawImage(image, method=method, center=image.center)
                name = f"{self.path}[{chip}]@({xy[k, 0]:.6g}, {xy[k, 1]:.6g})"
                out.append(StampPSF(image.array, pixel_frame(wcs[k])[0], name=name))
            except InputError as exc:
                out.append(exc)
            except Exception as exc:  # noqa: BLE001 - piff/galsim failures cost only this galaxy
                out.append(InputError(f"Piff model {self.path!r} at ({xy[k, 0]:g}, {xy[k, 1]:g}): "
                                      f"{type(exc).__name__}: {exc}"))
        return out

    def describe(self) -> dict:
        out = {"kind": "piff", "path": self.path, **self.positions.describe(), "stamp_size": self.stamp_size}
        if self.chipnum is not None:
            out["chipnum"] = self.chipnum.to_config()
        return out


