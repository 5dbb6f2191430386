"""The Dask workflow: galaxies -> bag of batches -> kernel x variants -> Zarr -> xarray.

:func:`run` plans the run on the client and hands the work to Dask as a bag
whose elements are galaxy *index ranges* (batches): nothing but a few numbers
and the configuration travels through the scheduler.  Each batch task, on a
worker (:func:`process_batch`):

1. opens the catalogue by name/path (cached per worker process) and reads its
   own galaxies' pixels;
2. runs the reconvolution kernel for all shear x rotation variants of each
   galaxy in one call and renormalises the images to the galaxy's counts
   (:func:`flux_from_magnitude`);
3. draws the noise realisations, each from its own random stream
   (:mod:`shera_dask.streams`, :func:`shera_dask.noise.noise_realizations`);
4. measures every image, noiseless and noisy, with each of the run's estimators
   (``measurement.estimators``; :mod:`shera_dask.measurement`), each into its
   store group ``measurements/<name>``, the first also into the top-level variables;
5. writes its own chunks of the store (:mod:`shera_dask.store`), its
   completion flags last, and returns a small per-galaxy table.

Per-galaxy problems never stop the run: they become bits of ``galaxy_flag``
(:data:`GALAXY_FLAGS`) or per-image measurement flags.  Results do not depend
on the batch size or on the number of workers: every galaxy is simulated,
noised and measured on its own, from its own seeds.

Modules, in the order they import each other:

``batch``    the batch task (:func:`process_batch`), the per-process caches, the galaxy flags
``plan``     planning on the client: rows, the store's layout and attributes, resume checks, the results revision
``runtime``  the cluster started beside the planning, the workers' warm-up, stage lines
``summary``  the run's summary and the calibration fitted at its end
``job``      :func:`run` itself
"""

from ..lazy import lazy_attributes

#: public name -> the submodule that defines it, imported on first use: a worker imports the batch task
#: (``workflow.batch``) and what it needs, not the client's planning, resume and calibration modules
_LAZY = {
    "run": ".job",
    "RunSummary": ".summary",
    "calibration_table": ".summary",
    "failed_everywhere": ".summary",
    "process_batch": ".batch",
    "process_setup": ".batch",
    "run_rows": ".batch",
    "TooManyGalaxies": ".batch",
    "GALAXY_FLAGS": ".batch",
    "NOT_SIMULATED": ".batch",
    "flux_from_magnitude": ".batch",
    "psf_moments": ".batch",
    "empty_group": ".batch",
    "group_attrs": ".batch",
    "tune_malloc": ".batch",
    "RESULTS_REVISION": ".plan",
    "RESULTS_REVISION_CHANGES": ".plan",
    "refuse_metadata_only": ".plan",
    "ClusterInBackground": ".runtime",
    "compiled_code_cached": ".runtime",
    "warm_up": ".runtime",
}
_SUBMODULES = ("batch", "plan", "runtime", "summary", "job")

__all__ = list(_LAZY)

__getattr__, __dir__ = lazy_attributes(globals(), _LAZY, _SUBMODULES)
