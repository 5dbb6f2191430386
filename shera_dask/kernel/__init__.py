"""The SHERA Fourier reconvolution kernel, evaluated exactly on the target grid.

:func:`reconvolve` simulates the target-resolution images of one galaxy for
all its shear x rotation variants at once (paper eqs. E:f, E:pdkern,
E:linshearft; the method is described in :mod:`.reconvolution`).  The
package's submodules, bottom-up (the Fourier transforms of stamps are in
:mod:`shera_dask.fourier`):

* :mod:`.variants` -- the lensing Jacobians of the variants
  (:func:`jacobians`) and the quarter-turn symmetries between them
  (:func:`rotation_classes`, :func:`quarter_turn_classes`, :func:`quarter_turned`);
* :mod:`.deconvolution` -- SHERA's pseudo-deconvolution filter and the factor
  ``1 / G_C`` the kernel applies (:func:`deconvolution_factor`,
  :func:`pseudo_deconvolution_filter`, :data:`PD_THRESHOLD`,
  :data:`PD_EXPONENT`, :data:`Y_FLOOR`);
* :mod:`.grid` -- the internal periodic grid: its size
  (:func:`internal_grid_size`, :data:`WRAP_MARGIN_FWHM`), its frequencies and
  the inverse transform back to the output stamp;
* :mod:`.targets` -- :func:`canonical_target`, the one target object per
  content on which the kernel's per-target caches are kept;
* :mod:`.wrap` -- the far-field wrap-around correction
  (:func:`wrap_correction_terms`, :func:`wrap_correction`, :func:`wrap_coefficients`);
* :mod:`.reconvolution` -- :func:`reconvolve` and its :class:`Reconvolution`
  result, the kernel's frequency plans and PSF caches, the linear map
  :func:`transfer_function`, and the band-limit tolerances
  (:data:`BAND_LIMIT_TOL`, :data:`NOISE_GAIN_TOL`, :data:`GT_NEGLIGIBLE`).
"""

from .deconvolution import (
                            PD_EXPONENT,
                            PD_THRESHOLD,
                            Y_FLOOR,
                            deconvolution_factor,
                            pseudo_deconvolution_filter,
)
from .grid import WRAP_MARGIN_FWHM, internal_grid_size
from .reconvolution import (
                            BAND_LIMIT_TOL,
                            GT_NEGLIGIBLE,
                            NOISE_GAIN_TOL,
                            Reconvolution,
                            reconvolve,
                            transfer_function,
)
from .targets import canonical_target
from .variants import jacobians, quarter_turn_classes, quarter_turned, rotation_classes
from .wrap import wrap_coefficients, wrap_correction, wrap_correction_terms

__all__ = [
    "BAND_LIMIT_TOL", "GT_NEGLIGIBLE", "NOISE_GAIN_TOL", "PD_EXPONENT", "PD_THRESHOLD", "WRAP_MARGIN_FWHM",
    "Y_FLOOR", "Reconvolution", "canonical_target", "deconvolution_factor", "internal_grid_size", "jacobians",
    "pseudo_deconvolution_filter", "quarter_turn_classes", "quarter_turned", "reconvolve", "rotation_classes",
    "transfer_function", "wrap_coefficients", "wrap_correction", "wrap_correction_terms",
]
