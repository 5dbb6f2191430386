"""shera-dask: SHEar Reconvolution Analysis of real HST galaxies, as an exact Fourier kernel and a Dask workflow.

The two entry points most users need are :func:`simulate` (one galaxy, all
shear x rotation variants, noiseless) and :func:`measure` (batched adaptive
moments and a PSF-corrected shape: REGAUSS, KSB, BJ, LINEAR, metacal or a
plugin; :mod:`shera_dask.measurement`); :func:`metacal_images` gives the
metacalibration images of one observed image on the exact kernel.  The parallel job lives in
:mod:`shera_dask.workflow` and the ``shera-dask`` command.
"""

from importlib import import_module

__version__ = "0.1.0"

_LAZY = {
    "simulate": "shera_dask.simulation",
    "measure": "shera_dask.measurement",
    "metacal_images": "shera_dask.metacal",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name):
    # Lazy so that `import shera_dask` stays cheap on workers and in the CLI.
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'shera_dask' has no attribute {name!r}")
