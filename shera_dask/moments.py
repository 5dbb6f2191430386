"""Compatibility module: the measurement now lives in :mod:`shera_dask.measurement`.

``from shera_dask.moments import measure, measure_arrays, FLAGS, ...`` keeps
working, as do the module's former internal names (looked up in the
sub-package's modules).  Setting an attribute here sets it in the module that
defines it, so a switch such as ``_SHORTEN_LINEAR_AXES`` still takes effect;
patch the defining module itself where the old value must be restored
(pytest's monkeypatch restores from the target's own ``__dict__``).
"""

from __future__ import annotations

import sys
import types

from shera_dask.measurement import KEYS, adaptive, api, corrections, estimators, flags, hsm, regauss
from shera_dask.measurement.adaptive import adaptive_moments
from shera_dask.measurement.api import measure, measure_arrays
from shera_dask.measurement.flags import FLAG_DOC, FLAGS, VARIABLES

__all__ = ["FLAGS", "FLAG_DOC", "VARIABLES", "KEYS", "measure", "measure_arrays", "adaptive_moments"]

_SOURCES = (api, hsm, regauss, corrections, adaptive, estimators, flags)
# former private names whose implementation was renamed
_RENAMED = {"_shear_compose": corrections.shear_compose, "_prepare": api._prepare}


class _Forwarding(types.ModuleType):
    def __getattr__(self, name):
        if name in _RENAMED:
            return _RENAMED[name]
        for mod in _SOURCES:
            if name in vars(mod):
                return vars(mod)[name]
        raise AttributeError(f"module 'shera_dask.moments' has no attribute {name!r}")

    def __setattr__(self, name, value):
        for mod in _SOURCES:
            if name in vars(mod):
                setattr(mod, name, value)
                return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Forwarding
