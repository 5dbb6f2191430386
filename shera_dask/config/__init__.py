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

The names below load their submodule on first use (as :mod:`shera_dask` does): the sections
weigh very differently, and a command that needs one section (``shera-dask simulate``'s noise
flags) does not load the whole run's machinery (the estimators, the PSF models, dask).
"""

from ..lazy import lazy_attributes

#: public name -> the submodule that defines it (imported on first use)
_LAZY = {
    "RunConfig": ".run",
    "TargetConfig": ".run",
    "load_config": ".run",
    "NoiseConfig": ".noise",
    "add_noise_arguments": ".noise",
    "noise_config_from_args": ".noise",
    "split_noise": ".noise",
    "ClusterConfig": ".cluster",
    "JOBQUEUE_KINDS": ".cluster",
    "psf_source_from_config": ".target_psf",
    "target_psf_from_config": ".target_psf",
    "wcs_source_from_config": ".wcs",
    "distribution_from_config": ".distributions",
    "default_shears": ".defaults",
    "DEEP_TARGET": ".defaults",
    "DEEP_NOISE": ".defaults",
    "DEFAULT_SEED": ".defaults",
    "DEFAULT_OUT": ".defaults",
    "BUNDLED_PREFIX": ".defaults",
    "STORE_IMAGES": ".defaults",
    "AUTO_BATCHES": ".defaults",
    "AUTO_BATCH_MIN": ".defaults",
    "AUTO_BATCH_MAX": ".defaults",
}

__all__ = list(_LAZY)

__getattr__, __dir__ = lazy_attributes(globals(), _LAZY)
