"""Per-galaxy values in a configuration: a number, a distribution or a catalogue column.

``target.psf`` (population parameters, a PSF model's positions), ``target.wcs`` and the
``noise`` levels take values of this form; :func:`distribution_from_config` checks one and
gives its :class:`~shera_dask.distributions.Distribution`, which draws each galaxy's value.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..distributions import DISTRIBUTIONS, Distribution
from ..errors import ConfigError


def distribution_from_config(key: str, value: Any, *, columns: bool = False) -> Distribution:
    """Parse a number, ``{uniform: [a, b]}``, ``{normal: [mu, sigma]}`` (or, with ``columns``, a column name).

    Raises
    ------
    ConfigError
        Naming ``key`` for anything else, a non-finite bound, ``b < a`` or ``sigma < 0``.
    """
    def bad(why):
        raise ConfigError(f"{why}, got {value!r}", key=key)

    if isinstance(value, bool):
        bad("must be a number or a distribution")
    if isinstance(value, (int, float, np.integer, np.floating)):
        if not math.isfinite(value):
            bad("must be finite")
        return Distribution("fixed", (float(value),))
    if isinstance(value, str):
        if not columns:
            bad("must be a number or a distribution such as {uniform: [0.6, 0.9]}")
        return Distribution("column", (value,))
    if isinstance(value, dict):
        if len(value) != 1 or next(iter(value)) not in DISTRIBUTIONS:
            bad("a distribution is one of {uniform: [low, high]}, {normal: [mean, sigma]}")
        kind, params = next(iter(value.items()))
        if (not isinstance(params, (list, tuple)) or len(params) != 2
                or any(isinstance(p, bool) or not isinstance(p, (int, float)) or not math.isfinite(p) for p in params)):
            bad(f"{kind} needs two finite numbers")
        a, b = float(params[0]), float(params[1])
        if kind == "uniform" and b < a:
            bad("uniform [low, high] needs low <= high")
        if kind == "normal" and b < 0:
            bad("normal [mean, sigma] needs sigma >= 0")
        return Distribution(kind, (a, b))
    what = "a number, a distribution" + (" or a catalogue column name" if columns else "")
    bad(f"must be {what}")
