"""Per-image flag bits shared by every estimator (what each output variable is: :mod:`shera_dask.variables`).

Failures never raise: each image gets a bit field ``flag`` (:data:`FLAGS`)
and NaN in the quantities it could not measure.  ``flag == 0`` means every
number is valid.
"""

from __future__ import annotations

__all__ = ["FLAGS", "FLAG_DOC"]

#: Bit values of the per-image ``flag``.
FLAGS = {
    "NAN_INPUT": 1,
    "NO_FLUX": 2,
    "NOT_CONVERGED": 4,
    "NON_POSITIVE_DEFINITE": 8,
    "MOMENTS_FAILED": 16,
    "BAD_PSF": 32,
    "PSF_MOMENTS_FAILED": 64,
    "REGAUSS_FAILED": 128,
    "SMALLER_THAN_PSF": 256,
    "GALSIM_ERROR": 512,
    "CORRECTION_FAILED": 1024,
    "ESTIMATOR_ERROR": 2048,
    "ESTIMATOR_FLAGGED": 4096,
    "METACAL_REFUSED": 8192,
}

#: What each flag bit means.
FLAG_DOC = {
    "NAN_INPUT": "image has NaN or infinite pixels; nothing measured",
    "NO_FLUX": "image is all zeros; nothing measured",
    "NOT_CONVERGED": "adaptive moments did not converge within 400 iterations",
    "NON_POSITIVE_DEFINITE": ("adaptive moments or weight became non-positive-definite, or the weight "
                              "collapsed onto a line or point (minor-axis variance below 1e-10 px^2)"),
    "MOMENTS_FAILED": ("adaptive moments diverged: a moment above 8000 px^2, centroid moved more than "
                       "15 px from the initial guess, weight window off the image, or NaN"),
    "BAD_PSF": "this image's PSF has NaN pixels or a non-positive sum; no PSF correction",
    "PSF_MOMENTS_FAILED": "adaptive moments of the PSF failed; no PSF correction",
    "REGAUSS_FAILED": "adaptive moments of the re-Gaussianized image failed; no PSF correction",
    "SMALLER_THAN_PSF": "resolution R2 <= 0 (galaxy smaller than the PSF); no PSF correction",
    "GALSIM_ERROR": "method='galsim' only: galsim.hsm raised an error not classified above",
    "CORRECTION_FAILED": ("ksb/bj/linear: the moments of the PSF-correction step failed (second "
                          "adaptive-moment pass, KSB's circular moments) or gave a non-finite estimate"),
    "ESTIMATOR_ERROR": ("plugin estimator: it raised, returned a wrong shape or lacked e1/e2, or "
                        "returned NaN without flagging the image (message logged once)"),
    "ESTIMATOR_FLAGGED": "plugin estimator: the plugin's own flag is non-zero (its value: plugin_flag)",
    "METACAL_REFUSED": ("metacal: the reconvolution PSF would amplify the noise (noise gain above 1 at every "
                        "pseudo-deconvolution threshold tried) or has power where the PSF has none; numbers kept"),
}

