"""The built-in ``metacal`` estimator: adaptive moments of each image's five metacal images.

For every image, :func:`shera_dask.metacal.metacal_images`' five images
(noshear, 1p, 1m, 2p, 2m) are measured with the package's compiled adaptive
moments (HSM's ``FindAdaptiveMom``, :func:`.hsm.adaptive_moment_arrays`), and

* ``e1_corr, e2_corr``: the distortion ``(Mxx - Myy, 2 Mxy) / (Mxx + Myy)`` of the
  noshear image (the estimate; its mean over a population is R g);
* ``R11, R12, R21, R22``: the response ``R_ij = (e_i(+step_j) - e_i(-step_j)) / (2 step)``;
* ``R2``: ``1 - T_PSF / T_noshear`` (HSM's resolution, ``T = Mxx + Myy`` of the adaptive
  moments) of the noshear image against the reconvolution PSF, so that the usual
  resolution cuts apply;
* ``sigma_e``: the per-component error of ``e`` from the noise of the noshear image,
  ``2 sqrt(4 pi v) sigma / F`` (``sigma = det(M)^(1/4)``, ``F`` the adaptive flux): the
  error of an adaptive-moment distortion in white noise of variance ``v`` (twice the
  fixed-weight error of the same moments), i.e. the other distortion estimators' ``sigma_e``
  with R2 = 1.  The noshear image's noise is the input's passed through the operation
  (power multiplied by ``|G_T / G|^2``) plus, with fixnoise, the same again: ``v`` is the
  white-noise variance with the same variance of the ellipticity's weighted sums,
  ``v = v_sky (1 + fixnoise) sum_k w(k) |H(k)|^2 / sum_k w(k)``, ``w = |k|^4 exp(-sigma^2 |k|^2)``
  the power of the round second-moment weight ``(x^2 - y^2) exp(-r^2 / 2 sigma^2)``;
* ``snr``: ``F / (sigma sqrt(4 pi v))`` (so ``sigma_e = 2 / snr``);
* ``flag``: the union of the five images' adaptive-moment flags, plus ``NAN_INPUT``,
  ``BAD_PSF``, ``PSF_MOMENTS_FAILED`` (R2 not measured) and ``METACAL_REFUSED`` (the
  reconvolution PSF fails the noise-gain check; the numbers are kept).  ``e1_corr, e2_corr``
  and R are NaN where any of the five images' moments failed.

Adaptive moments rather than a fixed weight: the estimator must be the same function of
every image for R to calibrate it, which both are; measured at S/N 20 (``docs/estimators.md``,
``benchmarks/metacal_accuracy.py``), adaptive moments give the shear noise sigma(e)/R of the
best fixed round weight for each galaxy size, while any one fixed weight is 1.1-3x noisier
away from its size (and a wide one has a noise-dominated normalisation); they need no weight
size per run, and are the moments the package measures everything else with.

fixnoise (Sheldon & Huff 2017): the operation shears the image's noise along with the
galaxy, which correlates the noise with the shear and biases R.  A noise field of the
image's own variance is drawn, turned by 90 degrees, sent through the same operation,
turned back and added to each of the five images: its sheared correlations cancel the
image's.  The field of image ``i`` comes from ``numpy.random.SeedSequence((seed, galaxy_id,
METACAL_NOISE_STREAM, i))`` (:data:`shera_dask.streams.METACAL_NOISE_STREAM`), ``i`` the
image's flat index in the stack measured (in a run: one galaxy's ``(shear, rotation,
1 + realizations)`` stack, noiseless first).  Images with zero sky variance (noiseless)
get none.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from ..errors import InputError
from ..metacal import PSF_KINDS, check_step, metacal_operation
from ..streams import METACAL_NOISE_STREAM, rng_for
from .flags import FLAGS
from .hsm import adaptive_moment_arrays

__all__ = ["METACAL_KEYS", "METACAL_OPTIONS", "metacal_options", "measure_metacal"]

#: What the metacal estimator returns per image, in order.
METACAL_KEYS = ("e1_corr", "e2_corr", "R11", "R12", "R21", "R22", "R2", "sigma_e", "snr", "flag")
#: Its options and their defaults (``seed`` None: the run's seed; 0 in :func:`shera_dask.measure`).
METACAL_OPTIONS = {"step": 0.01, "psf_kind": "dilate", "fixnoise": True, "seed": None}
# flags after which e and R are not measured
_DEAD = (FLAGS["NAN_INPUT"] | FLAGS["NO_FLUX"] | FLAGS["NOT_CONVERGED"] | FLAGS["NON_POSITIVE_DEFINITE"]
         | FLAGS["MOMENTS_FAILED"] | FLAGS["BAD_PSF"])


def metacal_options(options: Mapping | None) -> dict:
    """Validate the metacal estimator's options; returns them as given (no defaults filled in).

    Raises
    ------
    InputError
        An unknown option or a bad value.
    """
    opts = dict(options or {})
    unknown = set(opts) - set(METACAL_OPTIONS)
    if unknown:
        raise InputError(f"estimator 'metacal': unknown options {sorted(unknown)}; it takes "
                         f"{', '.join(METACAL_OPTIONS)}")
    if "step" in opts:
        check_step(opts["step"])
        opts["step"] = float(opts["step"])
    if "psf_kind" in opts:
        kind = opts["psf_kind"]
        if isinstance(kind, str):
            if kind not in PSF_KINDS:
                raise InputError(f"estimator 'metacal': psf_kind must be {' or '.join(PSF_KINDS)} "
                                 f"(or, in Python, a 2-D array), got {kind!r}")
        elif np.ndim(kind) != 2:
            raise InputError(f"estimator 'metacal': psf_kind must be {' or '.join(PSF_KINDS)} or a 2-D array")
    if "fixnoise" in opts and not isinstance(opts["fixnoise"], (bool, np.bool_)):
        raise InputError(f"estimator 'metacal': fixnoise must be true or false, got {opts['fixnoise']!r}")
    if opts.get("seed") is not None:
        seed = opts["seed"]
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise InputError(f"estimator 'metacal': seed must be a non-negative integer, got {seed!r}")
        opts["seed"] = int(seed)
    return opts


def _fixnoise_fields(shape, sky, noisy_index, seed: int, galaxy_id: int) -> np.ndarray:
    """Each selected image's fixnoise field, turned by 90 degrees: (len(noisy_index), nx, ny)."""
    out = np.empty((len(noisy_index), shape[1], shape[0]))
    for j, i in enumerate(noisy_index):
        field = rng_for(seed, galaxy_id, METACAL_NOISE_STREAM, int(i)).standard_normal(shape)
        out[j] = np.rot90(field * math.sqrt(sky[i]))
    return out


def _effective_variance(op, shape, sigma, fixnoise: bool) -> np.ndarray:
    """``v / v_sky`` (see the module docstring) for weights of sigma ``sigma`` (n,) pixels."""
    size = max(shape)
    h2 = op.noise_transfer(size)                              # (size, size//2+1)
    kx = 2.0 * np.pi * np.fft.rfftfreq(size)
    ky = 2.0 * np.pi * np.fft.fftfreq(size)
    k2 = (kx[None, :] ** 2 + ky[:, None] ** 2).ravel()
    column = np.arange(size // 2 + 1)
    plane = np.where((column == 0) | (2 * column == size), 1.0, 2.0)   # the half plane stands for both
    plane = np.broadcast_to(plane, h2.shape).ravel()
    w = plane * k2 ** 2 * np.exp(-np.asarray(sigma, float)[:, None] ** 2 * k2[None, :])
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = (w @ h2.ravel()) / w.sum(axis=1)
    return ratio * (2.0 if fixnoise else 1.0)


def measure_metacal(stack, psfs, psf_index, sky, *, step=0.01, psf_kind="dilate", fixnoise=True, seed=None,
                    galaxy_id: int = 0, noiseless=None) -> dict:
    """The metacal estimator on a validated stack (see the module docstring).

    Parameters
    ----------
    stack : ndarray (n, ny, nx)
        Images in counts.
    psfs : ndarray (m, py, px)
        Distinct PSF images (any normalisation, positive sum); image ``i`` has ``psfs[psf_index[i]]``.
    psf_index : int ndarray (n,)
    sky : ndarray (n,)
        Sky variance per pixel, counts^2 (0: noiseless; no fixnoise, ``sigma_e`` 0).
    step, psf_kind, fixnoise, seed
        The estimator's options (``seed`` None: 0).
    galaxy_id : int
        Second key of the fixnoise stream (a run's catalogue IDENT; 0 in ``measure()``).
    noiseless : bool ndarray (n,), optional
        Images known to carry no noise: measured as with zero sky variance.

    Returns
    -------
    dict of (n,) arrays, keys :data:`METACAL_KEYS` (float64; ``flag`` uint32).
    """
    step = check_step(step)
    seed = 0 if seed is None else int(seed)
    n, ny, nx = stack.shape
    out = {k: np.full(n, np.nan) for k in METACAL_KEYS[:-1]}
    out["flag"] = flag = np.zeros(n, np.uint32)
    if n == 0:
        return out
    sky = np.asarray(sky, float).copy()
    if noiseless is not None:
        sky[np.asarray(noiseless, bool)] = 0.0
    finite = np.isfinite(stack).all(axis=(1, 2))
    flag[~finite] |= FLAGS["NAN_INPUT"]
    for j in np.unique(psf_index):
        members = np.flatnonzero((psf_index == j) & finite)
        if members.size == 0:
            continue
        psf = np.asarray(psfs[j], float)
        total = psf.sum() if np.isfinite(psf).all() else np.nan
        if not total > 0:
            flag[members] |= FLAGS["BAD_PSF"]
            continue
        op = metacal_operation(psf / total, step, psf_kind)
        if not op.passed:
            flag[members] |= FLAGS["METACAL_REFUSED"]
        _measure_group(op, stack, members, sky, bool(fixnoise), seed, int(galaxy_id), out)
    dead = (flag & _DEAD) != 0
    for k in ("e1_corr", "e2_corr", "R11", "R12", "R21", "R22", "R2", "sigma_e", "snr"):
        out[k][dead] = np.nan
    return out


def _measure_group(op, stack, members, sky, fixnoise, seed, galaxy_id, out):
    """Metacal images and measurements of the images ``members`` sharing the operation ``op``."""
    n_img, ny, nx = len(members), stack.shape[1], stack.shape[2]
    images = np.empty((n_img, 5, ny, nx))
    for j, i in enumerate(members):
        images[j] = op.images(stack[i])
    noisy = sky[members] > 0
    if fixnoise and noisy.any():
        where = np.flatnonzero(noisy)
        fields = _fixnoise_fields((ny, nx), sky, members[where], seed, galaxy_id)
        for j, f in zip(where, fields):
            images[j] += np.rot90(op.images(f), k=-1, axes=(-2, -1))
    flat = images.reshape(n_img * 5, ny, nx)
    mom = adaptive_moment_arrays(flat, np.full(n_img * 5, 0.5 * (nx - 1)), np.full(n_img * 5, 0.5 * (ny - 1)))
    e = np.stack([mom["e1"], mom["e2"]], axis=-1).reshape(n_img, 5, 2)
    f = mom["flag"].reshape(n_img, 5)
    flag = out["flag"]
    flag[members] |= np.bitwise_or.reduce(f, axis=1).astype(np.uint32)
    out["e1_corr"][members] = e[:, 0, 0]
    out["e2_corr"][members] = e[:, 0, 1]
    # R_ij = d e_i / d g_j: images 1p, 1m shear g1, 2p, 2m shear g2
    for a in range(2):
        out[f"R{a + 1}1"][members] = (e[:, 1, a] - e[:, 2, a]) / (2.0 * op.step)
        out[f"R{a + 1}2"][members] = (e[:, 3, a] - e[:, 4, a]) / (2.0 * op.step)
    pm = op.psf_moments()
    t = (mom["Mxx"] + mom["Myy"]).reshape(n_img, 5)[:, 0]
    if pm["flag"][0] != 0:
        flag[members] |= FLAGS["PSF_MOMENTS_FAILED"]
    else:
        out["R2"][members] = 1.0 - (pm["Mxx"][0] + pm["Myy"][0]) / t
    sigma = mom["sigma"].reshape(n_img, 5)[:, 0]
    amp = mom["flux"].reshape(n_img, 5)[:, 0]
    var = sky[members]
    if noisy.any():
        var = var * _effective_variance(op, (ny, nx), np.where(np.isfinite(sigma), sigma, 1.0), fixnoise)
    with np.errstate(invalid="ignore", divide="ignore"):
        noise = np.sqrt(4.0 * np.pi * var) * sigma
        out["snr"][members] = amp / noise
        out["sigma_e"][members] = 2.0 * noise / amp
