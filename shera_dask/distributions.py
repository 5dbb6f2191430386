"""Per-galaxy values from the configuration: a number, a distribution drawn from the run's seed, or a column.

``target.psf`` populations, PSF-model positions, ``target.wcs`` entries and per-galaxy noise
levels all take values of this form (parsed by :func:`shera_dask.config.distribution_from_config`); each galaxy's value is
:func:`per_galaxy_values`: its catalogue column's value, or a draw from its own random stream
(:mod:`shera_dask.streams`), so that it does not depend on the batch it is in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import CatalogMismatch, DataError
from .streams import rng_for

#: the distributions a value can be drawn from
DISTRIBUTIONS = ("uniform", "normal")


@dataclass(frozen=True)
class Distribution:
    """A per-galaxy value: a constant, a random distribution or a catalogue column.

    Attributes
    ----------
    kind : {"fixed", "uniform", "normal", "column"}
    params : tuple
        ``(value,)``, ``(low, high)``, ``(mean, sigma)`` or ``(column_name,)``.
    """

    kind: str
    params: tuple

    @property
    def varies(self) -> bool:
        """Whether galaxies can get different values."""
        return self.kind != "fixed" and not (self.kind == "uniform" and self.params[0] == self.params[1]) \
            and not (self.kind == "normal" and self.params[1] == 0)

    @property
    def typical(self) -> float:
        """A representative value (to validate the rest of a section): the value, mid-range, mean; NaN for a column."""
        if self.kind == "fixed":
            return self.params[0]
        if self.kind == "uniform":
            return 0.5 * (self.params[0] + self.params[1])
        if self.kind == "normal":
            return self.params[0]
        return math.nan

    def value(self, seed: int, ident: int, stream: int, slot: int, column_value: float = math.nan) -> float:
        """The value for one galaxy (``column_value``: its row of the named column)."""
        if self.kind == "fixed":
            return self.params[0]
        if self.kind == "column":
            return float(column_value)
        rng = rng_for(seed, ident, stream, slot)
        if self.kind == "uniform":
            return float(rng.uniform(self.params[0], self.params[1]))
        return float(rng.normal(self.params[0], self.params[1]))

    def to_config(self):
        """The configuration form (inverse of :func:`distribution_from_config`)."""
        if self.kind == "fixed":
            return self.params[0]
        if self.kind == "column":
            return self.params[0]
        return {self.kind: list(self.params)}


def check_columns(distributions: dict, catalog, section: str) -> None:
    """CatalogMismatch naming ``section.key`` where a distribution's catalogue column is missing or not numeric.

    Parameters
    ----------
    distributions : dict of str -> Distribution
    catalog : Catalog
    section : str
        The configuration key above them (``target.wcs``, ``noise``...).
    """
    for key, dist in distributions.items():
        if dist.kind == "column":
            try:
                catalog.column(dist.params[0])
            except DataError as exc:
                raise CatalogMismatch(str(exc), key=f"{section}.{key}") from None


def per_galaxy_values(distributions, catalog, rows, seed: int, stream: int) -> np.ndarray:
    """Slot ``p`` of each galaxy of catalogue ``rows`` from ``distributions[p]``: (G, P) float64.

    A column's value at the galaxy's row, or a draw from ``SeedSequence((seed, IDENT, stream, p))``
    (:meth:`Distribution.value`): the same for a galaxy whatever batch it is in.
    """
    rows = np.asarray(rows, np.int64)
    out = np.empty((len(rows), len(distributions)))
    for p, dist in enumerate(distributions):
        column = catalog.column(dist.params[0]) if dist.kind == "column" else None
        for i, row in enumerate(rows):
            out[i, p] = dist.value(seed, int(catalog.ids[row]), stream, p,
                                   column[row] if column is not None else math.nan)
    return out


