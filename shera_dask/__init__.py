"""shera-dask: SHEar Reconvolution Analysis of real HST galaxies, as an exact Fourier kernel and a Dask workflow.

The public API, all of it reachable as ``shera_dask.NAME`` (``__all__``):

* one galaxy, no Dask: :func:`simulate` (all shear x rotation variants,
  noiseless), :func:`measure` (batched adaptive moments and a PSF-corrected
  shape: REGAUSS, KSB, BJ, LINEAR, metacal or a plugin;
  :mod:`shera_dask.measurement`) and :func:`metacal_images` (the
  metacalibration images of one observed image on the exact kernel);
* the parallel job, as ``shera-dask run`` does it: :func:`load_config` (a YAML
  or JSON file, or a mapping, into a :class:`~shera_dask.config.RunConfig`) and
  :func:`run` (writes the run's Zarr store and returns its
  :class:`~shera_dask.workflow.RunSummary`);
* its results: :func:`open_results` (the store as written),
  :func:`open_measurements` (the checked measurement Dataset of one estimator,
  what ``shera-dask fit`` reads) and :func:`fit_shear_bias` (the paper's m, c
  with bootstrap errors, section 9).

Each name is imported from its module on first use, so that ``import shera_dask``
stays cheap on workers and in the command line.
"""

from importlib import import_module

__version__ = "0.1.0"

#: public name -> the module that defines it (imported on first use)
_LAZY = {
    "simulate": "shera_dask.simulation",
    "measure": "shera_dask.measurement",
    "metacal_images": "shera_dask.metacal",
    "load_config": "shera_dask.config",
    "run": "shera_dask.workflow",
    "open_results": "shera_dask.store",
    "open_measurements": "shera_dask.results",
    "fit_shear_bias": "shera_dask.calibration",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name):
    # Lazy so that `import shera_dask` stays cheap on workers and in the CLI.
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'shera_dask' has no attribute {name!r}")


def __dir__():
    return sorted({*globals(), *_LAZY})
