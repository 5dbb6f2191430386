"""Primitive checks of configuration values, each failure a ConfigError naming its key."""

from __future__ import annotations

import difflib
import math
from typing import Any

from ..errors import UNSET, ConfigError


def fail(key: str, message: str, value: Any = UNSET) -> None:
    """Raise the ConfigError of ``key``: ``message``, and ``, got VALUE`` where a value is given."""
    got = "" if value is UNSET else f", got {value!r}"
    raise ConfigError(f"{message}{got}", key=key, value=value)


def check_keys(section: str, mapping: Any, allowed: list[str]) -> dict:
    """A copy of ``mapping`` (None: empty) after checking that it is a mapping of ``allowed`` keys only
    (an unknown key is named in full, ``section.key``, with the closest allowed one)."""
    if mapping is None:
        return {}
    if not isinstance(mapping, dict):
        raise ConfigError(f"expected a mapping, got {type(mapping).__name__!r}", key=section or "<top level>",
                          value=mapping)
    for key in mapping:
        if key not in allowed:
            name = f"{section}.{key}" if section else str(key)
            close = difflib.get_close_matches(str(key), allowed, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise ConfigError(f"unknown key{hint}; allowed: {', '.join(allowed)}", key=name)
    return dict(mapping)


def number(key: str, value: Any, *, positive: bool = False, finite: bool = True) -> float:
    """``value`` as a float, checked to be a number (not a bool), finite and, optionally, > 0."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        fail(key, "must be a number", value)
    value = float(value)
    if finite and not math.isfinite(value):
        fail(key, "must be finite", value)
    if positive and value <= 0:
        fail(key, "must be positive", value)
    return value


def integer(key: str, value: Any, minimum: int) -> int:
    """``value`` checked to be an integer (not a bool) >= ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        fail(key, f"must be an integer >= {minimum}", value)
    return int(value)
