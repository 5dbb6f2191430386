"""The paper's technical validation of the simulations (section 8), on a real catalogue.

Each test returns a dict of per-galaxy arrays and summary numbers; :func:`run_validation`
runs them all, compares every number with the paper's and with this project's
thresholds, and writes a Markdown report, the figures and the numbers (JSON).

1. :func:`fourier_shear_accuracy` (section 8.1): the adaptive moments of the
   pseudo-deconvolved *Fourier-space* image, before and after the shear
   (0.02, 0), against the exact transformation of distortions.  In Fourier
   space the image sheared by ``A`` (observed -> intrinsic, ``x_i = A x_o``)
   is ``P(A^(-T) k)``, i.e. its moments are sheared by ``-g`` (``A`` is
   symmetric for a pure shear).  The image is the power ``|P(k)|^2``: the
   transform of the stamp's autocorrelation, band-limited on the sampling
   grid (unlike ``|P|``).  The shear error is the difference between the
   shear that maps the measured shape before onto the measured shape after
   and the applied one, to first order in the difference.
2. :func:`rotation_test` (section 8.1): final images of each galaxy rotated by
   a random angle; ``Delta e`` against ``e exp(2 i theta)`` and the change of
   the area ``det(M)^(1/2)``.  The target PSF is rotation invariant (a round
   profile *without* the square pixel, which is not invariant under
   rotation; with it the residual is the pixel's own anisotropy, also
   reported).
3. :func:`original_vs_rotated` (section 8.2.3): original vs 90-degree rotated
   shapes with an anisotropic (SDSS) PSF: offset from ``e_orig = -e_rot``
   before PSF correction, back on it after.
4. :func:`pseudo_deconvolution_comparison` (section 8.3): simulations with and
   without pseudo-deconvolution of the HST PSF: e_rms, the e1 slope, the R2
   offset at the resolution limit.
5. :func:`cosmos_noise_test` (section 8.5): shear carried by the sheared COSMOS
   noise (:func:`cosmos_noise_shear_validation`, :func:`cosmos_noise_shear_test`).

Modules: :mod:`.fourier_space` (1), :mod:`.reconvolution` (2-4), :mod:`.noise_shear` (5),
:mod:`.galaxies` (the catalogue's usable galaxies, the SDSS PSF, a round target),
:mod:`.shapes` (converged adaptive shapes), :mod:`.report` (the paper's numbers, the
thresholds, the report) and :mod:`.runner` (:func:`run_validation`).
"""

from .fourier_space import fourier_shear_accuracy, fourier_space_power
from .galaxies import SDSS_PSF, RoundKolmogorovPSF, sdss_psf
from .noise_shear import (
    cosmos_noise_shear_test,
    cosmos_noise_shear_validation,
    cosmos_noise_test,
)
from .reconvolution import (
    original_vs_rotated,
    pseudo_deconvolution_comparison,
    rotation_test,
)
from .report import (
    NOT_RUN,
    PAPER,
    STAGE_NAMES,
    THRESHOLDS,
    checks,
    format_number,
    report_markdown,
)
from .runner import VALIDATION_TESTS, run_validation
from .shapes import MOMENT_THRESHOLD, adaptive_shape, shear_response_inverse

__all__ = [
    "MOMENT_THRESHOLD", "NOT_RUN", "PAPER", "SDSS_PSF", "STAGE_NAMES", "THRESHOLDS", "VALIDATION_TESTS",
    "RoundKolmogorovPSF", "adaptive_shape", "checks", "cosmos_noise_shear_test", "cosmos_noise_shear_validation",
    "cosmos_noise_test", "format_number", "fourier_shear_accuracy",
    "fourier_space_power", "original_vs_rotated", "pseudo_deconvolution_comparison", "report_markdown",
    "rotation_test", "run_validation", "sdss_psf", "shear_response_inverse",
]
