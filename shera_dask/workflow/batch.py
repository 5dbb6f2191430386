"""The batch task a worker runs: read its galaxies, reconvolve every variant, noise, measure, write.

:func:`process_batch` is the task; everything it shares with the other batches of the process
(the catalogue, the run's target PSF and its moments, the estimator groups) is cached per process,
keyed by the run configuration's JSON.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import functools
import json
import math
import os
import time
import traceback
import warnings
from pathlib import Path

import numpy as np

from .. import stamps
from ..catalog import open_catalog
from ..config import RunConfig
from ..errors import (
    BandLimitError,
    ConfigError,
    DataError,
    InputError,
    SheraError,
)
from ..kernel import jacobians, reconvolve, transfer_function
from ..measurement.estimators import plugin_problems, resolve_estimator
from ..measurement.flags import FLAG_DOC, FLAGS
from ..measurement.hsm import adaptive_moment_arrays
from ..measurement.results import group_keys, measure_for_store, top_level_values
from ..noise import (
    correlation_from_pixels,
    cosmos_correlation,
    noise_realizations,
    noise_summary,
    pad_with_noise,
    propagated_noise_power,
    symmetrized_power,
    whitening_shortfall,
)
from ..store import (
    MEASUREMENT_KEYS,
    POSITION_VARIABLES,
    PSF_VARIABLES,
    measurement_group,
    store_attrs,
)
from ..store_chunks import write_region
from ..streams import (
    PADDING_STREAM,
    rng_for,
)
from ..wcs import (
    frame_extent,
    is_square,
    kernel_jacobians,
    pixel_frame,
    sky_group,
    sky_psf_moments,
)

#: bits of the per-galaxy ``galaxy_flag``
GALAXY_FLAGS = {
    "INPUT_ERROR": 1,        # stamp or PSF unreadable or invalid (DataError / InputError): not simulated
    "NO_FLUX": 2,            # stamp with non-positive total flux (or no magnitude at all): not simulated
    "BAND_LIMIT": 4,         # some variant violates the band-limit condition (paper section 5.2)
    "EDGE": 8,               # some noiseless image has edge flux > 0.01 of its peak (section 8.2.1)
    "STAMP_TOO_SMALL": 16,   # the galaxy's ideal stamp (section 4.1) is larger than the run's stamp_size
    "NOISE_ERROR": 32,       # noise failed, or whitening/symmetrization fell short of the propagated COSMOS noise
    "FAILED": 64,            # unexpected error while simulating; message in the batch table
}
#: per-image ``flag`` bit set when the galaxy never reached the measurement
#: (outside the bits of :data:`shera_dask.measurement.FLAGS`)
NOT_SIMULATED = 1 << 31
#: AB magnitude of 1 count/s in ACS/WFC F814W: the COSMOS stamps' unit (catalogue MAG =
#: 25.937 - 2.5 log10(stamp_flux) for the bundled COSMOS galaxies); used only when a galaxy has no MAG
HST_F814W_ZEROPOINT = 25.937
#: store variables of the propagated input noise (per galaxy and variant) <- keys of noise.noise_summary
PROPAGATED_NOISE = {"propagated_noise_variance": "noise_variance", "propagated_noise_power_max": "noise_power_max"}
#: per-variant noise records of the store: the propagated noise and, with ``noise.symmetrize``,
#: the per-pixel variance of the N-fold symmetrized noise (the least variance symmetrization reaches)
NOISE_RECORDS = (*PROPAGATED_NOISE, "symmetrized_noise_variance")


def flux_from_magnitude(mag, zeropoint):
    """Total counts of a source of magnitude ``mag`` for a survey of zero point ``zeropoint``.

    ``counts = 10**(-0.4 (mag - zeropoint))``: ``zeropoint`` is the magnitude
    that gives one count.  In SDSS terms (paper appendix A.4) the flux in
    nanomaggies is ``10**(-0.4 (mag - 22.5))`` and the calibration
    ``c`` nanomaggies per count gives ``zeropoint = 22.5 - 2.5 log10(c)``.

    Parameters
    ----------
    mag : float or ndarray
        Magnitude in the target band (catalogue magnitude plus ``target.mag_offset``).
    zeropoint : float
        Magnitude of one count.

    Returns
    -------
    float or ndarray, counts (NaN where ``mag`` is NaN).
    """
    return 10.0 ** (-0.4 * (np.asarray(mag, dtype=float) - float(zeropoint)))


@functools.lru_cache(maxsize=4)
def cached_catalog(source: str):
    return open_catalog(source)


#: glibc malloc settings for worker processes (bytes): see :func:`tune_malloc`
MALLOC_TRIM_THRESHOLD = 64 * 2**20
MALLOC_MMAP_THRESHOLD = 16 * 2**20


@functools.lru_cache(maxsize=1)
def tune_malloc() -> bool:
    """Let glibc keep the batch's temporary arrays on the heap; True if it applied.

    Dask's nanny starts workers with ``MALLOC_TRIM_THRESHOLD_=65536``.  Setting
    any such variable also turns off glibc's adaptive mmap threshold, so every
    array above 128 kB is a fresh ``mmap`` whose pages fault in on first touch
    and go back to the kernel on ``free``: measured here, 28.4 ms of wall time
    per galaxy (8.9 ms of it system time) against 20.4 ms with a 64 MiB trim
    and a 16 MiB mmap threshold.  A worker holds at most ~64 MiB of free heap
    more in exchange.  A no-op where the C library is not glibc.
    """
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(m_trim_threshold, MALLOC_TRIM_THRESHOLD)) and bool(mallopt(m_mmap_threshold,
                                                                                   MALLOC_MMAP_THRESHOLD))


@functools.lru_cache(maxsize=4)
def process_setup(config: RunConfig):
    """Per-process cache of what every batch of a run shares (the configuration arrives parsed)."""
    tune_malloc()

    conditions = config.conditions()
    jac = jacobians(np.asarray(config.shears, float), np.asarray(config.rotations, float))
    shared = None
    target = conditions.shared_target
    if target is not None:
        # one PSF on one pixel grid for the run: its image and moments once per process, its kernel plans reused
        frame = pixel_frame(conditions.fixed_jacobian)[1]
        psf_image = target.image(config.target.stamp_size)
        shared = (target, psf_image, psf_moments(psf_image, target.scale, frame=frame))
    return config, conditions, jac, shared


def psf_moments(psf_image: np.ndarray, scale: float, *, frame=None) -> dict:
    """Adaptive moments of a target PSF image: the store's ``psf_fwhm, psf_e1, psf_e2, psf_sigma``.

    Parameters
    ----------
    psf_image : ndarray (N, N)
        The PSF as used for the measurement (pixel included), on the galaxy's pixel grid.
    scale : float
        Its pixel scale, arcsec/pixel (of a local WCS: sqrt(|det W|), :func:`shera_dask.wcs.pixel_frame`).
    frame : ndarray (2, 2), optional
        The pixel frame of a local WCS: ``psf_e1, psf_e2`` are then on the sky
        (:func:`shera_dask.wcs.sky_psf_moments`); ``psf_sigma`` does not change.

    Returns
    -------
    dict of float
        ``psf_sigma`` = det(M)^(1/4) in pixels, ``psf_e1, psf_e2`` the distortion,
        ``psf_fwhm`` = 2 sqrt(2 ln 2) psf_sigma * scale in arcsec (the FWHM of the
        Gaussian with those moments); NaN where the moments fail.  The same numbers as
        ``measure_arrays(psf_image[None], psf_image)`` (its first adaptive-moment pass),
        without measuring a PSF correction nobody uses.
    """
    ny, nx = psf_image.shape
    m = adaptive_moment_arrays(psf_image[None], np.full(1, 0.5 * (nx - 1)), np.full(1, 0.5 * (ny - 1)))
    sigma = float(m["sigma"][0])
    out = {"psf_sigma": sigma, "psf_e1": float(m["e1"][0]), "psf_e2": float(m["e2"][0]),
           "psf_fwhm": sigma * 2.0 * math.sqrt(2.0 * math.log(2.0)) * float(scale)}
    return sky_psf_moments(out, frame)


def galaxy_frame(given, jac: np.ndarray):
    """A galaxy's kernel Jacobians and pixel frame from its conditions (:class:`shera_dask.survey.GalaxyConditions`).

    Returns ``(jac, frame)``: the run's sky-frame Jacobians composed with the galaxy's pixel frame
    (:func:`shera_dask.wcs.kernel_jacobians`), and the frame, None for a square pixel (nothing changes).
    """
    frame = pixel_frame(given.wcs)[1] if given.wcs is not None else None
    if is_square(frame):
        return jac, None
    return kernel_jacobians(jac, frame), frame


@functools.lru_cache(maxsize=8)
def _store_groups(config: RunConfig, store_path: str):
    """The estimators a batch runs, with the plugins' extra keys, as recorded in the store's root
    attribute ``estimators``: ``(groups, stored)``; a store written before estimator groups
    existed records none: then REGAUSS fills the top-level variables only (``stored`` False)."""
    record = store_attrs(store_path).get("estimators")
    if record is None:
        return [(resolve_estimator("regauss"), ())], False
    groups = []
    for entry in json.loads(record):
        entry = dict(entry)
        extra = tuple(entry.pop("extra", ()))
        groups.append((resolve_estimator(entry), extra))
    return groups, True


#: group attribute value marking sigma_e as the per-component error of the estimate beside it (revision 4)
SIGMA_E_CONVENTION = "error of the estimate"


def group_attrs(est, extra, method: str) -> dict:
    return {"estimator": json.dumps(est.to_dict()), "name": est.name, "kind": est.kind,
            "method": method if est.builtin else "plugin", "extra_keys": json.dumps(list(extra)),
            "e1_e2": ("the PSF-corrected estimate: " + {"shear": "shear g", "metacal": "metacal distortion e of "
                      "the noshear image (R11..R22 its response)"}.get(est.kind, "distortion e")),
            # what sigma_e is (groups written before results revision 4 lack this attribute; fit doubles
            # their built-in distortion estimators' sigma_e, which was GalSim's shear error)
            "sigma_e": "per-component error of e1, e2 (the estimate itself, not sigma_gamma)",
            "sigma_e_convention": SIGMA_E_CONVENTION,
            "flag_meanings": "; ".join(f"{k}={b}: {FLAG_DOC[k]}" for k, b in FLAGS.items())}


@functools.lru_cache(maxsize=1)
def _unit_cosmos_correlation() -> np.ndarray:
    return cosmos_correlation(None)


def read_galaxies(catalog, rows):
    """Read a batch's galaxies; a bad stamp costs only its own galaxy.

    Returns a list of (Galaxy or None, error message or None).
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # PSF renormalisation notes: recorded by the catalogue, not errors
        try:
            return [(g, None) for g in catalog.read_batch(rows)]
        except SheraError:
            out = []
            for row in rows:
                try:
                    out.append((catalog.galaxy(int(row)), None))
                except SheraError as exc:
                    out.append((None, str(exc)))
            return out


def simulate_galaxy(galaxy, config: RunConfig, target, noise, jac, psf_image, groups=None, frame=None):
    """Everything about one galaxy except the store write; pure computation.

    ``jac`` are the kernel's Jacobians (the run's composed with the galaxy's pixel frame), ``frame``
    the pixel frame of a non-square local WCS (None: square pixels): the measured shapes are then
    converted to the sky (:func:`shera_dask.wcs.sky_group`).

    Returns
    -------
    dict with ``noiseless`` (S, R, N, N) float32, ``noisy`` (S, R, n, N, N)
    float32 or None, measurements ``m`` (dict of (S, R, 1 + n) arrays: the top-level
    variables, from the first of ``groups``), ``groups`` (estimator name -> its store
    group's variables, same shapes), kernel
    diagnostics, ``counts``, ``r_half``, ``ideal_size``, ``flag`` and, when
    the input noise is propagated (``noise.whiten``, ``noise.symmetrize`` or
    ``noise.propagate``), ``propagated_noise_variance`` / ``propagated_noise_power_max``
    (S, R), and with ``noise.symmetrize`` ``symmetrized_noise_variance`` (S, R).
    """
    if groups is None:
        groups = [(est, ()) for est in config.estimators()]
    size = config.target.stamp_size
    flag = 0
    r_half = galaxy.r_half if np.isfinite(galaxy.r_half) else stamps.half_light_radius(galaxy.image)
    ideal = stamps.stamp_size(r_half, target.fwhm, galaxy.pixel_scale, target.scale)
    if ideal > size:
        flag |= GALAXY_FLAGS["STAMP_TOO_SMALL"]
    out = {"r_half": r_half, "ideal_size": ideal, "counts": math.nan}

    image = galaxy.image
    correlation = None
    shaped = noise.whiten or bool(noise.symmetrize)   # the added noise depends on the propagated one
    if noise.padding == "noise" or shaped or noise.propagate:
        if noise.correlation == "cosmos" and np.isfinite(galaxy.noise_variance) and galaxy.noise_variance > 0:
            correlation = _unit_cosmos_correlation() * galaxy.noise_variance
    if noise.padding == "noise":
        n_pad = int(math.ceil(size * target.scale * frame_extent(frame) / galaxy.pixel_scale))
        if max(image.shape) < n_pad:
            image = pad_with_noise(image, n_pad, correlation, None,
                                   rng_for(config.seed, galaxy.ident, PADDING_STREAM, 0))

    rec = reconvolve(image, galaxy.psf, target, jac, pixel_scale=galaxy.pixel_scale, size=size,
                     pseudo_deconvolve=config.pseudo_deconvolve)
    out["band_limit_excess"] = np.asarray(rec.band_limit_excess, float)
    out["noise_gain"] = np.asarray(rec.noise_gain, float)
    if not np.all(rec.band_limited):
        flag |= GALAXY_FLAGS["BAND_LIMIT"]
    # the galaxy's flux is the stamp's: the sum of a noise-padded input adds the padding noise's sum
    # (tens of percent for the bundled stamps), which must not rescale the galaxy
    input_flux = rec.input_flux if image is galaxy.image else float(np.sum(galaxy.image, dtype=np.float64))
    mag = galaxy.mag
    if not np.isfinite(mag) and input_flux > 0:
        # no catalogue magnitude (SHERA per-galaxy files): the stamp's own F814W flux
        mag = HST_F814W_ZEROPOINT - 2.5 * math.log10(input_flux)
    counts = float(flux_from_magnitude(mag + config.target.mag_offset, config.target.zeropoint))
    if not (np.isfinite(counts) and input_flux > 0):
        out["flag"] = flag | GALAXY_FLAGS["NO_FLUX"]
        return out
    scale = counts / input_flux
    out["counts"] = counts
    noiseless = (rec.images * scale).astype(np.float32)
    out["noiseless"] = noiseless
    edge = np.asarray(stamps.edge_flux_ratio(noiseless), float)
    out["edge_ratio"] = edge
    if np.any(edge > stamps.EDGE_FLUX_LIMIT):
        flag |= GALAXY_FLAGS["EDGE"]

    stack = noiseless.astype(np.float64)[:, :, None]
    out["noisy"] = None
    power = None
    if shaped or noise.propagate:
        try:
            if correlation is None:
                correlation = correlation_from_pixels(galaxy.image)
            tf, qx, qy, _ = transfer_function(galaxy.psf, target, jac, pixel_scale=galaxy.pixel_scale,
                                              size=size, pseudo_deconvolve=config.pseudo_deconvolve)
            # stationary input noise covering the output footprint: the output stamp is a cut-out
            # of the kernel's internal grid, not the periodic grid of the stamp's own size
            power = propagated_noise_power(correlation, tf, qx, qy, flux_scale=scale)
            summary = noise_summary(power)
            out.update({name: summary[key] for name, key in PROPAGATED_NOISE.items()})
            if noise.symmetrize:
                out["symmetrized_noise_variance"] = noise_summary(
                    symmetrized_power(power, noise.symmetrize))["noise_variance"]
        except SheraError:
            flag |= GALAXY_FLAGS["NOISE_ERROR"]
            power = None
    if noise.kind != "none" and noise.realizations > 0:
        try:
            if shaped:
                if power is None:
                    raise InputError("the propagated input noise could not be computed")
                if noise.whiten:
                    short = whitening_shortfall(power, noise.pixel_variance)
                else:
                    short = out["symmetrized_noise_variance"] - noise.pixel_variance
                if noise.on_shortfall == "flag" and np.any(short > 0):
                    flag |= GALAXY_FLAGS["NOISE_ERROR"]  # whitened / symmetrized as far as possible
            noisy = noise_realizations(stack[:, :, 0], noise, seed=config.seed, galaxy_id=galaxy.ident,
                                       propagated_power=power if shaped else None).astype(np.float32)
        except SheraError:
            flag |= GALAXY_FLAGS["NOISE_ERROR"]
            noisy = np.full(noiseless.shape[:2] + (noise.realizations,) + noiseless.shape[2:], np.nan,
                            np.float32)
        out["noisy"] = noisy
        stack = np.concatenate([stack, noisy.astype(np.float64)], axis=2)
    # one call per galaxy: the numbers cannot depend on which galaxies share a batch
    method = config.measurement["method"]

    noiseless = np.arange(stack.shape[2]) == 0   # the noiseless column (metacal measures it without noise)
    out["groups"] = {est.name: sky_group(measure_for_store(est, stack, psf_image, noise.pixel_variance, method=method,
                                                           extra=extra, seed=config.seed, galaxy_id=galaxy.ident,
                                                           noiseless=noiseless), frame, est.kind)
                     for est, extra in groups}
    out["m"] = top_level_values(groups[0][0], out["groups"][groups[0][0].name])
    out["flag"] = flag
    return out


def empty_group(keys, n: int, S: int, R: int, realizations: int) -> dict:
    """Arrays of an estimator group for ``n`` galaxies not (yet) measured: NaN, ``flag`` NOT_SIMULATED."""
    arrays = {}
    for key in keys:
        fill = NOT_SIMULATED if key == "flag" else 0 if key == "plugin_flag" else np.nan
        dtype = np.uint32 if key == "flag" else np.int64 if key == "plugin_flag" else np.float64
        arrays[key] = np.full((n, S, R), fill, dtype)
        if realizations:
            arrays[f"{key}_noisy"] = np.full((n, S, R, realizations), fill, dtype)
    return arrays


def _empty_batch(config: RunConfig, n: int, realizations: int, groups=(), positions: bool = False) -> dict:
    S, R, N = len(config.shears), len(config.rotations), config.target.stamp_size
    arrays = {"noiseless": np.full((n, S, R, N, N), np.nan, np.float32)}
    for est, extra in groups:
        for key, value in empty_group(group_keys(est, extra), n, S, R, realizations).items():
            arrays[f"{measurement_group(est.name)}/{key}"] = value
        arrays[f"{measurement_group(est.name)}/completed"] = np.ones(n, bool)
    for key in MEASUREMENT_KEYS:
        fill = NOT_SIMULATED if key == "flag" else np.nan
        dtype = np.uint32 if key == "flag" else np.float64
        arrays[key] = np.full((n, S, R), fill, dtype)
        if realizations:
            arrays[f"{key}_noisy"] = np.full((n, S, R, realizations), fill, dtype)
    if realizations:
        arrays["noisy"] = np.full((n, S, R, realizations, N, N), np.nan, np.float32)
    for key in ("band_limit_excess", "noise_gain", "edge_ratio", *NOISE_RECORDS):
        arrays[key] = np.full((n, S, R), np.nan)
    arrays["target_psf"] = np.full((n, N, N), np.nan)
    for key in PSF_VARIABLES:
        arrays[key] = np.full(n, np.nan)
    arrays["wcs_jacobian"] = np.full((n, 2, 2), np.nan)
    if positions:
        for key in POSITION_VARIABLES:
            arrays[key] = np.full(n, np.nan)
    arrays["r_half"] = np.full(n, np.nan)
    arrays["counts"] = np.full(n, np.nan)
    arrays["ideal_size"] = np.zeros(n, np.int32)
    arrays["galaxy_flag"] = np.zeros(n, np.uint32)
    arrays["completed"] = np.ones(n, bool)
    return arrays


def process_batch(bounds, config: RunConfig, store_path: str) -> dict:
    """Simulate, measure and store the galaxies ``bounds = (start, stop)`` of a run.

    Runs on a worker.  Writes the batch's chunks of every array in the store
    (``completed`` last) and returns a small table.

    Returns
    -------
    dict
        ``start, stop``; ``ident`` (n,), ``galaxy_flag`` (n,), ``n_image_flags``
        (n,: noiseless images with a non-zero measurement flag), ``errors``
        (list of (ident, message)), ``seconds``, ``pid``, ``problems`` (what the plugins did against
        their contract, one line each: :func:`~shera_dask.measurement.estimators.plugin_problems`).
    """
    with plugin_problems() as problems:
        table = _process_batch(bounds, config, store_path)
    return {**table, "problems": list(problems)}


def _process_batch(bounds, config: RunConfig, store_path: str) -> dict:
    t0 = time.perf_counter()
    start, stop = int(bounds[0]), int(bounds[1])
    config, conditions, jac, shared = process_setup(config)
    groups, stored = _store_groups(config, store_path)
    catalog = cached_catalog(config.catalog)
    rows = run_rows(config, len(catalog))[start:stop]
    n = stop - start
    nr = conditions.noise.realizations if conditions.noise.kind != "none" else 0
    positions = conditions.psf.uses_positions
    arrays = _empty_batch(config, n, nr, groups if stored else (), positions)
    errors = []
    given = conditions.for_batch(catalog, rows, np.arange(start, stop))
    for k, (galaxy, message) in enumerate(read_galaxies(catalog, rows)):
        arrays["wcs_jacobian"][k] = given[k].wcs
        if positions:
            arrays["position_x"][k], arrays["position_y"][k] = given[k].position
        if galaxy is None:
            arrays["galaxy_flag"][k] = GALAXY_FLAGS["INPUT_ERROR"]
            errors.append((int(catalog.ids[rows[k]]), message))
            continue
        target, noise = given[k].target, given[k].noise
        if target is None:
            arrays["galaxy_flag"][k] = GALAXY_FLAGS["INPUT_ERROR"]
            errors.append((galaxy.ident, given[k].error))
            continue
        jac_k, frame = galaxy_frame(given[k], jac)
        if shared is not None:
            psf_image, psf_m = shared[1], shared[2]
        else:
            psf_image = target.image(config.target.stamp_size)
            psf_m = psf_moments(psf_image, target.scale, frame=frame)
        arrays["target_psf"][k] = psf_image
        for key, value in psf_m.items():
            arrays[key][k] = value
        if noise is None:  # an invalid per-galaxy noise level: noiseless images and their measurements only
            arrays["galaxy_flag"][k] |= GALAXY_FLAGS["NOISE_ERROR"]
            errors.append((galaxy.ident, given[k].error))
            noise = dataclasses.replace(conditions.noise, kind="none", realizations=0, whiten=False)
        else:
            arrays["sky_variance"][k] = noise.pixel_variance
        try:
            res = simulate_galaxy(galaxy, config, target, noise, jac_k, psf_image, groups, frame)
        except (InputError, BandLimitError, DataError) as exc:
            arrays["galaxy_flag"][k] = GALAXY_FLAGS["INPUT_ERROR"]
            errors.append((galaxy.ident, str(exc)))
            continue
        except Exception as exc:  # noqa: BLE001 - one galaxy must not kill the run
            arrays["galaxy_flag"][k] = GALAXY_FLAGS["FAILED"]
            last = traceback.extract_tb(exc.__traceback__)[-1]
            errors.append((galaxy.ident, f"{type(exc).__name__}: {exc} ({Path(last.filename).name}:{last.lineno})"))
            continue
        arrays["galaxy_flag"][k] |= res["flag"]
        for key in ("r_half", "counts", "ideal_size"):
            arrays[key][k] = res[key]
        arrays["band_limit_excess"][k] = res["band_limit_excess"]
        arrays["noise_gain"][k] = res["noise_gain"]
        if "noiseless" not in res:
            continue
        arrays["noiseless"][k] = res["noiseless"]
        arrays["edge_ratio"][k] = res["edge_ratio"]
        for key in NOISE_RECORDS:
            if key in res:
                arrays[key][k] = res[key]
        for key in MEASUREMENT_KEYS:
            value = np.asarray(res["m"][key])
            arrays[key][k] = value[:, :, 0]
            if nr and value.shape[2] > 1:
                arrays[f"{key}_noisy"][k] = value[:, :, 1:]
        if stored:
            for name, values in res["groups"].items():
                for key, value in values.items():
                    arrays[f"{measurement_group(name)}/{key}"][k] = value[:, :, 0]
                    if nr and value.shape[2] > 1:
                        arrays[f"{measurement_group(name)}/{key}_noisy"][k] = value[:, :, 1:]
        if nr and res["noisy"] is not None:
            arrays["noisy"][k] = res["noisy"]
    if config.store["images"] != "all":  # store.images: images the store does not keep
        arrays.pop("noisy", None)
        if config.store["images"] == "none":
            arrays.pop("noiseless")
    for est, _ in groups if stored else ():
        group = measurement_group(est.name)
        if measured_elsewhere(store_path, group):  # `shera-dask measure` wrote it since: that is its own
            arrays = {k: v for k, v in arrays.items() if not k.startswith(group + "/")}
    write_region(store_path, start, arrays, record=True)
    return {
        "start": start,
        "stop": stop,
        "ident": catalog.ids[rows].astype(np.int64),
        "galaxy_flag": arrays["galaxy_flag"].copy(),
        "n_image_flags": (arrays["flag"] != 0).reshape(n, -1).sum(axis=1),
        "errors": errors,
        "seconds": time.perf_counter() - t0,
        "pid": os.getpid(),
    }


def run_rows(config: RunConfig, n_catalog: int) -> np.ndarray:
    """Catalogue row of every galaxy of the run, int64 (G,).

    The catalogue repeated ``config.repeat`` times, cut to the first
    ``config.galaxies`` entries.

    Raises
    ------
    TooManyGalaxies
        ``config.galaxies`` asks for more galaxies than the (repeated) catalogue has.
    """
    total = n_catalog * config.repeat
    if config.galaxies is not None:
        if config.galaxies > total:
            raise TooManyGalaxies(config.galaxies, n_catalog, config.repeat, config.catalog)
        total = config.galaxies
    return np.arange(total, dtype=np.int64) % max(n_catalog, 1)


class TooManyGalaxies(ConfigError):
    """``galaxies: N`` (or ``--galaxies N``) beyond the catalogue's size: a run never quietly runs fewer."""

    def __init__(self, asked: int, n_catalog: int, repeat: int, catalog):
        self.asked, self.n_catalog, self.repeat, self.catalog = asked, n_catalog, repeat, catalog
        super().__init__(self.line("the configuration's galaxies:"))

    def line(self, source: str) -> str:
        """The message, ``source`` naming where the number came from (``--galaxies`` or the configuration)."""
        size = f"{self.n_catalog} galaxies" + (f" x repeat {self.repeat}" if self.repeat > 1 else "")
        where = "the bundled catalogue" if self.catalog in (None, "bundled") else f"the catalogue {self.catalog!r}"
        return (f"{source} {self.asked} asks for more galaxies than {where} has ({size}): "
                f"ask for at most {self.n_catalog * self.repeat}, or leave it out to run them all")


def measured_elsewhere(store_path, group: str) -> bool:
    """Whether a run estimator's group was written again by ``shera-dask measure`` (then a resumed run
    leaves it to that command)."""
    try:
        meta = json.loads((Path(store_path) / group / "zarr.json").read_text())
    except (OSError, ValueError):
        return False
    return meta.get("attributes", {}).get("source") == "shera-dask measure"
