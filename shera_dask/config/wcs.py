"""The ``target.wcs`` section: a local WCS per galaxy, each element a number, a distribution or a
catalogue column (:class:`shera_dask.wcs.WCSSource`)."""

from __future__ import annotations

import difflib

from ..errors import ConfigError
from ..wcs import WCS_KEYS, WCSSource, jacobian_error
from .distributions import distribution_from_config


def wcs_source_from_config(spec) -> WCSSource:
    """Parse ``target.wcs: {dudx, dudy, dvdx, dvdy}`` (arcsec per pixel; each a number,
    ``{uniform: [a, b]}``, ``{normal: [mu, sigma]}`` or a catalogue column name).

    Raises
    ------
    ConfigError
        Naming the key: not a mapping, a key missing or unknown, a bad value, a fixed Jacobian
        that is singular.
    """
    if not isinstance(spec, dict):
        raise ConfigError(f"expected a mapping {{dudx, dudy, dvdx, dvdy}} "
                          f"(arcsec per pixel), got {spec!r}", key="target.wcs")
    for key in spec:
        if key not in WCS_KEYS:
            close = difflib.get_close_matches(str(key), WCS_KEYS, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise ConfigError(f"unknown key{hint}; allowed: {', '.join(WCS_KEYS)}", key=f"target.wcs.{key}")
    missing = [k for k in WCS_KEYS if k not in spec]
    if missing:
        raise ConfigError(f"needs all of {', '.join(WCS_KEYS)} (arcsec per pixel); "
                          f"missing {', '.join(missing)}", key="target.wcs")
    params = {k: distribution_from_config(f"target.wcs.{k}", spec[k], columns=True) for k in WCS_KEYS}
    source = WCSSource(params)
    if source.fixed:
        why = jacobian_error(source.typical())
        if why:
            raise ConfigError(f"{why}", key="target.wcs")
    return source
