"""The public measurement interface: :func:`measure_arrays` (dict of arrays) and :func:`measure` (Dataset).

Input validation and flattening live here; the numerics in :mod:`.hsm`
(built-in estimators) and :mod:`.estimators` (plugins).
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..variables import MEASUREMENT_VARIABLES as VARIABLES
from .estimators import Estimator, resolve_estimator, run_plugin
from .flags import FLAG_DOC, FLAGS
from .hsm import measure_hsm, result_keys
from .metacal import METACAL_KEYS, measure_metacal

__all__ = ["measure", "measure_arrays"]

_PSF_CORRECTION = {
    "regauss": "re-Gaussianization (Hirata & Seljak 2003), GalSim hsm defaults",
    "ksb": "KSB (Kaiser, Squires & Broadhurst 1995; Luppino & Kaiser 1997), GalSim hsm defaults",
    "bj": "Bernstein & Jarvis (2002) kurtosis correction, GalSim hsm defaults",
    "linear": "Hirata & Seljak (2003) linear kurtosis correction, GalSim hsm defaults",
    "metacal": ("metacalibration (Huff & Mandelbaum 2017; Sheldon & Huff 2017) on the exact kernel: adaptive "
                "moments of the noshear image, response R from the images sheared by +-step"),
}


def prepare_stack(images, psf, sky_variance, centroid=None):
    """Validate and flatten the inputs.

    Returns ``(stack (N, ny, nx), lead_shape, psfs (m, py, px), psf_index (N,),
    sky (N,), x_guess (N,), y_guess (N,))``; raises :class:`InputError` on
    unusable arguments.
    """
    images = np.asarray(images)
    if images.ndim < 2:
        raise InputError(f"images must have at least 2 dimensions (..., y, x); got shape {images.shape}")
    if not (np.issubdtype(images.dtype, np.floating) or np.issubdtype(images.dtype, np.integer)):
        raise InputError(f"images must be real numbers; got dtype {images.dtype}")
    lead = images.shape[:-2]
    ny, nx = images.shape[-2:]
    if ny < 1 or nx < 1:
        raise InputError(f"images have an empty pixel grid {images.shape[-2:]}")
    stack = images.reshape((-1, ny, nx)).astype(float, copy=False)
    n = stack.shape[0]

    psf = np.asarray(psf)
    if not (np.issubdtype(psf.dtype, np.floating) or np.issubdtype(psf.dtype, np.integer)):
        raise InputError(f"psf must be real numbers; got dtype {psf.dtype}")
    if psf.ndim == 2:
        shared = True
        psfs = psf.astype(float)[None]
        psf_index = np.zeros(n, dtype=np.int64)
    elif psf.ndim >= 3 and psf.shape[:-2] == lead:
        shared = False
        psfs = psf.reshape((-1,) + psf.shape[-2:]).astype(float, copy=False)
        psf_index = np.arange(n, dtype=np.int64)
    else:
        raise InputError(
            f"psf must be one 2-D image or one per image with the images' leading shape {lead}; "
            f"got psf shape {psf.shape} for images of shape {images.shape}")
    if min(psfs.shape[1:]) < 1:
        raise InputError(f"psf has an empty pixel grid {psfs.shape[1:]}")
    if shared:
        if not np.all(np.isfinite(psfs)):
            raise InputError("psf has NaN or infinite pixels")
        total = psfs.sum()
        if not total > 0:
            raise InputError(f"psf must have a positive sum; its pixels sum to {total!r}")

    sky = np.asarray(sky_variance, dtype=float)
    try:
        sky = np.broadcast_to(sky, lead).reshape(n)
    except ValueError:
        raise InputError(f"sky_variance of shape {sky.shape} does not broadcast to the images' "
                         f"leading shape {lead}") from None
    if not np.all(np.isfinite(sky) & (sky >= 0)):
        raise InputError("sky_variance must be finite and >= 0")

    if centroid is None:
        xg, yg = np.full(n, 0.5 * (nx - 1)), np.full(n, 0.5 * (ny - 1))
    else:
        try:
            cx, cy = centroid
            xg = np.broadcast_to(np.asarray(cx, dtype=float), lead).reshape(n).copy()
            yg = np.broadcast_to(np.asarray(cy, dtype=float), lead).reshape(n).copy()
        except (TypeError, ValueError):
            raise InputError(f"centroid must be (x, y), each broadcastable to the images' leading shape "
                             f"{lead}; got {centroid!r}") from None
        if not (np.all(np.isfinite(xg)) and np.all(np.isfinite(yg))):
            raise InputError("centroid must be finite")
    return stack, lead, psfs, psf_index, sky, xg, yg


def _estimator(estimator) -> Estimator:
    if isinstance(estimator, Estimator):
        return estimator
    return resolve_estimator(estimator)


def measure_arrays(images, psf, *, sky_variance=0.0, method="native", estimator="regauss", centroid=None):
    """Adaptive moments and a PSF-corrected shape estimate of a stack of images.

    Parameters
    ----------
    images : array_like (..., ny, nx)
        Images in counts per pixel, ``[y, x]``.
    psf : array_like (py, px) or (..., py, px)
        One PSF image for the whole stack (any normalisation, positive sum), or
        one per image with the same leading shape as ``images``.  It must be
        the PSF as it appears in the images (pixel response included).
    sky_variance : float or array_like broadcastable to ``images.shape[:-2]``
        Variance of the white sky noise per pixel, counts^2; sets ``sigma_e``
        and ``snr`` (0 gives ``sigma_e = 0``, ``snr = inf``).
    method : {"native", "galsim"}
        ``"native"``: the vectorised implementation here.  ``"galsim"``: call
        ``galsim.hsm.FindAdaptiveMom`` and ``galsim.hsm.EstimateShear`` with the
        same ``shear_est`` image by image (reference; needs GalSim).  Plugins
        ignore it.
    estimator : str, Mapping or Estimator
        ``"regauss"`` (default), ``"ksb"``, ``"bj"``, ``"linear"``, ``"metacal"``, or a
        plugin ``"package.module:function"`` (see ``docs/estimators.md``); with options,
        ``{"name": "metacal", "options": {"step": 0.01, "psf_kind": "dilate", "fixnoise": True,
        "seed": 0}}`` (:mod:`shera_dask.measurement.metacal`).
    centroid : (x, y), optional
        Initial centroid guess in 0-based array coordinates (pixel centres at
        integers), each broadcastable to ``images.shape[:-2]``; default the
        stamp's true centre ``((nx - 1) / 2, (ny - 1) / 2)``.

    Returns
    -------
    dict of ndarray, each of shape ``images.shape[:-2]``
        Built-ins: ``flux, x0, y0, Mxx, Myy, Mxy, sigma, e1, e2``, the corrected
        estimate (``e1_corr, e2_corr``, or ``g1_corr, g2_corr`` for KSB), ``R2,
        sigma_e, snr`` (float64; see :mod:`shera_dask.measurement.hsm`) and
        ``flag`` (uint32 bit field, :data:`FLAGS`).  metacal:
        :data:`~shera_dask.measurement.metacal.METACAL_KEYS` (its images, the stack's PSF
        and ``centroid``: the stamp centre; ``method`` is ignored).  Plugins: what
        :func:`shera_dask.measurement.estimators.run_plugin` returns.

    Raises
    ------
    InputError
        Images with fewer than 2 dimensions; a PSF whose shape matches neither
        one image nor one per image; a shared PSF with NaN pixels or a
        non-positive sum; a negative or mismatched ``sky_variance``; a bad
        ``centroid``; an unknown ``method`` or ``estimator``.  Bad individual
        images (NaN, all zero) and bad per-image PSFs are flagged instead.
    """
    est = _estimator(estimator)
    if method not in ("native", "galsim"):
        raise InputError(f"method must be 'native' or 'galsim'; got {method!r}")
    stack, lead, psfs, psf_index, sky, xg, yg = prepare_stack(images, psf, sky_variance, centroid)
    if est.builtin_name == "metacal":
        out = measure_metacal(stack, psfs, psf_index, sky, **est.options)
        keys = METACAL_KEYS
    elif est.builtin:
        out = measure_hsm(stack, psfs, psf_index, sky, xg, yg, estimator=est.builtin_name, method=method)
        keys = result_keys(est.builtin_name)
    else:
        out = run_plugin(est, stack, psfs[psf_index], sky)
        keys = tuple(out)
    return {k: out[k].reshape(lead) for k in keys}


def measure(images, psf, *, sky_variance=0.0, method="native", estimator="regauss", centroid=None):
    """Measure a stack of images and return an ``xarray.Dataset``.

    Same arguments and numbers as :func:`measure_arrays`.  The dataset's dims
    are the leading dims of ``images``: named ``image_0, image_1, ...``, or
    taken (with their coordinates) from ``images`` when it is an
    ``xarray.DataArray`` whose last two dims are the pixel axes.  Each variable
    carries ``units`` and ``description`` attributes; the dataset attributes
    document the flag bits (``flag_<NAME>`` = bit value and ``flag_meanings``),
    the method, the estimator and its kind, and the conventions.

    Parameters
    ----------
    images : array_like or xarray.DataArray (..., ny, nx)
        Images in counts per pixel, ``[y, x]``.
    psf : array_like (py, px) or (..., py, px)
        One PSF image for the stack, or one per image (:func:`measure_arrays`).
    sky_variance : float or array_like broadcastable to ``images.shape[:-2]``
        White sky noise variance per pixel, counts^2.
    method : {"native", "galsim"}
        Implementation of the built-in estimators.
    estimator : str, Mapping or Estimator
        ``"regauss"`` (default), ``"ksb"``, ``"bj"``, ``"linear"``, ``"metacal"`` or a plugin.
    centroid : (x, y), optional
        Initial centroid guess, 0-based array coordinates (default the stamp centre).

    Returns
    -------
    xarray.Dataset
        One variable per key of :func:`measure_arrays`, each on the leading dims of ``images``.

    Raises
    ------
    InputError
        As :func:`measure_arrays`.
    """
    import xarray as xr  # only measure() builds a Dataset: workers call measure_arrays

    dims = None
    coords = {}
    data = images
    if isinstance(images, xr.DataArray):
        dims = tuple(images.dims[:-2])
        coords = {name: c for name, c in images.coords.items()
                  if set(c.dims) <= set(dims)}
        data = images.values
    if isinstance(psf, xr.DataArray):
        psf = psf.values
    if isinstance(centroid, xr.DataArray):
        raise InputError("centroid must be a pair (x, y) of numbers or arrays")
    est = _estimator(estimator)
    res = measure_arrays(data, psf, sky_variance=sky_variance, method=method, estimator=est,
                         centroid=centroid)
    lead = res["flag"].shape
    if dims is None:
        dims = tuple(f"image_{i}" for i in range(len(lead)))
    # xr.Variable objects straight into the constructor: no per-variable alignment or
    # index building, which is what made the Dataset cost milliseconds per call.  fastpath
    # (the values are numpy arrays): xarray's general path imports dask.array, when it is
    # installed, to look for dask arrays -- 0.2-0.3 s of a new process's first measure().
    variables = {}
    for k, v in res.items():
        units, desc = VARIABLES.get(k, ("", f"returned by the estimator {est.name}"))
        variables[k] = xr.Variable(dims, np.asarray(v), attrs={"units": units, "description": desc},
                                   fastpath=True)
    attrs = {
        "method": ("native" if est.builtin_name == "metacal" else method) if est.builtin else "plugin",
        "estimator": est.name,
        "estimator_kind": est.kind,
        "centroid_convention": "0-based numpy pixel coordinates, x = column, y = row; "
                               "GalSim moments_centroid = (x0 + 1, y0 + 1) for bounds starting at 1",
        "ellipticity": "distortion (Mxx - Myy, 2 Mxy) / (Mxx + Myy)"
                       + (" of the noshear metacal image; R_ij = d e_i / d g_j" if est.kind == "metacal" else ""),
        "psf_correction": _PSF_CORRECTION.get(est.builtin_name, f"plugin {est.function}") if est.builtin
        else f"plugin {est.function}",
        "flag_meanings": "; ".join(f"{name}={bit}: {FLAG_DOC[name]}" for name, bit in FLAGS.items()),
        **{f"flag_{name}": bit for name, bit in FLAGS.items()},
    }
    return xr.Dataset(variables, coords=coords, attrs=attrs)
