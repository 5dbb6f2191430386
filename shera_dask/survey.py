"""Per-galaxy observing conditions: the target PSF and the noise level each galaxy is seen with.

A survey does not observe every galaxy through the same PSF and sky.  The run
configuration's ``target.psf`` may therefore name, besides one global PSF
(:func:`shera_dask.config.target_psf_from_config`):

* ``{kind: per_galaxy, path: FILE, scale: S[, bias: B]}`` -- one PSF stamp per
  galaxy from a FITS file: a cube ``(n, ny, nx)`` in catalogue row order, or one
  image HDU per galaxy carrying an ``IDENT`` keyword (matched to the catalogue);
* ``{kind: population, profile: kolmogorov|moffat|gaussian, scale: S, fwhm: ...,
  g1: ..., g2: ..., beta: ...}`` -- an analytic PSF whose parameters are numbers
  or distributions (``{uniform: [a, b]}``, ``{normal: [mu, sigma]}``) drawn per
  galaxy;
* ``{kind: psfex | piff, path: FILE, x: X, y: Y, ...}`` -- the survey's own PSF model
  evaluated at each galaxy's position (:mod:`shera_dask.psf_models`);

and ``target.wcs`` a local WCS per galaxy (:mod:`shera_dask.wcs`): each galaxy's pixel grid
and the frame its target PSF is put in (:func:`shera_dask.wcs.in_pixel_frame`);

and ``noise.variance`` / ``noise.sky`` may be a distribution or the name of a
numeric catalogue column: a standard :attr:`shera_dask.catalog.Catalog.table`
column or any column of the catalogue's FITS table, matched case-insensitively
(:meth:`shera_dask.catalog.Catalog.column`).

Every draw for galaxy ``IDENT`` comes from
``SeedSequence((seed, IDENT, stream, slot))`` (:func:`shera_dask.streams.rng_for`)
with a stream of its own (:data:`PSF_STREAM`, :data:`NOISE_LEVEL_STREAM`) and
one slot per parameter, so a galaxy's conditions depend on neither the batch
nor the worker that simulates it, nor on which other parameters are drawn.

This module is orchestration-free: its sources build :class:`~shera_dask.psf.TargetPSF`
objects and :class:`~shera_dask.config.NoiseConfig` values per galaxy; the workflow asks
it for a batch's conditions (:meth:`Conditions.for_batch`).  The specifications above are
checked, and these sources built, by :mod:`shera_dask.config` (:meth:`RunConfig.conditions
<shera_dask.config.RunConfig.conditions>`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from astropy.io import fits

from .distributions import check_columns
from .errors import CatalogMismatch, ConfigError, DataError, InputError, SheraError
from .noise.kinds import NOISE_LEVEL_KEYS
from .psf import ANALYTIC_PSFS, StampPSF
from .psf_source import PSFSource
from .streams import NOISE_LEVEL_STREAM, PSF_STREAM
from .wcs import in_pixel_frame, jacobian_error, square_jacobian

#: PSF kinds with one PSF per galaxy
PER_GALAXY_KINDS = ("per_galaxy", "population", "psfex", "piff")
#: PSF kinds that are a survey's PSF model evaluated at each galaxy's position
MODEL_KINDS = ("psfex", "piff")
#: population parameters, in their fixed draw slots (adding one never changes another's draws)
POPULATION_PARAMETERS = ("fwhm", "g1", "g2", "beta")


# ------------------------------------------------------------------ target PSFs



@dataclass(eq=False)
class SharedPSF(PSFSource):
    """One target PSF for the whole run."""

    target: Any

    shared = True

    @property
    def scale(self) -> float:
        return self.target.scale

    def psfs(self, catalog, rows, positions, seed, wcs=None):
        return [self.target] * len(rows)

    def describe(self) -> dict:
        return self.target.describe()


@dataclass(eq=False)
class PopulationPSF(PSFSource):
    """An analytic profile with parameters drawn per galaxy from (seed, IDENT)."""

    profile: str
    scale: float
    params: dict  # name -> Distribution

    def psf_for(self, ident: int, seed: int):
        """The target PSF of galaxy ``ident`` (InputError for an impossible draw, e.g. fwhm <= 0)."""
        values = {name: dist.value(seed, int(ident), PSF_STREAM, POPULATION_PARAMETERS.index(name))
                  for name, dist in self.params.items()}
        return ANALYTIC_PSFS[self.profile](scale=self.scale, **values)

    def psfs(self, catalog, rows, positions, seed, wcs=None):
        out = []
        for row in rows:
            try:
                out.append(self.psf_for(int(catalog.ids[row]), seed))
            except InputError as exc:
                out.append(InputError(f"population target PSF: {exc}"))
        return out

    def describe(self) -> dict:
        return {"kind": "population", "profile": self.profile, "scale": self.scale,
                **{name: dist.to_config() for name, dist in self.params.items()}}


@dataclass(eq=False)
class PerGalaxyPSF(PSFSource):
    """One PSF stamp per galaxy from a FITS file (cube in catalogue order, or HDUs with IDENT)."""

    path: str
    scale: float
    bias: float = 0.0

    def file_index(self):
        return _psf_file_index(self.path, Path(self.path).stat().st_mtime_ns)

    def check(self, catalog, rows, seed: int = 0) -> None:
        self._lookup(catalog, rows, np.arange(len(rows)), whole_run=True)

    def _lookup(self, catalog, rows, positions, *, whole_run=False):
        """For each galaxy, (HDU, plane) of its stamp (plane None: a 2-D HDU).

        A cube has one plane per catalogue row, or (checked on the whole run) exactly one
        per galaxy of a run that takes the catalogue's first rows in order.
        """
        try:
            index = self.file_index()
        except OSError as exc:
            raise CatalogMismatch(f"cannot read per-galaxy PSF file {self.path!r}: "
                              f"{exc}", key="target.psf") from None
        rows = np.asarray(rows, np.int64)
        if index["kind"] == "cube":
            n = index["planes"]
            if n == len(catalog):
                return [(index["hdu"], int(r)) for r in rows]
            positions = np.asarray(positions, np.int64)
            if np.array_equal(rows, positions) and (n == len(rows) if whole_run else positions.max(initial=-1) < n):
                return [(index["hdu"], int(p)) for p in positions]
            raise CatalogMismatch(f"per-galaxy PSF cube {self.path!r} has {n} planes, "
                              f"but the catalogue has {len(catalog)} galaxies (one plane per catalogue row, "
                              "or per galaxy of a run of the first catalogue rows)", key="target.psf")
        by_ident = index["idents"]
        ids = catalog.ids[rows]
        missing = [int(i) for i in ids if int(i) not in by_ident]
        if missing:
            raise CatalogMismatch(f"per-galaxy PSF file {self.path!r} has no HDU with IDENT "
                              f"{missing[0]}" + (f" (nor for {len(missing) - 1} more galaxies)" if len(missing) > 1
                                                 else ""), key="target.psf")
        known = set(int(i) for i in catalog.ids)
        stray = [i for i in by_ident if i not in known]
        if stray:
            raise CatalogMismatch(f"per-galaxy PSF file {self.path!r} has an HDU with IDENT "
                              f"{stray[0]}, which is not in the catalogue", key="target.psf")
        return [(by_ident[int(i)], None) for i in ids]

    def psfs(self, catalog, rows, positions, seed, wcs=None):

        where = self._lookup(catalog, rows, positions)
        out = []
        with fits.open(self.path, memmap=True) as hdul:
            for hdu, plane in where:
                name = f"{self.path}[{hdu}]" + (f"[{plane}]" if plane is not None else "")
                try:
                    data = hdul[hdu].data if plane is None else hdul[hdu].section[plane]
                    out.append(StampPSF(np.array(data, dtype=np.float64), self.scale, bias=self.bias, name=name))
                except InputError as exc:
                    out.append(exc)
        return out

    def describe(self) -> dict:
        return {"kind": "per_galaxy", "path": self.path, "scale": self.scale, "bias": self.bias}


@functools.lru_cache(maxsize=8)
def _psf_file_index(path: str, mtime_ns: int) -> dict:
    """What a per-galaxy PSF file holds: ``{kind: cube, hdu, planes}`` or ``{kind: ident, idents: {IDENT: hdu}}``."""
    try:
        hdul = fits.open(path, memmap=True)
    except OSError:
        raise
    except Exception as exc:  # astropy raises several types for a file that is not FITS
        raise OSError(f"not a FITS file ({exc})") from None
    with hdul:
        images = [(i, h) for i, h in enumerate(hdul) if h.is_image and h.header.get("NAXIS", 0) > 0]
        cubes = [(i, h) for i, h in images if h.header["NAXIS"] == 3]
        if cubes:
            if len(images) != 1:
                raise DataError(f"per-galaxy PSF file {path!r}: a cube must be its only image HDU")
            i, h = cubes[0]
            return {"kind": "cube", "hdu": i, "planes": int(h.header["NAXIS3"])}
        idents: dict = {}
        for i, h in images:
            if h.header["NAXIS"] != 2:
                raise DataError(f"per-galaxy PSF file {path!r}: HDU {i} is neither a 2-D stamp nor a cube")
            if "IDENT" not in h.header:
                raise DataError(f"per-galaxy PSF file {path!r}: HDU {i} has no IDENT keyword (needed to "
                                "match its stamp to a galaxy; or give a cube in catalogue order)")
            ident = int(h.header["IDENT"])
            if ident in idents:
                raise DataError(f"per-galaxy PSF file {path!r}: IDENT {ident} appears in HDUs {idents[ident]} and {i}")
            idents[ident] = i
        if not idents:
            raise DataError(f"per-galaxy PSF file {path!r} holds no image")
        return {"kind": "ident", "idents": idents}




# ------------------------------------------------------------------ noise levels



# ------------------------------------------------------------------ the run's conditions

@dataclass(frozen=True)
class GalaxyConditions:
    """What one galaxy is observed with.

    Attributes
    ----------
    target : TargetPSF or None
        Its target PSF, in the kernel's frame of its pixel grid (None when it has none:
        ``error`` says why).
    noise : NoiseConfig or None
        Its noise model (None when its level is invalid: ``error`` says why).
    error : str or None
    wcs : ndarray (2, 2) or None
        Its local WCS Jacobian ``[[dudx, dudy], [dvdx, dvdy]]`` (arcsec per pixel).
    position : ndarray (2,) or None
        Its position (x, y) on the PSF model's chip, for a source with positions.
    """

    target: Any
    noise: Any
    error: str | None = None
    wcs: Any = None
    position: Any = None


@dataclass(eq=False)
class Conditions:
    """The observing conditions of a run: the PSF source, the pixel grid (local WCS) and the noise
    model with its per-galaxy levels."""

    psf: PSFSource
    noise: Any              # NoiseConfig of the representative levels
    levels: dict            # key -> Distribution
    seed: int
    wcs: Any = None         # shera_dask.wcs.WCSSource of target.wcs, or None (square pixels of psf.scale)

    @property
    def fixed_jacobian(self):
        """The local WCS Jacobian (2, 2) of every galaxy, or None where it varies from galaxy to galaxy."""
        if self.wcs is not None:
            return self.wcs.typical() if self.wcs.fixed else None
        if math.isfinite(self.psf.scale):
            return square_jacobian(self.psf.scale)
        return None  # the PSF model's own WCS, at each galaxy's position

    @property
    def pixel_scale(self) -> float:
        """A representative pixel scale (arcsec): sqrt(|det W|) of the typical Jacobian (NaN for columns)."""
        if self.wcs is None:
            return float(self.psf.scale)
        w = self.wcs.typical()
        return math.sqrt(abs(float(np.linalg.det(w)))) if np.all(np.isfinite(w)) else math.nan

    @property
    def shared(self) -> bool:
        """One PSF, one pixel grid and one noise model for every galaxy."""
        return self.psf.shared and self.fixed_jacobian is not None and not self.levels

    @functools.cached_property
    def shared_target(self):
        """The one target PSF of every galaxy in its pixel frame, or None (per-galaxy PSFs or grids)."""
        jacobian = self.fixed_jacobian
        if not self.psf.shared or jacobian is None:
            return None
        return in_pixel_frame(self.psf.target, jacobian)

    def check(self, catalog, rows) -> None:
        """Every check that needs the catalogue (:class:`~shera_dask.errors.CatalogMismatch`; a run makes it the
        ConfigError of its key before any work starts: :meth:`shera_dask.config.RunConfig.check_catalog`)."""
        self.psf.check(catalog, rows, seed=self.seed)
        if self.wcs is not None:
            self.wcs.check(catalog, rows)
        # reads the columns (once per catalogue object): NaN / negative values are left to the
        # per-galaxy NOISE_ERROR flag, a missing or non-numeric column stops here
        check_columns(self.levels, catalog, "noise")

    def jacobians(self, catalog, rows) -> np.ndarray:
        """The local WCS Jacobian (G, 2, 2) of each galaxy of catalogue ``rows``."""
        if self.wcs is not None:
            return self.wcs.jacobians(catalog, rows, self.seed)
        own = self.psf.own_jacobians(catalog, rows, self.seed)
        if own is not None:
            return np.asarray(own, float)
        return np.broadcast_to(self.fixed_jacobian, (len(rows), 2, 2)).copy()

    def for_batch(self, catalog, rows, positions) -> list[GalaxyConditions]:
        """The conditions of each galaxy of a batch (catalogue ``rows``, run ``positions``)."""
        jacobians = self.jacobians(catalog, rows)
        shared = self.shared_target
        psfs = [shared] * len(rows) if shared is not None else \
            self.psf.psfs(catalog, rows, positions, self.seed, wcs=jacobians)
        xy = self.psf.galaxy_positions(catalog, rows, self.seed) if self.psf.uses_positions else None
        out = []
        for k, (row, target) in enumerate(zip(rows, psfs)):
            error = None
            if isinstance(target, Exception):
                error, target = str(target), None
            why = jacobian_error(jacobians[k])
            if why is not None:
                error, target = error or why, None
            elif target is not None and shared is None:
                try:
                    target = in_pixel_frame(target, jacobians[k])
                except SheraError as exc:
                    error, target = str(exc), None
            noise = self.noise
            if self.levels:
                noise, noise_error = self.noise_for(catalog, int(row))
                error = error or noise_error
            out.append(GalaxyConditions(target, noise, error, jacobians[k].copy(),
                                        None if xy is None else xy[k].copy()))
        return out

    def noise_for(self, catalog, row: int):
        """(NoiseConfig, None) of one galaxy, or (None, message) when its drawn level is invalid."""
        ident = int(catalog.ids[row])
        values = {}
        for key, dist in self.levels.items():
            column_value = float(catalog.column(dist.params[0])[row]) if dist.kind == "column" else math.nan
            values[key] = dist.value(self.seed, ident, NOISE_LEVEL_STREAM, NOISE_LEVEL_KEYS.index(key), column_value)
        try:
            return dataclasses.replace(self.noise, **values), None
        except ConfigError as exc:
            return None, f"per-galaxy noise level: {exc}"


