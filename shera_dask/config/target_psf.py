"""The ``target.psf`` section: a specification turned into the source of each galaxy's target PSF.

One global PSF (``kind`` stamp / gaussian / moffat / kolmogorov: :func:`target_psf_from_config`),
one stamp per galaxy (``per_galaxy``), an analytic PSF drawn per galaxy (``population``) or a
survey's PSF model (``psfex``, ``piff``): :func:`psf_source_from_config` checks the mapping, every
failure a :class:`~shera_dask.errors.ConfigError` naming its key, and builds the
:class:`~shera_dask.psf_source.PSFSource` of :mod:`shera_dask.survey` and
:mod:`shera_dask.psf_models`.  Checks that need the catalogue (its columns, a model's chips) are
the sources' own (:meth:`~shera_dask.psf_source.PSFSource.check`), run on the client before any work.
"""

from __future__ import annotations

import difflib
import math
import warnings
from pathlib import Path

import numpy as np

from ..catalog import bundled_path, parse_path_hdu, read_stamp
from ..distributions import Distribution
from ..errors import ConfigError, DataError, InputError, SheraError
from ..psf import ANALYTIC_PSFS, StampPSF, TargetPSF
from ..psf_models import (
    PIFF_KEYS,
    PSFEX_KEYS,
    PiffPSF,
    Positions,
    PSFExPSF,
    import_piff,
    read_piff,
)
from ..psf_source import PSFSource
from ..psfex import read_psfex
from ..stamps import stamp_pedestal
from ..survey import (
    MODEL_KINDS,
    PER_GALAXY_KINDS,
    POPULATION_PARAMETERS,
    PerGalaxyPSF,
    PopulationPSF,
    SharedPSF,
)
from .checks import fail, number
from .defaults import BUNDLED_PREFIX
from .distributions import distribution_from_config

#: numeric keys of a target PSF specification (target_psf_from_config) and whether they must be > 0
_PSF_NUMBERS = {"fwhm": True, "scale": True, "beta": True, "bias": False, "g1": False, "g2": False}


def _check_psf_values(section: str, spec: dict) -> None:
    """Type checks of a PSF mapping's values, each failure naming its key (``target.psf.fwhm``).

    A ``population`` PSF's parameters may be distributions: :func:`psf_source_from_config` checks those.
    """
    per_galaxy = str(spec.get("kind", "")).lower() == "population"
    for key, positive in _PSF_NUMBERS.items():
        if key in spec and not (per_galaxy and isinstance(spec[key], dict)):
            number(f"{section}.{key}", spec[key], positive=positive)
    for key in ("kind", "path"):
        if key in spec and not isinstance(spec[key], str):
            fail(f"{section}.{key}", "must be a string", spec[key])


def _warn_on_pedestal(psf) -> None:
    """Warn when a target PSF stamp still carries a soft bias (``target.psf.bias`` forgotten)."""
    array = getattr(psf, "array", None)
    if array is not None and stamp_pedestal(array) is not None:
        warnings.warn(f"config key 'target.psf': the stamp {getattr(psf, 'name', '')} sits on a constant pedestal "
                      f"({stamp_pedestal(array) / max(float(array.max()), 1e-300):.1%} of its peak at the border); "
                      "give its soft bias as target.psf.bias (1000 for SDSS psField stamps)", UserWarning, stacklevel=3)


def target_psf_from_config(spec: dict) -> TargetPSF:
    """Build a target PSF from a configuration mapping.

    Parameters
    ----------
    spec : dict
        ``{"kind": "stamp", "path": "file.fits[:HDU]", "scale": 0.396, "bias": 1000}`` or
        ``{"kind": "gaussian"|"kolmogorov"|"moffat", "fwhm": arcsec, "scale": arcsec/pixel,
        "beta": 3.5 (moffat only), "g1": 0.0, "g2": 0.0}`` (``g1, g2``: the PSF's
        reduced shear, GalSim's sign convention).  A stamp ``path`` may name a bundled file as
        ``bundled:shera/<file>.fits``.

    Raises
    ------
    ConfigError
        For an unknown kind, a missing or non-positive value, or an unknown key.
    """
    spec = dict(spec)
    kind = str(spec.pop("kind", "")).lower()
    _check_psf_keys(kind, spec)  # first: a misspelt 'fhwm' is what to fix, not the 'fwhm' it leaves missing
    try:
        scale = float(spec.pop("scale"))
    except KeyError:
        raise ConfigError("target PSF: 'scale' (target pixel scale in arcsec/pixel) is required") from None
    except (TypeError, ValueError):
        raise ConfigError("target PSF: 'scale' must be a number (arcsec/pixel)") from None
    if kind == "stamp":
        if "path" not in spec:
            raise ConfigError("target PSF of kind 'stamp' needs a 'path' (FITS file[:HDU])")
        text = str(spec.pop("path"))
        if text.startswith(BUNDLED_PREFIX):
            text = str(bundled_path(text[len(BUNDLED_PREFIX):]))
        path, hdu = parse_path_hdu(text)
        bias = float(spec.pop("bias", 0.0))
        if spec:
            raise ConfigError(f"target PSF (stamp): unknown keys {sorted(spec)}")
        return StampPSF(read_stamp(path, hdu), scale, bias=bias, name=f"{path}:{hdu}")
    if kind in ANALYTIC_PSFS:
        if "fwhm" not in spec:
            raise ConfigError(f"target PSF of kind {kind!r} needs 'fwhm' (arcsec)")
        kwargs = {"scale": scale}
        for key in ("fwhm", "g1", "g2") + (("beta",) if kind == "moffat" else ()):
            if key in spec:
                value = spec.pop(key)
                if isinstance(value, bool) or not isinstance(value, (int, float, np.number)):
                    raise ConfigError(f"target PSF ({kind}): '{key}' must be a number, got {value!r}")
                kwargs[key] = float(value)
        try:
            return ANALYTIC_PSFS[kind](**kwargs)
        except InputError as exc:
            raise ConfigError(str(exc)) from None
    raise ConfigError(f"target PSF: unknown kind {kind!r}; use one of stamp, {', '.join(ANALYTIC_PSFS)}")


def _check_psf_keys(kind: str, spec) -> None:
    """ConfigError naming the first keys of ``spec`` (``kind`` popped) that a target PSF of ``kind``
    does not know, with the closest known key; any kind's keys where the kind is not one of these."""
    keys = {"stamp": ["scale", "path", "bias"], "gaussian": ["scale", "fwhm", "g1", "g2"],
            "kolmogorov": ["scale", "fwhm", "g1", "g2"], "moffat": ["scale", "fwhm", "beta", "g1", "g2"]}
    allowed = keys.get(kind) or list(dict.fromkeys(k for v in keys.values() for k in v))
    unknown = [str(key) for key in spec if key not in allowed]
    if unknown:
        close = difflib.get_close_matches(unknown[0], allowed, n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise ConfigError(f"target PSF{f' ({kind})' if kind in keys else ''}: unknown key "
                          f"{', '.join(map(repr, unknown))}{hint}; allowed: kind, {', '.join(allowed)}")


def psf_source_from_config(spec: dict, *, pixel_scale: float | None = None, stamp_size: int = 41) -> PSFSource:
    """Build the PSF source of a ``target.psf`` mapping (global, per_galaxy, population, psfex or piff).

    Parameters
    ----------
    spec : dict
        The ``target.psf`` mapping.
    pixel_scale : float, optional
        Given when ``target.wcs`` sets the pixel geometry: then ``spec`` must not have a
        ``scale`` and this representative pixel scale (arcsec) stands in for it (each galaxy's
        PSF is put in its own pixel frame, :func:`shera_dask.wcs.in_pixel_frame`).
    stamp_size : int
        Output stamp side (the stamp a Piff model is drawn on).

    Raises
    ------
    ConfigError
        For an invalid specification (checks needing the catalogue are in :meth:`PSFSource.check`).
    """
    spec = dict(spec)
    kind = str(spec.get("kind", "")).lower()
    if pixel_scale is not None:
        if "scale" in spec:
            raise ConfigError("target.wcs gives the pixel geometry (a local Jacobian "
                              "per galaxy); drop target.psf.scale", key="target.psf.scale")
        if kind not in MODEL_KINDS:
            spec["scale"] = float(pixel_scale)
    if kind == "psfex":
        return psfex_source_from_config(spec, scale_given=pixel_scale is None)
    if kind == "piff":
        if "scale" in spec:
            raise ConfigError("a Piff model has its own WCS (or give target.wcs); "
                              "drop target.psf.scale", key="target.psf.scale")
        return piff_source_from_config(spec, stamp_size=stamp_size)
    if kind not in PER_GALAXY_KINDS:
        return SharedPSF(target_psf_from_config(spec))
    spec.pop("kind")
    try:
        scale = float(spec.pop("scale"))
    except KeyError:
        raise ConfigError(f"target PSF ({kind}): 'scale' (target pixel scale in arcsec/pixel) is required") from None
    except (TypeError, ValueError):
        raise ConfigError(f"target PSF ({kind}): 'scale' must be a number (arcsec/pixel)") from None
    if not (scale > 0 and math.isfinite(scale)):
        raise ConfigError(f"target PSF ({kind}): 'scale' must be positive, got {scale}")
    if kind == "per_galaxy":
        if "path" not in spec:
            raise ConfigError("target PSF of kind 'per_galaxy' needs a 'path' (FITS cube or HDUs with IDENT)")
        path = str(spec.pop("path"))
        bias = spec.pop("bias", 0.0)
        if isinstance(bias, bool) or not isinstance(bias, (int, float)):
            raise ConfigError(f"target PSF (per_galaxy): 'bias' must be a number, got {bias!r}")
        if spec:
            raise ConfigError(f"target PSF (per_galaxy): unknown keys {sorted(spec)}")
        if not Path(path).is_file():
            raise ConfigError(f"target PSF (per_galaxy): file {path!r} not found")
        source = PerGalaxyPSF(path, scale, float(bias))
        try:
            source.file_index()
        except (OSError, DataError) as exc:
            raise ConfigError(f"target PSF (per_galaxy): {exc}") from None
        return source
    profile = str(spec.pop("profile", "")).lower()
    if profile not in ANALYTIC_PSFS:
        raise ConfigError(f"target PSF (population): 'profile' must be one of {', '.join(ANALYTIC_PSFS)}, "
                          f"got {profile!r}")
    allowed = [p for p in POPULATION_PARAMETERS if p != "beta" or profile == "moffat"]
    unknown = sorted(set(spec) - set(allowed))
    if unknown:
        raise ConfigError(f"target PSF (population, {profile}): unknown keys {unknown}; allowed: {', '.join(allowed)}")
    if "fwhm" not in spec:
        raise ConfigError("target PSF (population): 'fwhm' (a number or a distribution, arcsec) is required")
    params = {name: distribution_from_config(f"target.psf.{name}", spec[name]) for name in allowed if name in spec}
    source = PopulationPSF(profile, scale, params)
    # the typical member must be a valid PSF (a uniform range must be, at both ends)
    corners = [{n: d.typical for n, d in params.items()}]
    for name, dist in params.items():
        if dist.kind == "uniform":
            corners += [{**corners[0], name: bound} for bound in dist.params]
    for values in corners:
        try:
            ANALYTIC_PSFS[profile](scale=scale, **values)
        except InputError as exc:
            raise ConfigError(f"target PSF (population): {exc}") from None
    return source


def _positions_from_spec(spec: dict, kind: str) -> Positions:
    missing = [k for k in ("x", "y") if k not in spec]
    if missing:
        raise ConfigError(f"a {kind} model needs the galaxy positions "
                          f"{' and '.join(missing)} (a number, {{uniform: [lo, hi]}}, {{normal: [mu, sigma]}} or a "
                          "catalogue column, in the model's pixel coordinates)", key="target.psf")
    return Positions(distribution_from_config("target.psf.x", spec["x"], columns=True),
                     distribution_from_config("target.psf.y", spec["y"], columns=True))


def _path_from_spec(spec: dict, kind: str) -> str:
    if "path" not in spec:
        raise ConfigError(f"a {kind} model needs a 'path' (the model file)", key="target.psf")
    path = spec["path"]
    if not isinstance(path, str) or not path.strip():
        raise ConfigError(f"must be a file name, got {path!r}", key="target.psf.path")
    if not Path(path).is_file():
        raise ConfigError(f"{kind} model {path!r} not found", key="target.psf.path")
    return path


def _check_model_keys(spec: dict, allowed, kind: str) -> None:
    for key in spec:
        if key not in allowed:
            close = difflib.get_close_matches(str(key), allowed, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise ConfigError(f"unknown key for a {kind} model{hint}; "
                              f"allowed: {', '.join(allowed)}", key=f"target.psf.{key}")


def psfex_source_from_config(spec: dict, *, scale_given: bool = True) -> PSFExPSF:
    """The :class:`PSFExPSF` of ``{kind: psfex, path, x, y, scale}`` (``scale`` absent when ``target.wcs`` is given)."""
    spec = dict(spec)
    _check_model_keys(spec, PSFEX_KEYS, "psfex")
    path = _path_from_spec(spec, "psfex")
    positions = _positions_from_spec(spec, "psfex")
    scale = math.nan
    if scale_given:
        scale = _scale_of(spec, "psfex")
    try:
        read_psfex(path)
    except DataError as exc:
        raise ConfigError(str(exc), key="target.psf.path") from None
    return PSFExPSF(path, positions, scale)


def _scale_of(spec: dict, kind: str) -> float:
    if "scale" not in spec:
        raise ConfigError(f"a {kind} model needs 'scale' (the image pixel scale in "
                          "arcsec/pixel) or a target.wcs", key="target.psf")
    value = spec["scale"]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (value > 0 and math.isfinite(value)):
        raise ConfigError(f"must be a positive number (arcsec/pixel), got {value!r}", key="target.psf.scale")
    return float(value)


def piff_source_from_config(spec: dict, *, stamp_size: int) -> PiffPSF:
    """The :class:`PiffPSF` of ``{kind: piff, path, x, y, chipnum}`` (ConfigError naming the extra without piff)."""
    spec = dict(spec)
    _check_model_keys(spec, PIFF_KEYS, "piff")
    path = _path_from_spec(spec, "piff")
    positions = _positions_from_spec(spec, "piff")
    chipnum = None
    if "chipnum" in spec:
        value = spec["chipnum"]
        if isinstance(value, bool) or not isinstance(value, (int, str)) or (isinstance(value, str) and not value):
            raise ConfigError(f"must be an integer or a catalogue column, got {value!r}", key="target.psf.chipnum")
        chipnum = Distribution("column", (value,)) if isinstance(value, str) else Distribution("fixed", (int(value),))
    try:
        import_piff()
    except InputError as exc:
        raise ConfigError(str(exc), key="target.psf") from None
    try:
        psf = read_piff(path)
    except DataError as exc:
        raise ConfigError(str(exc), key="target.psf.path") from None
    extra = [k for k in getattr(psf, "interp_property_names", ()) if k not in ("x", "y", "u", "v")]
    if extra:
        raise ConfigError(f"Piff model {path!r} interpolates in {extra} as well as the position; only "
                          "position-dependent models can be drawn per galaxy", key="target.psf.path")
    source = PiffPSF(path, positions, chipnum, int(stamp_size))
    if chipnum is not None and chipnum.kind == "fixed":
        try:
            source.chip(chipnum.params[0])
        except InputError as exc:
            raise ConfigError(str(exc), key="target.psf.chipnum") from None
    elif chipnum is None and len(psf.wcs) != 1:
        chips = [int(c) if isinstance(c, (int, np.integer)) else c for c in psf.wcs]
        raise ConfigError(f"Piff model {path!r} covers chips {chips}; "
                          "give the chip (a number or a catalogue column)", key="target.psf.chipnum")
    return source


def target_psf_source(target) -> PSFSource:
    """The PSF source of a run's ``target:`` section (a :class:`shera_dask.config.TargetConfig`).

    ``target.psf`` as :func:`psf_source_from_config` reads it, with a bundled stamp path
    (``bundled:shera/<file>.fits``) resolved and, where ``target.wcs`` sets the pixel
    geometry, a representative pixel scale standing in for ``target.psf.scale``.  Warns when a
    global stamp still sits on a constant pedestal.

    Raises
    ------
    ConfigError
        Naming its key under ``target.psf``.
    """
    spec = dict(target.psf)
    if str(spec.get("kind", "")).lower() not in PER_GALAXY_KINDS:  # those have their own value forms
        _check_psf_values("target.psf", spec)
    path = spec.get("path")
    if isinstance(path, str) and path.startswith(BUNDLED_PREFIX):
        spec["path"] = str(bundled_path(path[len(BUNDLED_PREFIX):]))
    pixel_scale = None
    if target.wcs is not None:
        # a stand-in for the pixel scale: each galaxy's PSF is put on its own grid (wcs.in_pixel_frame)
        pixel_scale = target.scale if math.isfinite(target.scale) and target.scale > 0 else 1.0
    try:
        source = psf_source_from_config(spec, pixel_scale=pixel_scale, stamp_size=target.stamp_size)
    except ConfigError as exc:
        # the PSF model parsers name their keys in full (target.psf.path); the analytic and
        # per-galaxy parsers word the error as the PSF's and leave the key to this caller
        raise (exc if exc.key is not None else exc.under("target.psf")) from None
    except SheraError as exc:
        raise ConfigError(str(exc), key="target.psf") from None
    if source.shared:
        _warn_on_pedestal(source.target)
    return source
