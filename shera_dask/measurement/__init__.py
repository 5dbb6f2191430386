"""Shape measurement: the HSM estimators (REGAUSS, KSB, BJ, LINEAR), metacal and estimator plugins.

Modules
-------
flags
    Per-image flag bits and output variables.
adaptive
    Compiled adaptive moments (elliptical, HSM).
shapelets
    Compiled circular adaptive weights (KSB) and the shapelet moments under them.
regauss
    The re-Gaussianized image ``I' = I + G_f * (G_P - P)``.
corrections
    Moment-based PSF corrections (BJ, LINEAR, KSB).
hsm
    The four HSM estimators on stacks (native and GalSim reference backends).
metacal
    The metacal estimator: adaptive moments of :func:`shera_dask.metacal_images`' five images,
    the response R, fixnoise.
estimators
    Estimators as data: built-in names, ``"module:function"`` plugins, the plugin contract.
api
    :func:`measure_arrays` and :func:`measure`.
"""

from ..variables import MEASUREMENT_VARIABLES as VARIABLES
from .api import measure, measure_arrays
from .estimators import KINDS, Estimator, resolve_estimator, run_plugin
from .flags import FLAG_DOC, FLAGS
from .hsm import HSM_ESTIMATORS, HSM_KINDS, result_keys

#: Output variables of the default estimator (REGAUSS), in order.
KEYS = result_keys("regauss")

__all__ = ["measure", "measure_arrays", "FLAGS", "FLAG_DOC", "VARIABLES", "KEYS", "HSM_ESTIMATORS",
           "HSM_KINDS", "KINDS", "Estimator", "resolve_estimator", "run_plugin", "result_keys"]
