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
sample seen by a deep ground-based survey (:data:`~shera_dask.config.defaults.DEEP_TARGET`).  Validation
raises :class:`~shera_dask.errors.ConfigError` with a message naming the bad
key and value.

Each section is checked where its schema is defined, in this package: ``target.psf`` by
:func:`shera_dask.config.target_psf.psf_source_from_config`, ``target.wcs`` by
:func:`shera_dask.config.wcs.wcs_source_from_config`, ``noise`` by
:class:`shera_dask.config.NoiseConfig` (per-galaxy levels: :func:`shera_dask.config.noise.split_noise`),
``cluster`` by :class:`shera_dask.config.ClusterConfig`.  :meth:`RunConfig.validate` builds them
all once, on the client; the built objects travel with the configuration to the workers.
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..catalog import BUNDLED_SAMPLES
from ..errors import CatalogMismatch, ConfigError, InputError
from ..measurement.estimators import plugin_keys, resolve_estimator
from ..survey import Conditions
from . import defaults
from .checks import check_keys, fail, integer, number
from .cluster import ClusterConfig
from .noise import NoiseConfig, split_noise
from .target_psf import target_psf_source
from .wcs import wcs_source_from_config

# ------------------------------------------------------------------ sections

def _estimator_entries(value) -> list:
    """The ``measurement.estimators`` list as normalised dicts (ConfigError on a bad entry)."""
    if isinstance(value, (str, dict)) or not isinstance(value, (list, tuple)) or not value:
        fail("measurement.estimators", "must be a non-empty list of names or {name, function, kind, "
             "options} entries", value)
    out = []
    for k, entry in enumerate(value):
        try:
            out.append(resolve_estimator(entry).to_dict())
        except InputError as exc:
            fail(f"measurement.estimators[{k}]", str(exc), entry)
    names = [e["name"] for e in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        fail("measurement.estimators", f"names must be unique (each is a store group); repeated: {dup}",
             value)
    return out


@dataclass(frozen=True)
class TargetConfig:
    """The survey the galaxies are simulated for.

    Attributes
    ----------
    psf : dict
        Target PSF specification: one global PSF for :func:`shera_dask.config.target_psf_from_config`
        (``kind`` stamp / gaussian / moffat / kolmogorov, ``scale`` in arcsec/pixel, ``g1, g2``
        PSF shear, ...) or one per galaxy for :func:`shera_dask.config.psf_source_from_config`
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
        number, a distribution or a catalogue column (:func:`shera_dask.config.wcs_source_from_config`):
        the pixel geometry instead of ``psf.scale``.  None: square pixels of ``psf.scale``
        (or a Piff model's own WCS).
    """

    psf: dict = field(default_factory=lambda: copy.deepcopy(defaults.DEEP_TARGET["psf"]))
    zeropoint: float = defaults.DEEP_TARGET["zeropoint"]
    mag_offset: float = defaults.DEEP_TARGET["mag_offset"]
    stamp_size: int = defaults.DEEP_TARGET["stamp_size"]
    wcs: dict | None = None

    @classmethod
    def from_dict(cls, d: Any) -> "TargetConfig":
        d = check_keys("target", d, [f.name for f in fields(cls)])
        kwargs: dict[str, Any] = {}
        if "psf" in d:
            psf = d["psf"]
            if not isinstance(psf, dict):
                fail("target.psf", "expected a mapping such as {kind: kolmogorov, fwhm: 0.8, scale: 0.2}", psf)
            kwargs["psf"] = copy.deepcopy(psf)
        if d.get("wcs") is not None:
            if not isinstance(d["wcs"], dict):
                fail("target.wcs", "expected a mapping {dudx, dudy, dvdx, dvdy} (arcsec per pixel)", d["wcs"])
            kwargs["wcs"] = copy.deepcopy(d["wcs"])
            if "psf" not in d:  # the default PSF's pixel scale is the WCS's to give
                kwargs["psf"] = {k: v for k, v in defaults.DEEP_TARGET["psf"].items() if k != "scale"}
        if "zeropoint" in d:
            kwargs["zeropoint"] = number("target.zeropoint", d["zeropoint"])
        if "mag_offset" in d:
            kwargs["mag_offset"] = number("target.mag_offset", d["mag_offset"])
        if "stamp_size" in d:
            kwargs["stamp_size"] = integer("target.stamp_size", d["stamp_size"], 8)
        return cls(**kwargs)

    @property
    def scale(self) -> float:
        """Target pixel scale, arcsec/pixel: ``psf.scale``, or sqrt(|det W|) of a fixed ``target.wcs``
        (NaN where the pixel geometry varies from galaxy to galaxy or is a PSF model's own)."""
        if self.wcs is None:
            return float(self.psf.get("scale", math.nan))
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
        Noise model for :class:`shera_dask.config.NoiseConfig` (``kind`` none,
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
        The ``cluster:`` section (:class:`shera_dask.config.ClusterConfig`).
    store : dict
        ``images``: which images the store keeps (:data:`~shera_dask.config.defaults.STORE_IMAGES`): ``all`` (noiseless
        and noisy, the default), ``noiseless``, or ``none``; the measurements, flags and
        per-galaxy records are always stored.
    """

    catalog: str = "bundled"
    galaxies: int | None = None
    repeat: int = 1
    target: TargetConfig = field(default_factory=TargetConfig)
    shears: tuple = field(default_factory=defaults.default_shears)
    rotations: tuple = (0.0, 90.0)
    noise: dict = field(default_factory=lambda: dict(defaults.DEEP_NOISE))
    seed: int = defaults.DEFAULT_SEED
    batch_size: int | None = None
    out: str = defaults.DEFAULT_OUT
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
            Also build the sections' objects (target PSF, WCS, noise, cluster), which
            checks them; see :meth:`validate`.  ``False`` only reads a stored record.

        Raises
        ------
        ConfigError
            Naming the offending key and value.
        """
        d = check_keys("", d, [f.name for f in fields(cls)])
        kwargs: dict[str, Any] = {}
        if "catalog" in d:
            if not isinstance(d["catalog"], (str, Path)) or not str(d["catalog"]).strip():
                fail("catalog", "must be a bundled sample name or a FITS path", d["catalog"])
            kwargs["catalog"] = str(d["catalog"])
        if d.get("galaxies") is not None:
            kwargs["galaxies"] = integer("galaxies", d["galaxies"], 1)
        if "repeat" in d:
            kwargs["repeat"] = integer("repeat", d["repeat"], 1)
        if "target" in d:
            kwargs["target"] = TargetConfig.from_dict(d["target"])
        if d.get("shears") is not None:
            kwargs["shears"] = _shears(d["shears"])
        if "rotations" in d:
            rot = d["rotations"]
            if not isinstance(rot, (list, tuple)) or not rot:
                fail("rotations", "must be a non-empty list of angles in degrees", rot)
            kwargs["rotations"] = tuple(number(f"rotations[{i}]", r) for i, r in enumerate(rot))
            if len(set(kwargs["rotations"])) != len(rot):
                fail("rotations", "angles must be distinct", rot)
        if "noise" in d:
            noise = d["noise"]
            if noise is None or noise == "none":
                noise = {"kind": "none"}
            if not isinstance(noise, dict):
                fail("noise", "expected a mapping such as {kind: white, variance: 1.0}", noise)
            kwargs["noise"] = copy.deepcopy(noise)
        if "seed" in d:
            kwargs["seed"] = integer("seed", d["seed"], 0)
        if "batch_size" in d and d["batch_size"] not in (None, "auto"):
            kwargs["batch_size"] = integer("batch_size", d["batch_size"], 1)
        if "out" in d:
            if not isinstance(d["out"], (str, Path)) or not str(d["out"]).strip():
                fail("out", "must be a path", d["out"])
            kwargs["out"] = str(d["out"])
        if "pseudo_deconvolve" in d:
            if not isinstance(d["pseudo_deconvolve"], bool):
                fail("pseudo_deconvolve", "must be true or false", d["pseudo_deconvolve"])
            kwargs["pseudo_deconvolve"] = d["pseudo_deconvolve"]
        if "measurement" in d:
            m = check_keys("measurement", d["measurement"], ["method", "estimators"])
            method = m.get("method", "native")
            if method not in ("native", "galsim"):
                fail("measurement.method", "must be 'native' or 'galsim'", method)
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
                fail("cluster", "expected a mapping such as {kind: local, workers: 2}", cluster)
            kwargs["cluster"] = copy.deepcopy(cluster)
        if "store" in d:
            images = check_keys("store", d["store"], ["images"]).get("images", "all")
            if images not in defaults.STORE_IMAGES:
                fail("store.images", f"must be one of {', '.join(defaults.STORE_IMAGES)}", images)
            kwargs["store"] = {"images": images}
        config = cls(**kwargs)
        if check:
            config.validate()
        return config

    def validate(self) -> None:
        """Build the sections' objects (target PSF, WCS, noise, cluster) once, checking them; raise ConfigError on failure."""
        self.wcs_source()
        self.psf_source()
        self.noise_config()
        self.cluster_config()
        if not math.isfinite(self.target.zeropoint):
            fail("target.zeropoint", "must be finite", self.target.zeropoint)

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
    # kept: every later call returns the same object, and a pickled configuration (a task's argument)
    # carries them to the workers.  Kept outside the dataclass fields, so that equality, to_dict()
    # and replace() see only the configuration itself.
    def _parsed(self, name: str, build):
        parsed = self.__dict__.setdefault("_parsed_sections", {})
        if name not in parsed:
            parsed[name] = build()
        return parsed[name]

    def _build_psf_source(self):
        """Build :meth:`psf_source` (called once per configuration)."""
        return target_psf_source(self.target)

    def psf_source(self):
        """Where each galaxy's target PSF comes from (:func:`shera_dask.config.psf_source_from_config`).

        One global PSF (``kind`` stamp / gaussian / moffat / kolmogorov), one
        stamp per galaxy (``per_galaxy``) or a drawn ``population``.
        """
        return self._parsed("psf_source", self._build_psf_source)

    def _build_wcs_source(self):
        """Build :meth:`wcs_source` (called once per configuration)."""
        if self.target.wcs is None:
            return None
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

    def _build_noise(self):
        """Build :meth:`noise_config` and the per-galaxy noise levels (called once per configuration)."""
        base, levels = split_noise(self.noise)  # its errors name their keys in full (noise.variance)
        try:
            return NoiseConfig.from_dict(base), levels
        except ConfigError as exc:
            raise exc.under("noise") from None

    def noise_config(self):
        """The :class:`shera_dask.config.NoiseConfig` of ``noise``.

        Per-galaxy levels (``variance`` / ``sky`` given as a distribution or a
        catalogue column, :func:`shera_dask.config.noise.split_noise`) are replaced
        by a representative value here; :meth:`conditions` gives each galaxy its own.
        """
        return self._parsed("noise", self._build_noise)[0]

    def conditions(self) -> Conditions:
        """Every galaxy's target PSF, pixel grid and noise (:class:`shera_dask.survey.Conditions`)."""
        def build():
            noise, levels = self._parsed("noise", self._build_noise)
            return Conditions(self.psf_source(), noise, levels, int(self.seed), self.wcs_source())

        return self._parsed("conditions", build)

    def _build_cluster_config(self):
        """Build :meth:`cluster_config` (called once per configuration)."""
        try:
            return ClusterConfig.from_dict(self.cluster)
        except ConfigError as exc:
            raise exc.under("cluster") from None

    def cluster_config(self):
        """The :class:`shera_dask.config.ClusterConfig` of ``cluster``."""
        return self._parsed("cluster_config", self._build_cluster_config)

    # --------------------------------------------------------- serialise
    def to_dict(self) -> dict:
        """Plain, JSON/YAML-serialisable form (``from_dict(to_dict())`` round-trips)."""
        d = asdict(self)
        d["shears"] = [list(s) for s in self.shears]
        d["rotations"] = list(self.rotations)
        return d

    def to_json(self) -> str:
        """:meth:`to_dict` as JSON, keys sorted (the form a store records)."""
        return json.dumps(self.to_dict(), sort_keys=True)

    def __hash__(self) -> int:
        # equal configurations have the same JSON; a worker caches what a run's batches share by it
        return hash(self.to_json())

    def batch_size_for(self, n_galaxies: int) -> int:
        """Galaxies per task for a run of ``n_galaxies``: ``batch_size``, or automatic.

        Automatic: ``ceil(n / AUTO_BATCHES)`` within ``[AUTO_BATCH_MIN, AUTO_BATCH_MAX]``
        (:mod:`shera_dask.config.defaults`).  Small runs get ~16 tasks to balance over the
        workers; large ones 64 galaxies per task, where the task's fixed cost
        (~60 ms, mostly the ~45 store writes) is ~1 ms per galaxy and a batch
        of 41-pixel stamps holds ~25 MB of images.  It depends only on the
        number of galaxies, so a resumed run finds the same chunks.
        """
        if self.batch_size is not None:
            return int(self.batch_size)
        automatic = math.ceil(n_galaxies / defaults.AUTO_BATCHES)
        return int(min(defaults.AUTO_BATCH_MAX, max(defaults.AUTO_BATCH_MIN, automatic)))

    def _build_estimators(self) -> list:
        """Build :meth:`estimators` (called once per configuration)."""
        return [resolve_estimator(e) for e in self.measurement.get("estimators", ["regauss"])]

    def estimators(self) -> list:
        """The run's estimators (:class:`shera_dask.measurement.Estimator`), the default first."""
        return list(self._parsed("estimators", self._build_estimators))

    def _build_estimator_groups(self) -> list:
        """Build :meth:`estimator_groups` (called once per configuration)."""
        n = self.target.stamp_size
        y, x = np.mgrid[:n, :n] - 0.5 * (n - 1)
        psf_image = np.exp(-0.5 * (x * x + y * y) / 1.5 ** 2)
        groups = []
        for est in self.estimators():
            try:
                extra = () if est.builtin else plugin_keys(est, psf_image)
            except InputError as exc:
                raise ConfigError(str(exc), key="measurement.estimators") from None
            groups.append((est, extra))
        return groups

    def check_catalog(self, catalog, rows) -> None:
        """Check the configuration against the catalogue rows a run simulates (before any work).

        The catalogue must hold galaxies, and every column, per-galaxy PSF stamp and chip the
        configuration names (:meth:`shera_dask.survey.Conditions.check`).

        Raises
        ------
        ConfigError
            Naming the key (``catalog``, ``noise.sky``, ``target.psf.chipnum``, ...).
        """
        if len(rows) == 0:
            fail("catalog", f"{self.catalog!r} holds no galaxies")
        try:
            self.conditions().check(catalog, rows)
        except CatalogMismatch as exc:
            raise ConfigError(exc.message, key=exc.key) from None

    def estimator_groups(self) -> list:
        """``(Estimator, extra keys)`` of every estimator of the run, the default first.

        The plugins are imported and called once on a test image (a round Gaussian PSF of
        sigma 1.5 px on the stamp grid) to learn their extra outputs; ConfigError naming
        ``measurement.estimators`` if one cannot be imported or fails there.
        """
        return list(self._parsed("estimator_groups", self._build_estimator_groups))

    def science_dict(self) -> dict:
        """The keys that determine the store's contents (a resumed run must match them).

        ``out`` and ``cluster`` only say where and how the run happens.
        """
        d = self.to_dict()
        for key in ("out", "cluster"):
            d.pop(key)
        return d





def _shears(value: Any) -> tuple:
    if not isinstance(value, (list, tuple)) or not value:
        fail("shears", "must be a non-empty list of [g1, g2] pairs", value)
    out = []
    for i, pair in enumerate(value):
        if not isinstance(pair, (list, tuple)) or len(pair) != 2:
            fail(f"shears[{i}]", "must be a pair [g1, g2]", pair)
        g1 = number(f"shears[{i}][0]", pair[0])
        g2 = number(f"shears[{i}][1]", pair[1])
        if g1 * g1 + g2 * g2 >= 1.0:
            fail(f"shears[{i}]", "reduced shear needs |g| < 1", pair)
        out.append((g1, g2))
    if len(set(out)) != len(out):
        fail("shears", "pairs must be distinct", value)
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
            noise = data.get("noise", defaults.DEEP_NOISE)
            noise = {"kind": "none"} if noise is None or noise == "none" else noise
            if isinstance(noise, dict):  # anything else: RunConfig.from_dict says what is wrong
                data["noise"] = {**noise, key.split(".", 1)[1]: value}
        else:
            data[key] = value
    return RunConfig.from_dict(data)


def _resolve_relative_paths(data: dict, base: Path) -> None:
    """Make a YAML file's relative catalogue / PSF-stamp paths relative to the file, when they exist there."""
    def resolved(value):
        if not isinstance(value, str) or value.startswith(defaults.BUNDLED_PREFIX) or Path(value).is_absolute():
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
