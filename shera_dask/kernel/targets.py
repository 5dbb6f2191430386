"""Canonical target PSFs: one object per target content, on which the kernel's caches are kept.

The kernel caches frequency plans (:mod:`.reconvolution`) and wrap
corrections (:mod:`.wrap`) per target object, and each target caches its own
transforms; :func:`canonical_target` maps equal targets to the first one seen,
so a new but equal target per call reuses all of them.
"""

from __future__ import annotations

import hashlib
import threading

import numpy as np

from ..psf import TargetPSF

#: targets kept by :func:`canonical_target` (with their cached transforms, moments and plans)
CANONICAL_TARGETS = 8
_CANONICAL: dict = {}
_CANONICAL_IDS: dict = {}  # id -> the canonical targets themselves (which keeps their ids unique)
_CANONICAL_LOCK = threading.Lock()


def _content_key(target: TargetPSF):
    """A hashable key of everything a target PSF is made of, or None where it cannot be formed.

    The target's type and its public instance attributes: numbers and strings as they are, arrays
    by dtype, shape and a digest of their bytes.  Cached properties (stored on the instance once
    computed, e.g. a stamp's FWHM) and private caches are not content and are skipped.
    """
    cls = type(target)
    items = []
    for name, value in sorted(vars(target).items()):
        # (a value stored under the name of a class descriptor is a computed cache, e.g. a cached_property)
        if name.startswith("_") or hasattr(type(getattr(cls, name, None)), "__get__"):
            continue
        if isinstance(value, np.ndarray):
            # (a digest of the content, not a security measure; sha1 is the fastest hashlib has here)
            digest = hashlib.sha1(np.ascontiguousarray(value).view(np.uint8)).digest()
            items.append((name, value.dtype.str, value.shape, digest))
        elif isinstance(value, (bool, int, float, str, np.number)) or value is None:
            items.append((name, value))
        else:
            return None
    return (cls.__module__, cls.__qualname__, tuple(items))


def canonical_target(target: TargetPSF) -> TargetPSF:
    """The first target seen with the same content as ``target`` (else ``target`` itself, remembered).

    A workflow or a loop over ``simulate`` typically builds a new, equal target object per call
    (e.g. :class:`~shera_dask.psf.StampPSF` from the same SDSS stamp); handing the kernel the
    canonical one reuses everything cached on it -- its transforms, its FWHM (moments) and the
    frequency plans of :func:`_frequency_plan` -- instead of recomputing them every call.  Equal
    content means equal results, so the substitution changes nothing but the speed.  The last
    :data:`CANONICAL_TARGETS` contents are kept.
    """
    if _CANONICAL_IDS.get(id(target)) is target:  # already canonical (targets are not changed after use)
        return target
    key = _content_key(target)
    if key is None:
        return target
    with _CANONICAL_LOCK:
        found = _CANONICAL.pop(key, None)
        if found is None:
            found = target
            if len(_CANONICAL) >= CANONICAL_TARGETS:
                _CANONICAL_IDS.pop(id(_CANONICAL.pop(next(iter(_CANONICAL)))), None)
        _CANONICAL[key] = found  # most recently used last
        _CANONICAL_IDS[id(found)] = found
    return found
