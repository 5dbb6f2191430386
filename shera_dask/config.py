"""The run configuration: typed sections, YAML loading and validation.

A run is described by a :class:`RunConfig`; a YAML file (see ``workflows/``)
maps one to one onto it::

    catalog: bundled            # bundled sample name, or a RealGalaxyCatalog FITS path
    galaxies: null              # only the first N galaxies (null: all)
    target:
      psf: {kind: kolmogorov, fwhm: 0.7, scale: 0.2}
      zeropoint: 30.0           # magnitude of one output count
      mag_offset: -0.03         # catalogue (F814W) -> target band magnitude
      stamp_size: 41            # output stamps, target pixels, one size per run
      wcs: null                 # or {dudx, dudy, dvdx, dvdy}: a local WCS per galaxy (arcsec/pixel)
    shears: [[0.05, 0.0], ...]  # (g1, g2) pairs; default: the 14 of default_shears()
    rotations: [0, 90]          # degrees, counter-clockwise
    noise: {kind: white, variance: 0.52, realizations: 1}
    seed: 20121
    batch_size: null            # galaxies per task and Zarr chunk (null: automatic)
    out: shera-run.zarr
    store: {images: all}        # images kept in the store: all | noiseless | none (measurements always)
    cluster: {kind: local, workers: 2}

Every section has defaults that run as they are: the bundled real COSMOS
sample seen by a deep ground-based survey (:data:`DEEP_TARGET`).  Validation
raises :class:`~shera_dask.errors.ConfigError` with a message naming the bad
key and value.

Sections owned by other modules are validated by them: ``target.psf`` by
:func:`shera_dask.survey.psf_source_from_config` (a global PSF by
:func:`shera_dask.psf.target_psf_from_config`, a PSF model by :mod:`shera_dask.psf_models`),
``target.wcs`` by :func:`shera_dask.wcs.wcs_source_from_config`, per-galaxy noise levels by
:func:`shera_dask.survey.split_noise`, ``noise`` by
:class:`shera_dask.noise.NoiseConfig`, ``cluster`` by
:class:`shera_dask.cluster.ClusterConfig`.
"""

from __future__ import annotations

import copy
import difflib
import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from .errors import UNSET, ConfigError, SheraError


def default_shears() -> tuple[tuple[float, float], ...]:
    """The 14 default (g1, g2) shear pairs, all with ``|g| <= 0.05``.

    Eight pairs of ``|g| = 0.05`` at position angles ``2 phi = 0, 45, ..., 315``
    degrees and six of ``|g| = 0.025`` at ``2 phi = 30, 90, ..., 330`` degrees:
    both components take both signs and several amplitudes, and each set sums
    to zero, so a fitted additive bias ``c`` is not confounded with ``m``.
    The paper (section 9) used 14 pairs without listing them.

    Returns
    -------
    tuple of 14 (g1, g2) tuples, rounded to 1e-6.
    """
    pairs = []
    for amplitude, start, n in ((0.05, 0.0, 8), (0.025, 30.0, 6)):
        for k in range(n):
            angle = math.radians(start + k * 360.0 / n)
            pairs.append((round(amplitude * math.cos(angle), 6), round(amplitude * math.sin(angle), 6)))
    return tuple((g1 + 0.0, g2 + 0.0) for g1, g2 in pairs)  # + 0.0: no negative zeros


#: the default target: a deep ground-based survey (LSST/HSC-like i-band coadd).
#: Kolmogorov seeing of FWHM 0.7" (LSST-like) sampled at 0.2" pixels.  The kernel's
#: band-limit bound (largest pixel error / flux from the frequencies where the division
#: by the COSMOS filter is not undone) is at most 1e-10 for the 107 bundled galaxies
#: and the 14 default shears (tolerance 1e-7), and against GalSim truth with real Tiny
#: Tim PSFs the images agree to |de| < 3e-6.  Counts are in arbitrary coadd
#: units with a zeropoint of 30 (a galaxy of i = 30 gives one count); white sky
#: noise of variance 0.52 counts^2 per pixel puts the 5-sigma point-source depth at
#: i = 26.8: F_5 = 10**(-0.4 (26.8 - 30)) = 19.05 counts and, for optimal
#: (PSF-weighted) photometry, sigma_F^2 = sigma_pix^2 * 4 pi sigma_psf^2 with
#: sigma_psf = 0.7 / 2.355 / 0.2 = 1.486 pixels, so sigma_pix^2 = (19.05/5)^2 / 27.76.
#: stamp_size 41: the section 4.1 rule L = 11 sqrt((1.5 r_half)^2 + (FWHM/2.35)^2)
#: applied to the bundled sample gives a median of 25 and a 90th percentile of 35
#: target pixels; 41 covers 95% of the galaxies (the others get STAMP_TOO_SMALL).
DEEP_TARGET = {
    "psf": {"kind": "kolmogorov", "fwhm": 0.7, "scale": 0.2},
    "zeropoint": 30.0,
    "mag_offset": -0.03,
    "stamp_size": 41,
}
DEEP_NOISE = {"kind": "white", "variance": 0.52, "realizations": 1}

DEFAULT_SEED = 20121
#: prefix of a path inside the package data (``bundled:shera/<file>.fits``)
BUNDLED_PREFIX = "bundled:"
DEFAULT_OUT = "shera-run.zarr"


# ------------------------------------------------------------------ helpers

def _fail(key: str, message: str, value: Any = UNSET) -> None:
    got = "" if value is UNSET else f", got {value!r}"
    raise ConfigError(f"{message}{got}", key=key, value=value)


def _check_keys(section: str, mapping: Any, allowed: list[str]) -> dict:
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


def _number(key: str, value: Any, *, positive: bool = False, finite: bool = True) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        _fail(key, "must be a number", value)
    value = float(value)
    if finite and not math.isfinite(value):
        _fail(key, "must be finite", value)
    if positive and value <= 0:
        _fail(key, "must be positive", value)
    return value


#: numeric keys of a target PSF specification (psf.target_psf_from_config) and whether they must be > 0
_PSF_NUMBERS = {"fwhm": True, "scale": True, "beta": True, "bias": False, "g1": False, "g2": False}


def _check_psf_values(section: str, spec: dict) -> None:
    """Type checks of a PSF mapping's values, each failure naming its key (``target.psf.fwhm``).

    A ``population`` PSF's parameters may be distributions: :mod:`shera_dask.survey` checks those.
    """
    per_galaxy = str(spec.get("kind", "")).lower() == "population"
    for key, positive in _PSF_NUMBERS.items():
        if key in spec and not (per_galaxy and isinstance(spec[key], dict)):
            _number(f"{section}.{key}", spec[key], positive=positive)
    for key in ("kind", "path"):
        if key in spec and not isinstance(spec[key], str):
            _fail(f"{section}.{key}", "must be a string", spec[key])


def _warn_on_pedestal(psf) -> None:
    """Warn when a target PSF stamp still carries a soft bias (``target.psf.bias`` forgotten)."""
    import warnings

    from .stamps import stamp_pedestal

    array = getattr(psf, "array", None)
    if array is not None and stamp_pedestal(array) is not None:
        warnings.warn(f"config key 'target.psf': the stamp {getattr(psf, 'name', '')} sits on a constant pedestal "
                      f"({stamp_pedestal(array) / max(float(array.max()), 1e-300):.1%} of its peak at the border); "
                      "give its soft bias as target.psf.bias (1000 for SDSS psField stamps)", UserWarning, stacklevel=3)


def _integer(key: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        _fail(key, f"must be an integer >= {minimum}", value)
    return int(value)


# ------------------------------------------------------------------ sections

def _estimator_entries(value) -> list:
    """The ``measurement.estimators`` list as normalised dicts (ConfigError on a bad entry)."""
    from .errors import InputError
    from .measurement.estimators import resolve_estimator

    if isinstance(value, (str, dict)) or not isinstance(value, (list, tuple)) or not value:
        _fail("measurement.estimators", "must be a non-empty list of names or {name, function, kind, "
              "options} entries", value)
    out = []
    for k, entry in enumerate(value):
        try:
            out.append(resolve_estimator(entry).to_dict())
        except InputError as exc:
            _fail(f"measurement.estimators[{k}]", str(exc), entry)
    names = [e["name"] for e in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        _fail("measurement.estimators", f"names must be unique (each is a store group); repeated: {dup}",
              value)
    return out


@dataclass(frozen=True)
class TargetConfig:
    """The survey the galaxies are simulated for.

    Attributes
    ----------
    psf : dict
        Target PSF specification: one global PSF for :func:`shera_dask.psf.target_psf_from_config`
        (``kind`` stamp / gaussian / moffat / kolmogorov, ``scale`` in arcsec/pixel, ``g1, g2``
        PSF shear, ...) or one per galaxy for :func:`shera_dask.survey.psf_source_from_config`
        (``kind`` per_galaxy / population).
    zeropoint : float
        Magnitude of one output count: a galaxy of target-band magnitude ``m``
        gets ``10**(-0.4 (m - zeropoint))`` counts in total.
    mag_offset : float
        Added to the catalogue magnitude to get the target-band magnitude
        (F814W -> SDSS i: -0.03 mag, paper section 6.1).
    stamp_size : int
        Output stamp side in target pixels, one size for the whole run (the
        Zarr arrays need it); galaxies whose ideal size (paper section 4.1, ``stamps.stamp_size``) is
        larger are flagged.
    wcs : dict or None
        A local WCS per galaxy, ``{dudx, dudy, dvdx, dvdy}`` in arcsec per pixel, each a
        number, a distribution or a catalogue column (:func:`shera_dask.wcs.wcs_source_from_config`):
        the pixel geometry instead of ``psf.scale``.  None: square pixels of ``psf.scale``
        (or a Piff model's own WCS).
    """

    psf: dict = field(default_factory=lambda: copy.deepcopy(DEEP_TARGET["psf"]))
    zeropoint: float = DEEP_TARGET["zeropoint"]
    mag_offset: float = DEEP_TARGET["mag_offset"]
    stamp_size: int = DEEP_TARGET["stamp_size"]
    wcs: dict | None = None

    @classmethod
    def from_dict(cls, d: Any) -> "TargetConfig":
        d = _check_keys("target", d, [f.name for f in fields(cls)])
        kwargs: dict[str, Any] = {}
        if "psf" in d:
            psf = d["psf"]
            if not isinstance(psf, dict):
                _fail("target.psf", "expected a mapping such as {kind: kolmogorov, fwhm: 0.8, scale: 0.2}", psf)
            kwargs["psf"] = copy.deepcopy(psf)
        if d.get("wcs") is not None:
            if not isinstance(d["wcs"], dict):
                _fail("target.wcs", "expected a mapping {dudx, dudy, dvdx, dvdy} (arcsec per pixel)", d["wcs"])
            kwargs["wcs"] = copy.deepcopy(d["wcs"])
            if "psf" not in d:  # the default PSF's pixel scale is the WCS's to give
                kwargs["psf"] = {k: v for k, v in DEEP_TARGET["psf"].items() if k != "scale"}
        if "zeropoint" in d:
            kwargs["zeropoint"] = _number("target.zeropoint", d["zeropoint"])
        if "mag_offset" in d:
            kwargs["mag_offset"] = _number("target.mag_offset", d["mag_offset"])
        if "stamp_size" in d:
            kwargs["stamp_size"] = _integer("target.stamp_size", d["stamp_size"], 8)
        return cls(**kwargs)

    @property
    def scale(self) -> float:
        """Target pixel scale, arcsec/pixel: ``psf.scale``, or sqrt(|det W|) of a fixed ``target.wcs``
        (NaN where the pixel geometry varies from galaxy to galaxy or is a PSF model's own)."""
        if self.wcs is None:
            return float(self.psf.get("scale", math.nan))
        import numpy as np

        from .wcs import wcs_source_from_config

        w = wcs_source_from_config(self.wcs).typical()
        return math.sqrt(abs(float(np.linalg.det(w)))) if np.all(np.isfinite(w)) else math.nan


@dataclass(frozen=True)
class RunConfig:
    """Everything a run needs; see the module docstring for the YAML form.

    Attributes
    ----------
    catalog : str
        Bundled sample name (:func:`shera_dask.catalog.open_catalog`) or the
        path of a RealGalaxyCatalog FITS file.
    galaxies : int or None
        Use only the first ``galaxies`` entries of the catalogue.
    repeat : int
        Benchmarking aid: the catalogue is used ``repeat`` times in a row
        (galaxy ids, and therefore noise seeds, repeat with it).
    target : TargetConfig
    shears : tuple of (g1, g2)
        Reduced shears, ``|g| < 1``.
    rotations : tuple of float
        Intrinsic rotations in degrees (the orig/rot pair of paper section 9 is 0, 90).
    noise : dict
        Noise model for :class:`shera_dask.noise.NoiseConfig` (``kind`` none,
        white, sky, poisson; ``realizations``; ...).
    seed : int
        Run seed; each noise field comes from ``SeedSequence((seed, ident, variant, realization))``.
    batch_size : int or None
        Galaxies per task, and the Zarr chunk length along ``galaxy``; None
        chooses it from the number of galaxies (:meth:`batch_size_for`).
    out : str
        Output Zarr store.
    pseudo_deconvolve : bool
        ``False`` runs the STEP2-style shear-and-convolve comparison (paper section 8.3).
    measurement : dict
        ``method``: ``native`` or ``galsim`` (:func:`shera_dask.measurement.measure_arrays`);
        ``estimators`` (absent: ``[regauss]``): the estimators run on every image, each as
        ``{name, kind}`` (built-in) or ``{name, function, kind, options}`` (plugin); see
        ``docs/estimators.md`` and :meth:`estimators`.
    cluster : dict
        The ``cluster:`` section (:class:`shera_dask.cluster.ClusterConfig`).
    store : dict
        ``images``: which images the store keeps (:data:`STORE_IMAGES`): ``all`` (noiseless
        and noisy, the default), ``noiseless``, or ``none``; the measurements, flags and
        per-galaxy records are always stored.
    """

    catalog: str = "bundled"
    galaxies: int | None = None
    repeat: int = 1
    target: TargetConfig = field(default_factory=TargetConfig)
    shears: tuple = field(default_factory=default_shears)
    rotations: tuple = (0.0, 90.0)
    noise: dict = field(default_factory=lambda: dict(DEEP_NOISE))
    seed: int = DEFAULT_SEED
    batch_size: int | None = None
    out: str = DEFAULT_OUT
    pseudo_deconvolve: bool = True
    measurement: dict = field(default_factory=lambda: {"method": "native"})
    cluster: dict = field(default_factory=lambda: {"kind": "local", "workers": 2})
    store: dict = field(default_factory=lambda: {"images": "all"})

    # ---------------------------------------------------------------- build
    @classmethod
    def from_dict(cls, d: Any, *, check: bool = True) -> "RunConfig":
        """Validate a mapping (as read from YAML) into a configuration.

        Parameters
        ----------
        d : dict or None
            Missing keys take their defaults.
        check : bool
            Also run the checks owned by other modules (target PSF, noise,
            cluster); see :meth:`validate`.

        Raises
        ------
        ConfigError
            Naming the offending key and value.
        """
        d = _check_keys("", d, [f.name for f in fields(cls)])
        kwargs: dict[str, Any] = {}
        if "catalog" in d:
            if not isinstance(d["catalog"], (str, Path)) or not str(d["catalog"]).strip():
                _fail("catalog", "must be a bundled sample name or a FITS path", d["catalog"])
            kwargs["catalog"] = str(d["catalog"])
        if d.get("galaxies") is not None:
            kwargs["galaxies"] = _integer("galaxies", d["galaxies"], 1)
        if "repeat" in d:
            kwargs["repeat"] = _integer("repeat", d["repeat"], 1)
        if "target" in d:
            kwargs["target"] = TargetConfig.from_dict(d["target"])
        if d.get("shears") is not None:
            kwargs["shears"] = _shears(d["shears"])
        if "rotations" in d:
            rot = d["rotations"]
            if not isinstance(rot, (list, tuple)) or not rot:
                _fail("rotations", "must be a non-empty list of angles in degrees", rot)
            kwargs["rotations"] = tuple(_number(f"rotations[{i}]", r) for i, r in enumerate(rot))
            if len(set(kwargs["rotations"])) != len(rot):
                _fail("rotations", "angles must be distinct", rot)
        if "noise" in d:
            noise = d["noise"]
            if noise is None or noise == "none":
                noise = {"kind": "none"}
            if not isinstance(noise, dict):
                _fail("noise", "expected a mapping such as {kind: white, variance: 1.0}", noise)
            kwargs["noise"] = copy.deepcopy(noise)
        if "seed" in d:
            kwargs["seed"] = _integer("seed", d["seed"], 0)
        if "batch_size" in d and d["batch_size"] not in (None, "auto"):
            kwargs["batch_size"] = _integer("batch_size", d["batch_size"], 1)
        if "out" in d:
            if not isinstance(d["out"], (str, Path)) or not str(d["out"]).strip():
                _fail("out", "must be a path", d["out"])
            kwargs["out"] = str(d["out"])
        if "pseudo_deconvolve" in d:
            if not isinstance(d["pseudo_deconvolve"], bool):
                _fail("pseudo_deconvolve", "must be true or false", d["pseudo_deconvolve"])
            kwargs["pseudo_deconvolve"] = d["pseudo_deconvolve"]
        if "measurement" in d:
            m = _check_keys("measurement", d["measurement"], ["method", "estimators"])
            method = m.get("method", "native")
            if method not in ("native", "galsim"):
                _fail("measurement.method", "must be 'native' or 'galsim'", method)
            kwargs["measurement"] = {"method": method}
            if m.get("estimators") is not None:
                ests = _estimator_entries(m["estimators"])
                # the default (REGAUSS alone) is not recorded, so that stores written before
                # estimators existed keep their configuration record (resume compares it)
                if ests != [{"name": "regauss", "kind": "distortion"}]:
                    kwargs["measurement"]["estimators"] = ests
        if "cluster" in d:
            cluster = d["cluster"]
            if isinstance(cluster, str):
                cluster = {"kind": cluster}
            if not isinstance(cluster, dict):
                _fail("cluster", "expected a mapping such as {kind: local, workers: 2}", cluster)
            kwargs["cluster"] = copy.deepcopy(cluster)
        if "store" in d:
            images = _check_keys("store", d["store"], ["images"]).get("images", "all")
            if images not in STORE_IMAGES:
                _fail("store.images", f"must be one of {', '.join(STORE_IMAGES)}", images)
            kwargs["store"] = {"images": images}
        config = cls(**kwargs)
        if check:
            config.validate()
        return config

    def validate(self) -> None:
        """Run the checks owned by other modules; raise ConfigError on failure."""
        self.wcs_source()
        self.psf_source()
        self.noise_config()
        self.cluster_config()
        if not math.isfinite(self.target.zeropoint):
            _fail("target.zeropoint", "must be finite", self.target.zeropoint)

    def replace(self, **changes) -> "RunConfig":
        """A copy with some fields changed (validated like :meth:`from_dict`)."""
        d = self.to_dict()
        for key, value in changes.items():
            if key.startswith("cluster."):
                d["cluster"] = {**d["cluster"], key.split(".", 1)[1]: value}
            else:
                d[key] = value
        return RunConfig.from_dict(d)

    # ------------------------------------------------------------- objects
    # The sections are parsed into objects once per configuration (by validate(), on the client) and
    # kept: every later call returns the same object.  Kept outside the dataclass fields, so that
    # equality, to_dict() and replace() see only the configuration itself.
    def _parsed(self, name: str, build):
        parsed = self.__dict__.setdefault("_parsed_sections", {})
        if name not in parsed:
            parsed[name] = build()
        return parsed[name]

    def __getstate__(self):
        state = dict(self.__dict__)
        state.pop("_parsed_sections", None)   # parsed again where it is used (a worker)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)

    def _build_psf_source(self):
        """Build :meth:`psf_source` (called once per configuration)."""
        from .survey import PER_GALAXY_KINDS, psf_source_from_config

        spec = dict(self.target.psf)
        if str(spec.get("kind", "")).lower() not in PER_GALAXY_KINDS:  # those have their own value forms
            _check_psf_values("target.psf", spec)
        path = spec.get("path")
        if isinstance(path, str) and path.startswith(BUNDLED_PREFIX):
            from .catalog import bundled_path

            spec["path"] = str(bundled_path(path[len(BUNDLED_PREFIX):]))
        pixel_scale = None
        if self.target.wcs is not None:
            # a stand-in for the pixel scale: each galaxy's PSF is put on its own grid (wcs.in_pixel_frame)
            pixel_scale = self.target.scale if math.isfinite(self.target.scale) and self.target.scale > 0 else 1.0
        try:
            source = psf_source_from_config(spec, pixel_scale=pixel_scale, stamp_size=self.target.stamp_size)
        except ConfigError as exc:
            # the PSF model parsers name their keys in full (target.psf.path); the analytic and
            # per-galaxy parsers word the error as the PSF's and leave the key to this caller
            raise (exc if exc.key is not None else exc.under("target.psf")) from None
        except SheraError as exc:
            raise ConfigError(str(exc), key="target.psf") from None
        if source.shared:
            _warn_on_pedestal(source.target)
        return source


    def psf_source(self):
        """Where each galaxy's target PSF comes from (:func:`shera_dask.survey.psf_source_from_config`).

        One global PSF (``kind`` stamp / gaussian / moffat / kolmogorov), one
        stamp per galaxy (``per_galaxy``) or a drawn ``population``.
        """
        return self._parsed("psf_source", self._build_psf_source)
    def _build_wcs_source(self):
        """Build :meth:`wcs_source` (called once per configuration)."""
        if self.target.wcs is None:
            return None
        from .wcs import wcs_source_from_config

        return wcs_source_from_config(self.target.wcs)


    def wcs_source(self):
        """The :class:`shera_dask.wcs.WCSSource` of ``target.wcs``, or None (square pixels of ``target.psf.scale``)."""
        return self._parsed("wcs_source", self._build_wcs_source)
    def target_psf(self):
        """The :class:`shera_dask.psf.TargetPSF` of a global ``target.psf`` (ConfigError for a per-galaxy kind)."""
        source = self.psf_source()
        if self.target.wcs is not None:
            raise ConfigError("each galaxy has its own pixel grid; there is no single target PSF",
                              key="target.wcs")
        if not source.shared:
            raise ConfigError(f"kind {self.target.psf.get('kind')!r} gives each galaxy its own PSF; there is "
                              "no single target PSF", key="target.psf")
        return source.target

    def _build_noise_config(self):
        """Build :meth:`noise_config` (called once per configuration)."""
        from .noise import NoiseConfig
        from .survey import split_noise

        base = split_noise(self.noise)[0]  # its errors name their keys in full (noise.variance)
        try:
            return NoiseConfig.from_dict(base)
        except ConfigError as exc:
            raise exc.under("noise") from None


    def noise_config(self):
        """The :class:`shera_dask.noise.NoiseConfig` of ``noise``.

        Per-galaxy levels (``variance`` / ``sky`` given as a distribution or a
        catalogue column, :func:`shera_dask.survey.split_noise`) are replaced
        by a representative value here; :func:`shera_dask.survey.conditions_from_config`
        gives each galaxy its own.
        """
        return self._parsed("noise_config", self._build_noise_config)
    def _build_cluster_config(self):
        """Build :meth:`cluster_config` (called once per configuration)."""
        from .cluster import ClusterConfig

        try:
            return ClusterConfig.from_dict(self.cluster)
        except ConfigError as exc:
            raise exc.under("cluster") from None


    def cluster_config(self):
        """The :class:`shera_dask.cluster.ClusterConfig` of ``cluster``."""
        return self._parsed("cluster_config", self._build_cluster_config)
    # --------------------------------------------------------- serialise
    def to_dict(self) -> dict:
        """Plain, JSON/YAML-serialisable form (``from_dict(to_dict())`` round-trips)."""
        d = asdict(self)
        d["shears"] = [list(s) for s in self.shears]
        d["rotations"] = list(self.rotations)
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    def batch_size_for(self, n_galaxies: int) -> int:
        """Galaxies per task for a run of ``n_galaxies``: ``batch_size``, or automatic.

        Automatic: ``ceil(n / AUTO_BATCHES)`` within ``[AUTO_BATCH_MIN,
        AUTO_BATCH_MAX]``.  Small runs get ~16 tasks to balance over the
        workers; large ones 64 galaxies per task, where the task's fixed cost
        (~60 ms, mostly the ~45 store writes) is ~1 ms per galaxy and a batch
        of 41-pixel stamps holds ~25 MB of images.  It depends only on the
        number of galaxies, so a resumed run finds the same chunks.
        """
        if self.batch_size is not None:
            return int(self.batch_size)
        return int(min(AUTO_BATCH_MAX, max(AUTO_BATCH_MIN, math.ceil(n_galaxies / AUTO_BATCHES))))

    def _build_estimators(self) -> list:
        """Build :meth:`estimators` (called once per configuration)."""
        from .measurement.estimators import resolve_estimator

        return [resolve_estimator(e) for e in self.measurement.get("estimators", ["regauss"])]


    def estimators(self) -> list:
        """The run's estimators (:class:`shera_dask.measurement.Estimator`), the default first."""
        return list(self._parsed("estimators", self._build_estimators))
    def science_dict(self) -> dict:
        """The keys that determine the store's contents (a resumed run must match them).

        ``out`` and ``cluster`` only say where and how the run happens.
        """
        d = self.to_dict()
        for key in ("out", "cluster"):
            d.pop(key)
        return d


#: values of ``store.images``: the images a run's store keeps (measurements are always kept)
STORE_IMAGES = ("all", "noiseless", "none")

#: the automatic batch size (RunConfig.batch_size_for): about this many tasks, within these bounds
AUTO_BATCHES = 16
AUTO_BATCH_MIN = 4
AUTO_BATCH_MAX = 64


def _shears(value: Any) -> tuple:
    if not isinstance(value, (list, tuple)) or not value:
        _fail("shears", "must be a non-empty list of [g1, g2] pairs", value)
    out = []
    for i, pair in enumerate(value):
        if not isinstance(pair, (list, tuple)) or len(pair) != 2:
            _fail(f"shears[{i}]", "must be a pair [g1, g2]", pair)
        g1 = _number(f"shears[{i}][0]", pair[0])
        g2 = _number(f"shears[{i}][1]", pair[1])
        if g1 * g1 + g2 * g2 >= 1.0:
            _fail(f"shears[{i}]", "reduced shear needs |g| < 1", pair)
        out.append((g1, g2))
    if len(set(out)) != len(out):
        _fail("shears", "pairs must be distinct", value)
    return tuple(out)


def load_config(source: str | Path | Mapping | None = None, *, base: dict | None = None,
                **overrides) -> RunConfig:
    """Read a run configuration (a YAML or JSON file, a mapping, or the defaults) and apply overrides.

    What ``shera-dask run [CONFIG.yaml]`` runs: the same keys, defaults and
    errors (see the module docstring and ``workflows/README.md``).

    Parameters
    ----------
    source : str or Path or Mapping or None
        A YAML file (JSON is YAML too), or a mapping of the same keys (e.g. ``{"galaxies": 4,
        "out": "run.zarr"}``; missing keys take their defaults); ``None`` gives the defaults
        (or ``base``).  A file's relative catalogue and PSF paths are relative to the file
        where they exist there; a mapping's are taken as they are (relative to the working
        directory).
    base : dict, optional
        Configuration mapping used when ``source`` is ``None`` (e.g. the one
        recorded in an existing store, to resume it).
    **overrides
        Top-level keys to replace (``out``, ``seed``, ``batch_size``,
        ``galaxies``, ...); ``None`` values are ignored.  ``cluster.X`` keys
        replace one field of the cluster section (write them as
        ``**{"cluster.workers": 2}``), ``noise.X`` keys one field of the noise
        section (``**{"noise.paired": True}``).

    Returns
    -------
    RunConfig
        The validated configuration (:func:`shera_dask.run` runs it).

    Raises
    ------
    ConfigError
        For a missing or unparsable file and for every invalid value (the message names its key).
    """
    import yaml

    data: dict = copy.deepcopy(base) if base else {}
    if isinstance(source, Mapping):
        data = copy.deepcopy(dict(source))
    elif source is not None:
        path = Path(source)
        if not path.is_file():
            raise ConfigError(f"configuration file {str(path)!r} not found")
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            where = getattr(exc, "problem_mark", None)
            at = f" at line {where.line + 1}" if where is not None else ""
            raise ConfigError(f"configuration file {str(path)!r} is not valid YAML{at}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"configuration file {str(path)!r}: expected a mapping at the top level")
        _resolve_relative_paths(data, path.parent)
    for key, value in overrides.items():
        if value is None:
            continue
        if key.startswith("cluster."):
            cluster = data.get("cluster") or {}
            if isinstance(cluster, str):
                cluster = {"kind": cluster}
            name = key.split(".", 1)[1]
            # a fixed job count and adaptive bounds exclude each other: overriding one drops the other
            drop = {"jobs": ("min_jobs", "max_jobs"), "min_jobs": ("jobs",), "max_jobs": ("jobs",)}.get(name, ())
            data["cluster"] = {**{k: v for k, v in cluster.items() if k not in drop}, name: value}
        elif key.startswith("noise."):
            noise = data.get("noise", DEEP_NOISE)
            noise = {"kind": "none"} if noise is None or noise == "none" else noise
            if isinstance(noise, dict):  # anything else: RunConfig.from_dict says what is wrong
                data["noise"] = {**noise, key.split(".", 1)[1]: value}
        else:
            data[key] = value
    return RunConfig.from_dict(data)


def _resolve_relative_paths(data: dict, base: Path) -> None:
    """Make a YAML file's relative catalogue / PSF-stamp paths relative to the file, when they exist there."""
    from .catalog import BUNDLED_SAMPLES

    def resolved(value):
        if not isinstance(value, str) or value.startswith(BUNDLED_PREFIX) or Path(value).is_absolute():
            return value
        candidate = base / value
        return str(candidate.resolve()) if candidate.exists() else value

    catalog = data.get("catalog")
    if isinstance(catalog, str) and catalog not in BUNDLED_SAMPLES:
        data["catalog"] = resolved(catalog)
    target = data.get("target")
    if isinstance(target, dict) and isinstance(target.get("psf"), dict) and "path" in target["psf"]:
        path = target["psf"]["path"]
        head, sep, hdu = path.rpartition(":") if isinstance(path, str) else ("", "", "")
        if sep and hdu.isdigit() and not (base / path).exists():
            new = resolved(head)
            target["psf"] = {**target["psf"], "path": f"{new}:{hdu}" if new != head else path}
        else:
            target["psf"] = {**target["psf"], "path": resolved(path)}
