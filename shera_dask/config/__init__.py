"""The run configuration: every section parsed and checked once, into typed objects.

A run is described by a :class:`RunConfig` (:func:`load_config` reads one from YAML); each
section's schema and checks live in one module here, and every failure is a
:class:`~shera_dask.errors.ConfigError` naming its key:

* :mod:`~shera_dask.config.run`: :class:`RunConfig`, :class:`TargetConfig`, :func:`load_config`
  (the top level, ``target``, ``shears``, ``rotations``, ``measurement``, ``store``), and the
  objects built from them once per configuration (:meth:`RunConfig.validate`), which travel with
  it to the workers;
* :mod:`~shera_dask.config.target_psf`: ``target.psf`` -> the source of each galaxy's target PSF;
* :mod:`~shera_dask.config.wcs`: ``target.wcs`` -> a local WCS per galaxy;
* :mod:`~shera_dask.config.noise`: ``noise`` -> :class:`NoiseConfig` and the per-galaxy levels,
  and the ``shera-dask simulate`` noise flags;
* :mod:`~shera_dask.config.cluster`: ``cluster`` -> :class:`ClusterConfig` and dask-jobqueue's
  keyword arguments;
* :mod:`~shera_dask.config.distributions`: a per-galaxy value (number, distribution, column);
* :mod:`~shera_dask.config.checks`: the primitive checks (a number, an integer, known keys);
* :mod:`~shera_dask.config.defaults`: the defaults (the deep survey, the 14 shears, the seed).

This package is the top of the library below the orchestration: it imports the numerical
modules whose objects it builds (PSFs, WCS, noise kinds, estimators) and nothing imports it
but the workflow, the command line and the public API.  Checks that need the catalogue (a
column it lacks, a PSF model's chips) belong to the sources built here and run on the client
before any work (:meth:`shera_dask.survey.Conditions.check`).
"""

from .cluster import JOBQUEUE_KINDS, ClusterConfig
from .defaults import (
    AUTO_BATCH_MAX,
    AUTO_BATCH_MIN,
    AUTO_BATCHES,
    BUNDLED_PREFIX,
    DEEP_NOISE,
    DEEP_TARGET,
    DEFAULT_OUT,
    DEFAULT_SEED,
    STORE_IMAGES,
    default_shears,
)
from .distributions import distribution_from_config
from .noise import NoiseConfig, add_noise_arguments, noise_config_from_args, split_noise
from .run import RunConfig, TargetConfig, load_config
from .target_psf import psf_source_from_config, target_psf_from_config
from .wcs import wcs_source_from_config

__all__ = [
    "RunConfig",
    "TargetConfig",
    "load_config",
    "NoiseConfig",
    "ClusterConfig",
    "JOBQUEUE_KINDS",
    "add_noise_arguments",
    "noise_config_from_args",
    "split_noise",
    "psf_source_from_config",
    "target_psf_from_config",
    "wcs_source_from_config",
    "distribution_from_config",
    "default_shears",
    "DEEP_TARGET",
    "DEEP_NOISE",
    "DEFAULT_SEED",
    "DEFAULT_OUT",
    "BUNDLED_PREFIX",
    "STORE_IMAGES",
    "AUTO_BATCHES",
    "AUTO_BATCH_MIN",
    "AUTO_BATCH_MAX",
]
