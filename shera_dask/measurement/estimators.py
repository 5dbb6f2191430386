"""Estimators as data: the built-in HSM estimators and "module:function" plugins.

An estimator is a function of ``(images, psfs, sky variances)`` returning
per-image arrays; calibration only needs to know whether its estimate is a
*shear* (its mean estimates g), a *distortion* (responsivity applies) or a
*metacal* estimate (a distortion with its own response matrix R per image).
:func:`resolve_estimator` turns a name, a ``"module:function"`` path or a
configuration mapping into an :class:`Estimator`; :func:`run_plugin` calls a
plugin under the contract of ``docs/estimators.md`` and turns everything
that breaks it into per-image flags instead of exceptions.
"""

from __future__ import annotations

import importlib
import logging
import re
import threading
from collections.abc import Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from .flags import FLAGS
from .hsm import HSM_KINDS
from .metacal import metacal_options

__all__ = ["Estimator", "KINDS", "PLUGIN_KINDS", "BUILTIN_KINDS", "resolve_estimator", "load_function", "run_plugin", "PLUGIN_STANDARD_KEYS",
           "plugin_problems"]

log = logging.getLogger("shera_dask.measurement")

#: What an estimate can be ("metacal": the built-in metacal estimator's, e with R11..R22 beside it).
KINDS = ("shear", "distortion", "metacal")
#: What a plugin's estimate can be.
PLUGIN_KINDS = ("shear", "distortion")
#: The built-in estimators and their kinds.
BUILTIN_KINDS = {**HSM_KINDS, "metacal": "metacal"}
#: Keys every plugin result has in the store (NaN where the plugin does not return them).
PLUGIN_STANDARD_KEYS = ("e1", "e2", "weight", "sigma_e", "R2")
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_\-]*$")
_logged: set = set()


@dataclass(frozen=True)
class Estimator:
    """One shape estimator of a run.

    Attributes
    ----------
    name : str
        Store group ``measurements/<name>`` and the name ``fit --estimator`` takes.
    kind : {"shear", "distortion", "metacal"}
        What ``e1, e2`` estimate.
    function : str or None
        ``"package.module:function"`` of a plugin; None for a built-in estimator.
    options : dict
        Keyword arguments passed to a plugin, or the metacal estimator's options
        (``step``, ``psf_kind``, ``fixnoise``, ``seed``).
    builtin_name : str or None
        Which built-in a built-in estimator is (``regauss``, ``ksb``, ``bj``, ``linear``,
        ``metacal``); its ``name`` (the group) may differ, e.g. two metacal estimators
        with other steps.  Defaults to ``name``; None for a plugin.
    """

    name: str
    kind: str
    function: str | None = None
    options: dict = field(default_factory=dict)
    builtin_name: str | None = None

    def __post_init__(self):
        if self.function is None and self.builtin_name is None:
            object.__setattr__(self, "builtin_name", self.name)

    @property
    def builtin(self) -> bool:
        return self.function is None

    def to_dict(self) -> dict:
        d = {"name": self.name, "kind": self.kind}
        if self.function is not None:
            d["function"] = self.function
            d["options"] = dict(self.options)
        else:
            if self.builtin_name != self.name:
                d["builtin"] = self.builtin_name
            if self.options:
                d["options"] = dict(self.options)
        return d


def resolve_estimator(spec, *, name=None, kind=None, options=None) -> Estimator:
    """An :class:`Estimator` from a built-in name, a ``"module:function"`` path or a mapping.

    Parameters
    ----------
    spec : str, Mapping or Estimator
        ``"regauss"``, ``"ksb"``, ``"bj"``, ``"linear"``, ``"metacal"`` (any case); a plugin path
        ``"package.module:function"``; or ``{name, function, kind, options}`` as in
        the run configuration (``{name: ksb}`` alone names a built-in;
        ``{name: mc2, builtin: metacal}`` is the built-in metacal under the group name ``mc2``).
    name, kind, options
        Override the name (the store group; default: the built-in's, or the plugin
        function's; a built-in named by ``spec`` keeps being that built-in),
        the kind (default: the built-in's; ``"distortion"`` for a plugin) and
        the options (a plugin's, or metacal's: see
        :data:`shera_dask.measurement.metacal.METACAL_OPTIONS`).

    Raises
    ------
    InputError
        Unknown built-in, malformed path, invalid name or kind, a kind that
        contradicts a built-in, options given to an HSM built-in, a bad metacal option.
    """
    if isinstance(spec, Estimator):
        d = spec.to_dict()
    elif isinstance(spec, Mapping):
        unknown = set(spec) - {"name", "builtin", "function", "kind", "options"}
        if unknown:
            raise InputError(f"estimator entry has unknown keys {sorted(unknown)}; "
                             "allowed: name, builtin, function, kind, options")
        d = dict(spec)
        if d.get("builtin") is not None and d.get("function") is not None:
            raise InputError("an estimator entry names either a built-in ('builtin') or a plugin ('function'), "
                             "not both")
    elif isinstance(spec, str):
        d = {"function": spec} if ":" in spec else {"builtin": spec}
    else:
        raise InputError(f"an estimator is a name, a 'module:function' string or a mapping; got {spec!r}")
    function = d.get("function")
    given_name = name if name is not None else d.get("name")
    kind = kind if kind is not None else d.get("kind")
    opts = dict(options if options is not None else (d.get("options") or {}))
    if function is None:
        which = d.get("builtin") if d.get("builtin") is not None else given_name
        if which is None:
            raise InputError("estimator entry needs a name (a built-in) or a function ('module:function')")
        builtin = str(which).lower()
        if builtin not in BUILTIN_KINDS:
            raise InputError(f"unknown estimator {which!r}: built-ins are {', '.join(BUILTIN_KINDS)}; "
                             "a plugin is given as 'package.module:function'")
        # the group name: the built-in's own unless another one is given
        group = builtin if given_name is None or str(given_name).lower() == builtin else _check_name(given_name)
        if kind is not None and kind != BUILTIN_KINDS[builtin]:
            raise InputError(f"estimator {builtin!r} is a {BUILTIN_KINDS[builtin]} estimator, not {kind!r}")
        if builtin == "metacal":
            return Estimator(group, "metacal", options=metacal_options(opts), builtin_name=builtin)
        if opts:
            raise InputError(f"built-in estimator {builtin!r} takes no options; got {sorted(opts)}")
        return Estimator(group, HSM_KINDS[builtin], builtin_name=builtin)
    if not isinstance(function, str) or not re.match(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$", function):
        raise InputError(f"plugin function must be 'package.module:function'; got {function!r}")
    if given_name is None:
        given_name = function.rsplit(":", 1)[1]
    if kind is None:
        kind = "distortion"
    if kind not in PLUGIN_KINDS:
        raise InputError(f"a plugin estimator's kind must be 'shear' or 'distortion'; got {kind!r}"
                         + (" (kind 'metacal' is the built-in metacal estimator's)" if kind == "metacal" else ""))
    if not isinstance(opts, dict) or not all(isinstance(k, str) for k in opts):
        raise InputError(f"plugin options must be a mapping of names to values; got {opts!r}")
    return Estimator(_check_name(given_name), kind, function, opts)


def _check_name(name) -> str:
    if not isinstance(name, str) or not _NAME.match(name):
        raise InputError(f"estimator name must be letters, digits, '_' or '-' (a store group); got {name!r}")
    return name


def load_function(path: str):
    """Import the plugin ``"package.module:function"``; :class:`InputError` if it cannot be."""
    module, _, attr = path.partition(":")
    try:
        mod = importlib.import_module(module)
    except Exception as err:
        raise InputError(f"cannot import estimator module {module!r} ({type(err).__name__}: {err}); "
                         "install its package or put its folder on PYTHONPATH (also on the workers)") from None
    fn = getattr(mod, attr, None)
    if not callable(fn):
        raise InputError(f"estimator module {module!r} has no function {attr!r}")
    return fn


class _Collector(threading.local):
    messages: dict | None = None


_collector = _Collector()


@contextmanager
def plugin_problems():
    """Collect what the plugins called inside do against the contract, instead of logging it.

    Yields a dict whose keys become the one-line messages (``estimator NAME: what (consequence)``),
    in order of first occurrence, each once.  The workflow's and ``measure``'s tasks collect them
    and return them to the client, which says each once however many workers saw it.  Per thread:
    the tasks of one worker do not mix.
    """
    previous = _collector.messages
    _collector.messages = messages = {}
    try:
        yield messages
    finally:
        _collector.messages = previous


def _log_once(name, message, consequence="images flagged ESTIMATOR_ERROR"):
    if _collector.messages is not None:
        _collector.messages.setdefault(f"estimator {name}: {message} ({consequence})", None)
        return
    key = (name, message)
    if key not in _logged:
        _logged.add(key)
        log.warning("estimator %s: %s (%s; further occurrences not logged)", name, message, consequence)


class _Broken(Exception):
    """A start-up call broke the contract (``run_plugin(strict=True)``)."""


def _broken(strict: bool, name, message, consequence="images flagged ESTIMATOR_ERROR"):
    if strict:
        raise _Broken(message)
    _log_once(name, message, consequence)


def run_plugin(estimator: Estimator, images, psfs, sky_variance, extra_keys=None, *, strict=False):
    """Call a plugin on a stack under the contract; never raises for what the plugin does.

    Parameters
    ----------
    estimator : Estimator
        A plugin (``estimator.function`` set).
    images : ndarray (n, ny, nx)
        Images in counts (a float64 copy is passed).
    psfs : ndarray (n, py, px)
        Each image's PSF (passed as float64 normalised to unit sum).
    sky_variance : ndarray (n,)
        Sky variance per pixel, counts^2.
    extra_keys : sequence of str, optional
        If given, the result has exactly ``PLUGIN_STANDARD_KEYS + extra_keys``
        (NaN where missing; other returned keys are dropped, logged once).
    strict : bool
        Raise :class:`InputError` instead of flagging when the plugin raises, returns no
        mapping with ``e1`` and ``e2``, or returns them (or ``flag``) in the wrong shape: the
        start-up call (:func:`plugin_keys`), where that is an error of the run, not of an image.

    Returns
    -------
    dict of (n,) arrays
        ``e1, e2, weight, sigma_e, R2`` (float64, NaN where not returned),
        everything else the plugin returned (float64), ``plugin_flag`` (int64,
        the plugin's own flag, 0 if it returned none) and ``flag`` (uint32:
        ``ESTIMATOR_ERROR`` where the contract was broken, ``ESTIMATOR_FLAGGED``
        where the plugin flagged the image).  e1/e2 are NaN wherever ``flag`` is set.
    """
    n = images.shape[0]
    name = estimator.name
    out = {k: np.full(n, np.nan) for k in PLUGIN_STANDARD_KEYS}
    out["plugin_flag"] = np.zeros(n, dtype=np.int64)
    out["flag"] = np.zeros(n, dtype=np.uint32)
    for k in extra_keys or ():
        out[k] = np.full(n, np.nan)
    if n == 0:
        return out
    err = FLAGS["ESTIMATOR_ERROR"]
    imgs = np.array(images, dtype=np.float64, copy=True)
    p = np.array(psfs, dtype=np.float64, copy=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        p /= p.sum(axis=(1, 2), keepdims=True)
    sky = np.array(np.broadcast_to(np.asarray(sky_variance, dtype=np.float64), (n,)))
    try:
        fn = load_function(estimator.function)
        res = fn(imgs, p, sky, **estimator.options)
    except Exception as exc:  # a plugin's failure is the images' flag, not the run's
        _broken(strict, name, f"raised {type(exc).__name__}: {' '.join(str(exc).split())}")
        out["flag"][:] = err
        return out
    if not isinstance(res, Mapping) or "e1" not in res or "e2" not in res:
        what = type(res).__name__ if not isinstance(res, Mapping) else f"keys {sorted(map(str, res))}"
        _broken(strict, name, f"must return a mapping with at least 'e1' and 'e2'; returned {what}")
        out["flag"][:] = err
        return out
    values = {}
    for k, v in res.items():
        try:
            a = np.asarray(v)
            ok_dtype = a.dtype.kind in "biuf"
        except Exception:
            ok_dtype = False
        if not ok_dtype or a.shape != (n,):
            problem = f"{k!r} has shape {getattr(a, 'shape', '?')} dtype {getattr(a, 'dtype', '?')}"
            if k in ("e1", "e2", "flag"):
                _broken(strict, name, f"returned {problem}; expected numbers of shape ({n},)")
                out["flag"][:] = err
                return out
            _log_once(name, f"returned {problem}; expected shape ({n},)", "that output dropped")
            continue
        values[str(k)] = a
    flagged = np.zeros(n, dtype=bool)
    if "flag" in values:
        pf = values.pop("flag")
        if pf.dtype.kind == "f" and not np.all(np.isfinite(pf)):
            _log_once(name, "returned a non-finite flag: those images flagged")
            out["flag"][~np.isfinite(pf)] |= err
            pf = np.where(np.isfinite(pf), pf, 0)
        out["plugin_flag"] = pf.astype(np.int64)
        flagged = out["plugin_flag"] != 0
        out["flag"][flagged] |= FLAGS["ESTIMATOR_FLAGGED"]
    for k, a in values.items():
        if extra_keys is not None and k not in out:
            _log_once(name, f"returned {k!r}, which the store has no variable for", "that output dropped")
            continue
        out[k] = a.astype(np.float64)
    bad = ~flagged & ~(np.isfinite(out["e1"]) & np.isfinite(out["e2"]))
    if bad.any():
        _log_once(name, "returned non-finite e1/e2 for an image it did not flag")
        out["flag"][bad] |= err
    dead = out["flag"] != 0
    out["e1"][dead] = np.nan
    out["e2"][dead] = np.nan
    return out


def plugin_keys(estimator: Estimator, psf_image) -> tuple:
    """The extra (non-standard) keys a plugin returns, found by calling it on two round
    Gaussian test images convolved with nothing but drawn on the PSF's grid; raises
    :class:`InputError` if the plugin cannot be imported, raises on them (a misspelt option's
    TypeError, say) or returns no ``e1``, ``e2`` of their shape: such a plugin would fail on
    every image, so the run or ``measure`` refuses it before anything is written."""
    load_function(estimator.function)
    psf_image = np.asarray(psf_image, dtype=float)
    py, px = psf_image.shape[-2:]
    y, x = np.mgrid[:py, :px]
    r2 = (x - 0.5 * (px - 1)) ** 2 + (y - 0.5 * (py - 1)) ** 2
    img = 1e4 * np.exp(-0.5 * r2 / max(4.0, 0.01 * px * py)) + np.zeros((2, py, px))
    psfs = np.broadcast_to(psf_image.reshape((-1, py, px))[0], (2, py, px))
    try:
        with plugin_problems():  # said by the run or measure once, not logged here
            res = run_plugin(estimator, img, psfs, np.ones(2), strict=True)
    except _Broken as exc:
        raise InputError(f"plugin estimator {estimator.name!r} ({estimator.function}) failed on its start-up "
                         f"test images: {exc}") from None
    std = set(PLUGIN_STANDARD_KEYS) | {"flag", "plugin_flag"}
    return tuple(k for k in res if k not in std)
