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
3. draws the noise realisations, each seeded from
   ``SeedSequence((seed, ident, variant, realization))``
   (:func:`shera_dask.noise.noise_realizations`);
4. measures every image, noiseless and noisy, with each of the run's estimators
   (``measurement.estimators``; :mod:`shera_dask.measurement`), each into its
   store group ``measurements/<name>``, the first also into the top-level variables;
5. writes its own chunks of the store (:mod:`shera_dask.store`), its
   completion flags last, and returns a small per-galaxy table.

Per-galaxy problems never stop the run: they become bits of ``galaxy_flag``
(:data:`GALAXY_FLAGS`) or per-image measurement flags.  Results do not depend
on the batch size or on the number of workers: every galaxy is simulated,
noised and measured on its own, from its own seeds.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import platform
import sys
import time
import traceback
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .cluster import compute_batches
from .config import RunConfig, load_config
from .errors import BandLimitError, ConfigError, DataError, InputError, SheraError, command_line
from .streams import NOISE_LEVEL_STREAM, PADDING_STREAM, POSITION_STREAM, PSF_STREAM, WCS_STREAM, rng_for
from .survey import conditions_from_config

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


# ------------------------------------------------------------------ worker side

@functools.lru_cache(maxsize=4)
def _catalog(source: str):
    from .catalog import open_catalog

    return open_catalog(source)


#: glibc malloc settings for worker processes (bytes): see :func:`_tune_malloc`
MALLOC_TRIM_THRESHOLD = 64 * 2**20
MALLOC_MMAP_THRESHOLD = 16 * 2**20


@functools.lru_cache(maxsize=1)
def _tune_malloc() -> bool:
    """Let glibc keep the batch's temporary arrays on the heap; True if it applied.

    Dask's nanny starts workers with ``MALLOC_TRIM_THRESHOLD_=65536``.  Setting
    any such variable also turns off glibc's adaptive mmap threshold, so every
    array above 128 kB is a fresh ``mmap`` whose pages fault in on first touch
    and go back to the kernel on ``free``: measured here, 28.4 ms of wall time
    per galaxy (8.9 ms of it system time) against 20.4 ms with a 64 MiB trim
    and a 16 MiB mmap threshold.  A worker holds at most ~64 MiB of free heap
    more in exchange.  A no-op where the C library is not glibc.
    """
    import ctypes
    import ctypes.util

    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(m_trim_threshold, MALLOC_TRIM_THRESHOLD)) and bool(mallopt(m_mmap_threshold,
                                                                                   MALLOC_MMAP_THRESHOLD))


@functools.lru_cache(maxsize=4)
def _setup(config_json: str):
    """Per-process cache of what every batch of a run shares."""
    from .kernel import jacobians

    _tune_malloc()

    config = RunConfig.from_dict(json.loads(config_json), check=False)
    conditions = conditions_from_config(config)
    jac = jacobians(np.asarray(config.shears, float), np.asarray(config.rotations, float))
    shared = None
    target = conditions.shared_target
    if target is not None:
        # one PSF on one pixel grid for the run: its image and moments once per process, its kernel plans reused
        from .wcs import pixel_frame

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
    from .measurement.hsm import adaptive_moment_arrays
    from .wcs import sky_psf_moments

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
    from .wcs import is_square, kernel_jacobians, pixel_frame

    frame = pixel_frame(given.wcs)[1] if given.wcs is not None else None
    if is_square(frame):
        return jac, None
    return kernel_jacobians(jac, frame), frame


@functools.lru_cache(maxsize=8)
def _store_groups(config_json: str, store_path: str):
    """The estimators a batch runs, with the plugins' extra keys, as recorded in the store's root
    attribute ``estimators``: ``(groups, stored)``; a store written before estimator groups
    existed records none: then REGAUSS fills the top-level variables only (``stored`` False)."""
    from .measurement.estimators import resolve_estimator
    from .store import store_attrs

    record = store_attrs(store_path).get("estimators")
    if record is None:
        return [(resolve_estimator("regauss"), ())], False
    groups = []
    for entry in json.loads(record):
        entry = dict(entry)
        extra = tuple(entry.pop("extra", ()))
        groups.append((resolve_estimator(entry), extra))
    return groups, True


def run_groups(config: RunConfig) -> list:
    """``(Estimator, extra keys)`` of every estimator of a run: the plugins are imported and
    called once on a test image (a round Gaussian PSF of sigma 1.5 px on the stamp grid) to
    learn their extra outputs (ConfigError if one cannot be imported)."""
    from .measurement.estimators import plugin_keys

    n = config.target.stamp_size
    y, x = np.mgrid[:n, :n] - 0.5 * (n - 1)
    psf_image = np.exp(-0.5 * (x * x + y * y) / 1.5 ** 2)
    groups = []
    for est in config.estimators():
        try:
            extra = () if est.builtin else plugin_keys(est, psf_image)
        except InputError as exc:
            raise ConfigError(str(exc), key="measurement.estimators") from None
        groups.append((est, extra))
    return groups


#: group attribute value marking sigma_e as the per-component error of the estimate beside it (revision 4)
SIGMA_E_CONVENTION = "error of the estimate"


def group_attrs(est, extra, method: str) -> dict:
    from .measurement.flags import FLAG_DOC, FLAGS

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
    from .noise import cosmos_correlation

    return cosmos_correlation(None)


def _read_galaxies(catalog, rows):
    """Read a batch's galaxies; a bad stamp costs only its own galaxy.

    Returns a list of (Galaxy or None, error message or None).
    """
    import warnings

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


def _simulate_galaxy(galaxy, config: RunConfig, target, noise, jac, psf_image, groups=None, frame=None):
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
    from . import stamps
    from .kernel import reconvolve, transfer_function
    from .measurement.results import measure_for_store, top_level_values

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
        from .noise import pad_with_noise

        from .wcs import frame_extent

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
        from .noise import correlation_from_pixels, noise_summary, propagated_noise_power, symmetrized_power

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
        from .noise import noise_realizations, whitening_shortfall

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
    from .wcs import sky_group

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
    from .measurement.results import group_keys
    from .store import MEASUREMENT_KEYS, POSITION_VARIABLES, PSF_VARIABLES, measurement_group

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


def process_batch(bounds, config_json: str, store_path: str) -> dict:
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
    from .measurement.estimators import plugin_problems

    with plugin_problems() as problems:
        table = _process_batch(bounds, config_json, store_path)
    return {**table, "problems": list(problems)}


def _process_batch(bounds, config_json: str, store_path: str) -> dict:
    from .store import MEASUREMENT_KEYS, measurement_group, write_region

    t0 = time.perf_counter()
    start, stop = int(bounds[0]), int(bounds[1])
    config, conditions, jac, shared = _setup(config_json)
    groups, stored = _store_groups(config_json, store_path)
    catalog = _catalog(config.catalog)
    rows = run_rows(config, len(catalog))[start:stop]
    n = stop - start
    nr = conditions.noise.realizations if conditions.noise.kind != "none" else 0
    positions = conditions.psf.uses_positions
    arrays = _empty_batch(config, n, nr, groups if stored else (), positions)
    errors = []
    given = conditions.for_batch(catalog, rows, np.arange(start, stop))
    for k, (galaxy, message) in enumerate(_read_galaxies(catalog, rows)):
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
            res = _simulate_galaxy(galaxy, config, target, noise, jac_k, psf_image, groups, frame)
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
        if _measured_elsewhere(store_path, group):  # `shera-dask measure` wrote it since: that is its own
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


def _warm(config_json: str) -> None:
    """Import everything a batch uses and load its compiled code, by simulating one galaxy (discarded)."""
    from . import store  # noqa: F401 - zarr and the raw chunk writer

    config, conditions, jac, shared = _setup(config_json)
    catalog = _catalog(config.catalog)
    rows = run_rows(config, len(catalog))[:1]
    groups = run_groups(config)  # with the plugins' extra outputs, as the batches measure them
    from .measurement.estimators import plugin_problems

    with plugin_problems():  # the batches report what a plugin does; the discarded galaxy says nothing
        for (galaxy, _), given in zip(_read_galaxies(catalog, rows), conditions.for_batch(catalog, rows, [0])):
            if galaxy is not None and given.target is not None and given.noise is not None:
                psf_image = shared[1] if shared else given.target.image(config.target.stamp_size)
                jac_k, frame = galaxy_frame(given, jac)
                _simulate_galaxy(galaxy, config, given.target, given.noise, jac_k, psf_image, groups, frame)


def _warm_up_plugin(config_json: str):
    from distributed import WorkerPlugin

    class WarmUp(WorkerPlugin):
        """Runs :func:`_warm` when a worker starts or joins (off the worker's event loop)."""

        name = "shera-dask-warm-up"

        def __init__(self, config_json: str):
            self.config_json = config_json

        async def setup(self, worker):
            import asyncio

            def warm():
                try:
                    _warm(self.config_json)
                except Exception:  # noqa: BLE001 - best effort: the batches report real errors
                    pass

            await asyncio.get_running_loop().run_in_executor(None, warm)

    return WarmUp(config_json)


def warm_up(client, config_json: str) -> None:
    """Warm every worker of ``client`` up for the run ``config_json``; returns when they are warm.

    A new worker process spends ~2 s importing the numerical modules and
    loading their compiled (numba) code on its first galaxy.  This runs that
    first galaxy (the run's first, discarded) on every worker now, and on
    every worker that joins later (batch-system jobs, restarted workers),
    through a worker plugin.  :func:`run` calls it from the thread that
    starts its cluster, so that it overlaps with the client's planning.
    Errors are ignored here (the batches report them).
    """
    client.register_plugin(_warm_up_plugin(config_json))


#: modules whose compiled (numba, ``cache=True``) functions a batch runs
COMPILED_MODULES = ("shera_dask.kernel.deconvolution", "shera_dask.kernel.reconvolution", "shera_dask.stamps",
                    "shera_dask.measurement.adaptive")


def compiled_code_cached() -> bool | None:
    """Whether numba's on-disk cache holds every compiled function of :data:`COMPILED_MODULES` for
    their current source (then a worker loads them in ~2 s instead of compiling them for ~30 s);
    None where that cannot be told (numba's cache internals changed).  Workers on this machine
    share this cache; remote workers have their own."""
    import importlib

    try:
        from numba.core.registry import CPUDispatcher

        for name in COMPILED_MODULES:
            module = importlib.import_module(name)
            for value in vars(module).values():
                cache = getattr(value, "_cache", None)
                if isinstance(value, CPUDispatcher) and value.__module__ == name and hasattr(cache, "_cache_file") \
                        and not cache._cache_file._load_index():   # missing, or of another source
                    return False
    except Exception:  # noqa: BLE001 - private numba API: unknown, not an error
        return None
    return True


class _ClusterInBackground:
    """The run's own cluster, started and warmed up (:func:`warm_up`) in a thread while the client plans."""

    def __init__(self, config: RunConfig, quiet: bool, config_json: str):
        from concurrent.futures import ThreadPoolExecutor

        self._context = _open_client(config, quiet)
        self._quiet = quiet
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="shera-dask-cluster")
        self._started = self._pool.submit(self._start, config_json)

    def _start(self, config_json: str):
        client = self._context.__enter__()
        try:
            if compiled_code_cached() is not True:  # the workers compile it in their warm-up: a long silence
                _stage(not self._quiet, "compiling the measurement kernels on the workers (first run after an "
                                        "install or update only, ~30 s)...")
            warm_up(client, config_json)
        except Exception:  # noqa: BLE001 - warming up is an optimisation
            pass
        return client

    def client(self):
        """The connected client (waits for the start; raises what the start raised)."""
        return self._started.result()

    def close(self) -> None:
        """Close the cluster (after waiting for its start to finish)."""
        self._pool.shutdown(wait=True)
        if self._started.exception() is None:  # a failed start has cleaned up after itself
            self._context.__exit__(None, None, None)


# ------------------------------------------------------------------ client side

def package_versions() -> dict:
    """Versions of Python and the packages that determine the numbers."""
    from importlib import metadata

    from . import __version__

    versions = {"shera_dask": __version__, "python": platform.python_version()}
    for name in ("numpy", "scipy", "astropy", "finufft", "dask", "distributed", "zarr", "xarray", "galsim"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return versions


@dataclass
class RunSummary:
    """What a run did; ``str(summary)`` is the text the command line prints.

    Attributes
    ----------
    store : str
        Path of the Zarr store.
    n_galaxies, n_batches : int
        Size of the run.
    n_computed, n_skipped : int
        Batches computed now / found complete (``resume``).
    n_flagged : int
        Galaxies with a non-zero ``galaxy_flag``.
    flag_counts : dict
        Galaxies per :data:`GALAXY_FLAGS` bit.
    n_images : int
        Images per galaxy (noiseless + noisy).
    seconds : float
        Wall-clock time of the run (planning to consolidation).
    dashboard : str or None
        Dask dashboard address.
    errors : list of (ident, message)
        Galaxies that failed in this invocation.
    calibration : object or None
        Result of :func:`shera_dask.calibration.fit_shear_bias` of the noiseless
        measurements (default cuts, the paper's weights) when available.
    calibration_error : str or None
        Why the calibration could not be computed.
    calibration_noisy : object or None
        The noisy fit (default noisy cuts) with its bias budget, for runs with noise.
    calibration_noisy_error : str or None
        Why the noisy fit could not be computed.
    calibration_metacal : object or None
        The noiseless fit of the run's metacal estimator (``g_hat = <R>^-1 <e>``), when it has
        one besides its first estimator.
    calibration_metacal_error : str or None
        Why that fit could not be computed.
    estimator_notes : list of str
        What the run's plugins did against their contract (docs/estimators.md), each line once.
    failed_estimators : list of str
        The run's estimators that failed on every image (all flagged ``ESTIMATOR_ERROR``):
        ``shera-dask run`` exits 1 after writing the store.
    store_bytes : int
        Size of the store's files on disk.
    timings : dict
        Seconds spent in ``plan`` (inputs, layout and the store's attributes), ``start``
        (whatever the start of :func:`run`'s own cluster and the workers' warm-up, their
        first-run compilation included, take beyond the planning they overlap with, and the
        store's creation), ``compute`` (the batches: the time the progress bar shows),
        ``finalize`` and ``calibration``; they add up to ``seconds``.
    """

    store: str
    n_galaxies: int
    n_batches: int
    n_computed: int
    n_skipped: int
    n_flagged: int
    flag_counts: dict
    n_images: int
    seconds: float
    dashboard: str | None = None
    errors: list = field(default_factory=list)
    calibration: object = None
    calibration_error: str | None = None
    timings: dict = field(default_factory=dict)
    store_bytes: int = 0
    cut_counts: list | None = None
    calibration_noisy: object = None
    calibration_noisy_error: str | None = None
    calibration_metacal: object = None
    calibration_metacal_error: str | None = None
    estimator_notes: list = field(default_factory=list)
    failed_estimators: list = field(default_factory=list)

    def __str__(self) -> str:
        lines = [
            f"shera-dask run: {self.n_galaxies} galaxies x {self.n_images} images in {self.seconds:.1f} s "
            f"({self.n_computed} batches computed, {self.n_skipped} already complete)",
            f"  flagged galaxies: {self.n_flagged}"
            + (" (" + ", ".join(f"{k.lower()} {v}" for k, v in self.flag_counts.items() if v) + ")"
               if self.n_flagged else ""),
            f"  store: {self.store} ({self.store_bytes / 1e6:.1f} MB on disk, "
            f"{self.store_bytes / max(self.n_galaxies, 1) / 1e3:.1f} kB per galaxy)",
            "  open it: " + command_line("python", "-c",
                                         f"import xarray as xr; ds = xr.open_zarr({str(self.store)!r}); print(ds)"),
        ]
        if self.timings:  # the progress bar times the batches alone; the total above is all of these
            t = self.timings
            lines.append(f"  time: {t['plan']:.1f} s planning, {t['start']:.1f} s starting the cluster and warming "
                         f"up its workers (beyond the planning), {t['compute']:.1f} s computing the batches (the "
                         f"progress bar's time), {t['finalize'] + t['calibration']:.1f} s finalizing and calibrating")
        for ident, message in self.errors[:5]:
            lines.append(f"  galaxy {ident}: {message}")
        if len(self.errors) > 5:
            lines.append(f"  ... and {len(self.errors) - 5} more galaxy errors")
        for note in self.estimator_notes:  # each once, however many workers met it
            lines.append(f"  {note}")
        for name in self.failed_estimators:
            lines.append(f"  FAILED: estimator {name!r} failed on every image (all flagged ESTIMATOR_ERROR; "
                         "the store is written, the command exits 1)")
        if self.calibration is not None:
            lines.append(f"  shear calibration (noiseless; {_fit_words(self.calibration)}):")
            lines.extend("    " + line for line in _calibration_table(self.calibration).splitlines())
        elif self.calibration_error:
            lines.append(f"  shear calibration not computed: {self.calibration_error}")
        if self.calibration_noisy is not None:
            lines.append(f"  shear calibration (noisy; {_fit_words(self.calibration_noisy)}):")
            lines.extend("    " + line for line in _calibration_table(self.calibration_noisy).splitlines())
        elif self.calibration_noisy_error:
            lines.append(f"  noisy shear calibration not computed: {self.calibration_noisy_error}")
        if self.calibration_metacal is not None:
            lines.append(f"  shear calibration of metacal (noiseless, g_hat = <R>^-1 <e>; "
                         f"{_fit_words(self.calibration_metacal)}):")
            lines.extend("    " + line for line in _calibration_table(self.calibration_metacal).splitlines())
        elif self.calibration_metacal_error:
            lines.append(f"  metacal shear calibration not computed: {self.calibration_metacal_error}")
        if self.cut_counts and (self.calibration is not None or self.calibration_error):
            from .calibration import cut_counts_in_words, sample_size_note

            lines.append(f"  selection: {cut_counts_in_words(self.cut_counts)}")
            note = sample_size_note(self.cut_counts[-1][1])
            if note:
                lines.append(f"  NOTE: {note}")
        return "\n".join(lines)


def _fit_words(result) -> str:
    """The cuts and weights of a fit, in words (as applied)."""
    from .calibration import Cuts, describe_cuts

    try:
        kind = result.attrs.get("estimate_kind", "distortion")
        cuts = describe_cuts(Cuts.from_dict(json.loads(result.attrs["cuts"])), kind)
    except Exception:  # noqa: BLE001 - a result without attributes is shown without them
        return "default cuts"
    rms = "g_rms" if kind == "shear" else "e_rms"
    weights = (f"w_COSMOS/(sigma_e^2 + {rms}^2)" if int(result.attrs.get("noisy", 0))
               else f"w_COSMOS/{rms}^2")
    return f"cuts {cuts}; weights {weights}"


def _calibration_table(result) -> str:
    try:
        m = {k: float(result[k]) for k in ("m1", "m2", "c1", "c2", "m1_err", "m2_err", "c1_err", "c2_err")}
        n = int(result["n_galaxies"])
    except Exception:  # noqa: BLE001 - an unexpected result type is shown as it is
        return str(result)
    text = (f"m1 = {m['m1']:+.2e} +- {m['m1_err']:.1e}   c1 = {m['c1']:+.2e} +- {m['c1_err']:.1e}\n"
            f"m2 = {m['m2']:+.2e} +- {m['m2_err']:.1e}   c2 = {m['c2']:+.2e} +- {m['c2_err']:.1e}\n")
    alpha = {k: float(result[k]) for k in ("alpha1", "alpha2", "alpha1_err", "alpha2_err") if k in result}
    if len(alpha) == 4 and np.isfinite([alpha["alpha1"], alpha["alpha2"]]).any():  # per-galaxy PSFs
        text += (f"alpha1 = {alpha['alpha1']:+.3e} +- {alpha['alpha1_err']:.1e}   "
                 f"alpha2 = {alpha['alpha2']:+.3e} +- {alpha['alpha2_err']:.1e}   (PSF leakage)\n")
    if "dm1_noise" in result:  # the noisy fit's bias budget
        b = {k: float(result[k]) for k in ("dm1_noise", "dm2_noise", "dm1_noise_err", "dm2_noise_err",
                                           "m1_responsivity", "m2_responsivity")}
        text += (f"noise bias (noisy m minus noiseless m, same galaxies): dm1 = {b['dm1_noise']:+.2e} +- "
                 f"{b['dm1_noise_err']:.1e}, dm2 = {b['dm2_noise']:+.2e} +- {b['dm2_noise_err']:.1e}; from the "
                 f"responsivity {b['m1_responsivity']:+.2e}, {b['m2_responsivity']:+.2e}\n")
    return text + f"({n} galaxies)"


def _layout(config: RunConfig, catalog, noise, groups=()):
    from .measurement.results import group_keys
    from .store import CATALOG_COLUMNS, OPTIONAL_CATALOG_COLUMNS, StoreLayout
    from .survey import MODEL_KINDS

    rows = run_rows(config, len(catalog))
    return StoreLayout(
        ids=catalog.ids[rows].astype(np.int64),
        shears=np.asarray(config.shears, float).reshape(-1, 2),
        rotations=np.asarray(config.rotations, float),
        realizations=noise.realizations if noise.kind != "none" else 0,
        stamp_size=config.target.stamp_size,
        batch_size=config.batch_size_for(len(rows)),
        catalog={k: np.asarray(catalog.table[k], float)[rows] for k in CATALOG_COLUMNS + OPTIONAL_CATALOG_COLUMNS
                 if k in catalog.table},
        catalog_index=rows,
        images=config.store["images"],
        groups=tuple((est.name, group_keys(est, extra), group_attrs(est, extra, config.measurement["method"]))
                     for est, extra in groups),
        positions=str(config.target.psf.get("kind", "")).lower() in MODEL_KINDS,
    )


#: raised whenever a change of the code changes what a run stores for the same configuration (a resumed
#: run must equal an uninterrupted one, so a store is resumed only by code of its own revision).
#: 2: the kernel subtracts the far-field wrap-around of its internal grid (images change by ~1e-5 of the
#: peak); the native HSM flags low-S/N images where galsim.hsm fails (more NOT_CONVERGED / REGAUSS_FAILED)
#: 3: the wrap-around is subtracted to second order in the galaxy's size, on a 3-FWHM margin (images
#: change by ~1e-6 of the peak)
#: 4: sigma_e of the distortion estimators (REGAUSS, BJ, LINEAR) is the distortion's error, twice GalSim's
#: corrected_shape_err (before: the shear error, half as large)
#: 5: metacal's fixnoise fields draw from a stream of their own (they shared one with the positions of PSF
#: models); ``measurements/<name>`` groups name their variables as the top level does
RESULTS_REVISION = 5
#: what each revision changed, said when a store of an older one is refused
RESULTS_REVISION_CHANGES = {
    2: "the kernel subtracts the wrap-around of its internal grid and the native HSM flags low-S/N images "
       "as galsim.hsm does",
    3: "the wrap-around is subtracted to second order, on a 3-FWHM margin",
    4: "sigma_e of the distortion estimators (REGAUSS, BJ, LINEAR) is now the distortion's error, twice "
       "GalSim's corrected_shape_err (it was the shear error)",
    5: "metacal's fixnoise fields draw from a random stream of their own (they shared the stream of the PSF "
       "models' positions), and measurements/<name> groups name the estimate e1_corr, e2_corr as the top level",
}


def _root_attrs(config: RunConfig, conditions, groups=()) -> dict:
    psf_description = conditions.psf.describe()
    if conditions.wcs is not None:
        psf_description.pop("scale", None)  # a stand-in: each galaxy's pixel grid is its target.wcs
    pixel_scale = conditions.pixel_scale
    attrs = {
        "config": config.to_json(),
        "versions": package_versions(),
        "results_revision": RESULTS_REVISION,
        "seed": config.seed,
        "title": "shera-dask reconvolved COSMOS galaxies and their shape measurements",
        "target_psf": json.dumps(psf_description, default=str),
        "pixel_scale": pixel_scale if math.isfinite(pixel_scale) else None,
        "galaxy_flag_bits": json.dumps(GALAXY_FLAGS),
        "image_flag_not_simulated": NOT_SIMULATED,
        "noise_seeding": ("numpy.random.SeedSequence((seed, galaxy, rotation, realization)) for every shear "
                          "(noise.paired)" if conditions.noise.paired else
                          "numpy.random.SeedSequence((seed, galaxy, shear * n_rotation + rotation, realization))"),
        "per_galaxy_psf": conditions.shared_target is None,
        "per_galaxy_noise": sorted(conditions.levels),
        # the run's estimators (first: the top-level variables and `fit`'s default), plugin extra keys
        "estimators": json.dumps([{**est.to_dict(), "extra": list(extra)} for est, extra in groups]),
        "shapes_frame": ("sky: shapes, moments and PSF distortions on the sky (u, v) of each galaxy's local WCS "
                         "wcs_jacobian (docs/interfaces.md)"),
    }
    if conditions.wcs is not None:
        attrs["target_wcs"] = json.dumps(conditions.wcs.describe())
        if not conditions.wcs.fixed:
            attrs["wcs_seeding"] = (f"entry p of a local WCS: numpy.random.SeedSequence((seed, galaxy, {WCS_STREAM}, p)), "
                                    "p = index in (dudx, dudy, dvdx, dvdy)")
    if conditions.psf.uses_positions:
        attrs["position_seeding"] = (f"coordinate p of a galaxy's position: numpy.random.SeedSequence((seed, galaxy, "
                                     f"{POSITION_STREAM}, p)), p = 0 for x, 1 for y")
    target = conditions.shared_target
    if target is not None:  # one PSF: its moments also as attributes (the variables hold them per galaxy)
        from .wcs import pixel_frame

        frame = pixel_frame(conditions.fixed_jacobian)[1]
        attrs.update({k: v for k, v in psf_moments(target.image(config.target.stamp_size), target.scale,
                                                   frame=frame).items() if k != "psf_fwhm"})
    else:
        attrs["psf_seeding"] = (f"parameter p of a population PSF: numpy.random.SeedSequence((seed, galaxy, "
                                f"{PSF_STREAM}, p)), p = index in (fwhm, g1, g2, beta)")
    if not conditions.levels:
        attrs["measurement_sky_variance"] = conditions.noise.pixel_variance
    else:
        attrs["noise_level_seeding"] = (f"per-galaxy noise level p: numpy.random.SeedSequence((seed, galaxy, "
                                        f"{NOISE_LEVEL_STREAM}, p)), p = index in (variance, sky)")
    return attrs


def _with_stored_batch_size(path, config: RunConfig) -> RunConfig:
    """A resumed run without a batch size of its own takes the store's (``--batch-size 8``, then
    ``--resume`` without it): the batch size fixes the chunks, so it must be the store's anyway."""
    from .store import store_attrs

    if config.batch_size is not None:
        return config
    try:
        stored = json.loads(store_attrs(path)["config"]).get("batch_size")
    except (KeyError, ValueError, SheraError):
        return config  # _check_resume explains
    return config.replace(batch_size=stored) if stored is not None else config


def _check_resume(path, config: RunConfig, layout=None) -> None:
    from .store import batch_variables, store_attrs

    attrs = store_attrs(path)
    try:
        stored = RunConfig.from_dict(json.loads(attrs["config"]), check=False).science_dict()
    except (KeyError, ValueError, SheraError):
        raise ConfigError(f"cannot resume {str(path)!r}: its configuration record is unreadable") from None
    current = config.science_dict()
    differ = sorted(k for k in set(stored) | set(current) if stored.get(k) != current.get(k))
    if differ:
        detail = "; ".join(f"{k}: store {stored.get(k)!r}, now {current.get(k)!r}" for k in differ[:3])
        raise ConfigError(f"cannot resume {str(path)!r} with a different configuration ({detail})")
    if layout is not None:  # a store of another shera-dask version may lack arrays this one writes
        missing = sorted(n for n in batch_variables(layout) if not (Path(path) / n / "zarr.json").is_file())
        if missing:
            raise ConfigError(f"cannot resume {str(path)!r}: it was written by another shera-dask version "
                              f"(no {', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''} arrays); "
                              "rerun it with --overwrite")


def _check_results_revision(path) -> None:
    """Refuse to add galaxies to a store whose finished ones another code revision computed."""
    from .store import store_attrs

    revision = store_attrs(path).get("results_revision", 1)  # stores written before the attribute: 1
    if revision != RESULTS_REVISION:
        changed = "; ".join(RESULTS_REVISION_CHANGES[r] for r in range(int(revision) + 1, RESULTS_REVISION + 1)
                            if r in RESULTS_REVISION_CHANGES)
        raise ConfigError(f"cannot resume {str(path)!r}: it was written by another shera-dask version (results "
                          f"revision {revision}, this one writes {RESULTS_REVISION}"
                          + (f": {changed}" if changed else "") + "), whose finished galaxies "
                          "would not match the ones computed now; rerun it with --overwrite")


def refuse_metadata_only(catalog: str) -> None:
    from .catalog import _ALIASES, BUNDLED_SAMPLES, METADATA_ONLY_SAMPLES

    if _ALIASES.get(catalog, catalog) in METADATA_ONLY_SAMPLES:
        runnable = ", ".join(s for s in BUNDLED_SAMPLES if s not in METADATA_ONLY_SAMPLES)
        raise ConfigError(f"{catalog!r} is metadata only (its galaxy images are not bundled, so nothing can "
                          f"be simulated); use one of {runnable} or a catalogue FITS path", key="catalog")


def _stage(progress: bool, message: str) -> None:
    """One line on stderr saying what the run is doing (a long phase is never silent)."""
    if progress:
        print(f"shera-dask: {message}", file=sys.stderr, flush=True)


def _cluster_stage(cluster) -> str:
    if cluster.is_address:
        return f"connecting to the scheduler at {cluster.kind}"
    if cluster.is_local:
        return f"starting a local cluster of {cluster.workers} worker(s)"
    return f"submitting the {cluster.kind} job(s) and waiting for the first worker"


def _all_completed(store_path: str) -> bool:
    """Whether a store to resume is already complete (then no cluster is started); False if unreadable."""
    from .store import completed_mask

    try:
        return bool(completed_mask(store_path).all())
    except Exception:  # noqa: BLE001 - the planning reports what is wrong with the store
        return False


def _open_client(config: RunConfig, quiet: bool):
    from .cluster import open_client

    return open_client(config.cluster_config(), quiet=quiet)


def run(config: RunConfig | Mapping | str | os.PathLike, *, resume: bool = False, overwrite: bool = False,
        progress: bool = True, client=None) -> RunSummary:
    """Run (or complete) a simulation and write its Zarr store ``config.out``: what ``shera-dask run`` does.

    Parameters
    ----------
    config : RunConfig or Mapping or str or os.PathLike
        The run: a configuration, or what :func:`shera_dask.config.load_config` reads one
        from (a mapping of its keys, a YAML or JSON file).
    resume : bool
        Complete an existing store of the same configuration, skipping its
        finished batches and recomputing its damaged ones (:mod:`shera_dask.integrity`).
    overwrite : bool
        Replace an existing shera-dask store at ``config.out``: the new store is built
        beside it and swapped in once complete (:mod:`shera_dask.replacement`); the old
        one stays untouched until then.  With ``resume``: complete such a replacement.
    progress : bool
        Print the dashboard address and a progress bar to the terminal.
    client : distributed.Client, optional
        Use this client (its workers are not warmed up); by default a cluster is
        started from ``config.cluster`` (:func:`shera_dask.cluster.open_client`), in a
        thread while the run is planned, its workers are warmed up (:func:`warm_up`),
        and it is closed at the end.

    Returns
    -------
    RunSummary
        What the run did; ``str(summary)`` is what ``shera-dask run`` prints, ``summary.store``
        the store's path, ``summary.calibration`` the noiseless fit of the default cuts.

    Raises
    ------
    ConfigError
        Bad configuration, an existing output without ``resume``/``overwrite``,
        a resume with a different configuration or changed input files, an
        unreachable scheduler.
    StoreLocked
        Another shera-dask process writes the store (:mod:`shera_dask.lock`).

    An exception leaving a replacement unfinished carries its
    :class:`~shera_dask.replacement.OutputPlan` as ``exc.output_plan`` (the command
    line says where each store is and how to finish or discard the replacement).
    """
    from .interrupts import DeferredInterrupts
    from .lock import store_lock
    from .replacement import failure_note, plan_output

    t0 = time.perf_counter()
    if not isinstance(config, RunConfig):
        config = load_config(config)
    config.validate()
    _warn_uncalibrated(config)
    store_path = Path(config.out).expanduser().resolve()
    plan = None
    try:
        # Ctrl-C is taken at checkpoints and in the waits only (never inside an import, for one)
        with DeferredInterrupts() as interrupts:
            # the lock comes first: nothing is created or deleted without it, and it is held through the swap
            with store_lock(store_path, "run", shown=config.out):
                plan = plan_output(store_path, resume=resume, overwrite=overwrite, shown=config.out)
                summary = _run_planned(config, plan, progress, client, t0, interrupts)
            interrupts.check()
            return summary
    except BaseException as exc:
        if plan is not None:
            exc.output_plan = plan
            note = failure_note(plan, ["shera-dask", "run", "--out", config.out])
            if note and not isinstance(exc, KeyboardInterrupt):
                exc.add_note(note)
        raise


def _warn_uncalibrated(config: RunConfig) -> None:
    """One warning when the run's rotations leave it without a shear calibration (images only)."""
    from .calibration import rotation_pair_problem

    problem = rotation_pair_problem(config.rotations)
    if problem is not None:
        import warnings

        warnings.warn(f"this run makes and measures the images but computes no shear calibration: {problem}",
                      UserWarning, stacklevel=3)


def _run_planned(config: RunConfig, plan, progress: bool, client, t0: float, interrupts) -> RunSummary:
    from .catalog import open_catalog
    from .inputs import check_unchanged, input_digests
    from .replacement import discard_replacement, dropped_groups, swap_in
    from .store import clear_calibration, create_store, finalize, measurement_group, store_attrs

    build = str(plan.build)
    # every input is checked before anything is written: a failure up to the cluster start
    # leaves the output path as it was (no skeleton store, an overwritten store intact)
    if plan.resumes:
        config = _with_stored_batch_size(build, config)
    refuse_metadata_only(config.catalog)
    config_json = config.to_json()
    report = None
    if plan.resumes and _all_completed(build):
        report = _verified(build, plan, config)  # nothing to do unless damaged: then no cluster is started
    background = None

    def start_cluster():
        """Start the run's own cluster: after every cheap check, so that a bad input never waits for it."""
        nonlocal background
        if client is None and background is None and not (report is not None and not report.damage):
            # the cluster starts (and its workers warm up) in a thread while this one plans the run
            _stage(progress, _cluster_stage(config.cluster_config()))
            background = _ClusterInBackground(config, not progress, config_json)

    try:
        interrupts.check()
        _stage(progress, f"opening the catalogue {config.catalog!r}")
        catalog = open_catalog(config.catalog)
        conditions = conditions_from_config(config)
        groups = run_groups(config)
        interrupts.check()
        layout = _layout(config, catalog, conditions.noise, groups)
        if layout.n_galaxies == 0:
            raise ConfigError(f"{config.catalog!r} holds no galaxies", key="catalog")
        conditions.check(catalog, layout.catalog_index)
        batches = layout.batches()
        if plan.resumes:
            _check_resume(build, config, layout)
            _check_writable(build, plan.shown_build)
        start_cluster()
        dropped = dropped_groups(plan, [est.name for est, _ in groups])
        if dropped:
            import warnings

            warnings.warn(f"the replacement of {plan.shown} will not have the old store's {', '.join(dropped)} "
                          "(the old store stays untouched until the new one is complete)", UserWarning, stacklevel=3)

        def announce(n_files, n_bytes):
            if n_bytes > HASH_STAGE_BYTES:  # a long phase is never silent
                _stage(progress, f"hashing {n_files} input files ({n_bytes / 1e9:.1f} GB)")

        damaged, unfinished, creation = set(), [], []
        if plan.resumes:
            if report is None:
                report = _verified(build, plan, config)
            done = _completed_batches(build, batches)
            unfinished = [k for k, b in enumerate(batches) if not done[k]]
            run_groups_ = {""} | {measurement_group(est.name) for est, _ in groups}
            damaged = report.damaged_batches(run_groups_)
            todo = [b for k, b in enumerate(batches) if k in damaged or k in unfinished]
            creation = [d for d in report.damage if d.batch is None and d.group in run_groups_]
            if todo or creation:
                _check_results_revision(build)
                _check_layout_version(build)
                check_unchanged(plan.shown_build, store_attrs(build),
                                input_digests(config, catalog, layout.catalog_index, announce=announce))
        else:
            todo = list(batches)
        interrupts.check()
        _stage(progress, f"{layout.n_galaxies} galaxies in {len(batches)} batch(es) of {layout.batch_size}"
               + (f", {len(todo)} to compute" if plan.resumes else "")
               + (f" ({len(damaged)} damaged, recomputed)" if damaged else ""))
        attrs = None
        if not plan.resumes:
            attrs = {**_root_attrs(config, conditions, groups), "input_digests": json.dumps(
                input_digests(config, catalog, layout.catalog_index, announce=announce))}

        def start_store():
            """Create / clean the store: only once the run is about to compute."""
            if plan.resumes:
                if damaged or creation:
                    _prepare_repair(build, layout, groups, batches, damaged, creation)
                cleared = clear_calibration(build) if unfinished else []
                if cleared:
                    _stage(progress, f"removed the stale fit(s) {', '.join(cleared)} (the run changes the measurements)")
                return
            if discard_replacement(plan):
                import warnings

                warnings.warn(f"discarded the unfinished replacement {plan.shown_build} of an earlier --overwrite",
                              UserWarning, stacklevel=2)
            create_store(build, layout, attrs)

        interrupts.check()
        t_plan = time.perf_counter()
        tables: list = []
        dashboard = None
        if not todo:
            start_store()
            t_ready = time.perf_counter()
        elif background is not None:
            with interrupts.waiting():
                own = background.client()
            dashboard = _dashboard(own)
            interrupts.check()
            start_store()
            t_ready = time.perf_counter()
            with interrupts.waiting():
                tables = compute_batches(own, process_batch, todo, config_json, build, progress=progress)
        else:
            dashboard = _dashboard(client)
            if progress:
                print(f"shera-dask: dashboard {dashboard or 'off'}", file=sys.stderr)
            start_store()
            t_ready = time.perf_counter()
            with interrupts.waiting():
                tables = compute_batches(client, process_batch, todo, config_json, build, progress=progress)
    finally:
        if background is not None:
            background.close()
    t_compute = time.perf_counter()
    interrupts.check()
    finalize(build)
    swap_in(plan)
    t_finalize = time.perf_counter()

    # the summary reads the store here, not through the workers (their memory stays that of one batch)
    import dask

    with dask.config.set(scheduler="threads"):
        return _summarise(config, str(plan.target), layout, batches, todo, tables, dashboard,
                          t0, t_plan, t_ready, t_compute, t_finalize)


def _check_writable(build: str, shown: str) -> None:
    """Refuse a store to resume whose folders this process cannot write (a read-only store or mount),
    before the cluster starts: the store itself, its arrays and their chunk folders."""
    root = Path(build)
    folders = [root] + [d for d in root.iterdir() if d.is_dir()]
    folders += [c for d in folders[1:] for c in d.iterdir() if c.is_dir()]
    for folder in folders:
        if not os.access(folder, os.W_OK | os.X_OK):
            raise ConfigError(f"cannot resume {shown!r}: {str(folder)!r} is not writable (a read-only store?)")


#: input files larger than this in all get a stage line while they are hashed
HASH_STAGE_BYTES = 200e6


def _verified(build: str, plan, config: RunConfig):
    """The integrity report of a store to resume: every chunk of the root and of the run's own groups."""
    from .integrity import verify_store
    from .store import measurement_group

    own = {measurement_group(est.name) for est in config.estimators()}
    others = {g for g in _group_dirs(build) if g not in own or _measured_elsewhere(build, g)}
    return verify_store(build, deep=lambda group, array: not group.startswith("calibration"),
                        shown=plan.shown_build, skip_groups=others)


def _measured_elsewhere(store_path, group: str) -> bool:
    """Whether a run estimator's group was written again by ``shera-dask measure`` (then a resumed run
    leaves it to that command)."""
    try:
        meta = json.loads((Path(store_path) / group / "zarr.json").read_text())
    except (OSError, ValueError):
        return False
    return meta.get("attributes", {}).get("source") == "shera-dask measure"


def _group_dirs(build: str) -> list[str]:
    from .store import measurement_group, measurement_groups

    return [measurement_group(n) for n in measurement_groups(build)]


def _completed_batches(build: str, batches) -> list[bool]:
    """Per batch: all its galaxies completed (a damaged ``completed`` chunk counts as not completed)."""
    from .integrity import completed_batches

    done = set(completed_batches(build))
    return [k in done for k in range(len(batches))]


def _check_layout_version(path) -> None:
    """Refuse to add batches to a store of another layout (written before checksums and chunk records)."""
    from .store import LAYOUT_VERSION, STORE_MARKER, store_attrs

    version = int(store_attrs(path).get(STORE_MARKER, 1))
    if version != LAYOUT_VERSION:
        raise ConfigError(f"cannot resume {str(path)!r}: it was written by another shera-dask version (store "
                          f"layout {version}, this one writes {LAYOUT_VERSION}: checksummed chunks and chunk "
                          "records); rerun it with --overwrite")


def _prepare_repair(build: str, layout, groups, batches, damaged, creation) -> None:
    """Before damaged batches are recomputed: clear their completion flags (an interrupted repair is then
    simply unfinished), and write the damaged arrays of the store's creation again."""
    from .store import measurement_group, rewrite_creation_arrays, write_region

    for k in sorted(damaged):
        start, stop = batches[k]
        flags = {f"{measurement_group(est.name)}/completed": np.zeros(stop - start, bool) for est, _ in groups
                 if (Path(build) / measurement_group(est.name) / "completed").is_dir()
                 and not _measured_elsewhere(build, measurement_group(est.name))}
        flags["completed"] = np.zeros(stop - start, bool)
        write_region(build, start, flags)
    by_group: dict = {}
    for d in creation:
        by_group.setdefault(d.group, set()).add(d.array)
    for group, names in by_group.items():
        rewrite_creation_arrays(build, layout, group, sorted(names))


def _summarise(config, store_path, layout, batches, todo, tables, dashboard, t0, t_plan, t_ready, t_compute,
               t_finalize):
    from .store import open_results

    ds = open_results(store_path)
    flags = np.asarray(ds["galaxy_flag"].values)
    nr = layout.realizations
    summary = RunSummary(
        store=store_path,
        n_galaxies=layout.n_galaxies,
        n_batches=len(batches),
        n_computed=len(todo),
        n_skipped=len(batches) - len(todo),
        n_flagged=int(np.count_nonzero(flags)),
        flag_counts={name: int(np.count_nonzero(flags & bit)) for name, bit in GALAXY_FLAGS.items()},
        n_images=len(config.shears) * len(config.rotations) * (1 + nr),
        seconds=0.0,
        dashboard=dashboard,
        errors=[e for t in tables for e in t["errors"]],
        estimator_notes=list(dict.fromkeys(p for t in tables for p in t.get("problems", ()))),
        failed_estimators=_failed_estimators(store_path, config),
    )
    summary.calibration, summary.calibration_error = _calibrate(ds, config)
    if nr and summary.calibration is not None:
        summary.calibration_noisy, summary.calibration_noisy_error = _calibrate(ds, config, noisy=True)
    summary.calibration_metacal, summary.calibration_metacal_error = _calibrate_metacal(ds, config)
    if summary.calibration is not None or summary.calibration_error:
        summary.cut_counts = _cut_counts(ds)
    summary.seconds = time.perf_counter() - t0
    summary.store_bytes = _disk_usage(store_path)
    summary.timings = {"plan": t_plan - t0, "start": t_ready - t_plan, "compute": t_compute - t_ready,
                       "finalize": t_finalize - t_compute,
                       "calibration": t0 + summary.seconds - t_finalize}
    return summary


def _failed_estimators(store_path, config: RunConfig) -> list:
    """The run's estimators that failed on every image (:func:`shera_dask.remeasure.failed_everywhere`)."""
    from .remeasure import failed_everywhere
    from .store import measurement_group

    return [est.name for est in config.estimators()
            if (Path(store_path) / measurement_group(est.name) / "flag").is_dir()
            and failed_everywhere(store_path, est.name)]


def _disk_usage(path) -> int:
    """Bytes of the files under ``path``."""
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, files in os.walk(path) for f in files)


def _dashboard(client):
    try:
        from .cluster import dashboard_link

        return dashboard_link(client)
    except Exception:  # noqa: BLE001 - the dashboard is a convenience
        return None


def _cut_counts(ds, kind: str = "distortion"):
    """Galaxies left after each default cut (:func:`shera_dask.calibration.cut_counts`), or None."""
    from .calibration import cut_counts

    try:
        return cut_counts(ds, kind=kind)
    except SheraError:
        return None


def _calibrate(ds, config: RunConfig, noisy: bool = False, estimator=None):
    """m/c fit of the noiseless (or noisy) measurements of the run's first estimator (or ``estimator``),
    default cuts; a metacal estimator's from its store group, which holds its response."""
    from . import calibration

    problem = calibration.rotation_pair_problem(config.rotations)
    if problem is not None:
        return None, problem
    try:
        est = estimator if estimator is not None else config.estimators()[0]
        kind = est.kind
    except SheraError:
        kind = "distortion"
    try:
        if kind == "metacal":
            from .results import estimator_view

            ds = estimator_view(ds, Path(config.out).expanduser().resolve(), est.name)
        return calibration.fit_shear_bias(ds, noisy=noisy, kind=kind), None
    except SheraError as exc:
        return None, str(exc)


def _calibrate_metacal(ds, config: RunConfig):
    """The noiseless fit of the run's first metacal estimator when it is not the run's first (else none)."""
    try:
        others = [e for e in config.estimators()[1:] if e.kind == "metacal"]
    except SheraError:
        return None, None
    return _calibrate(ds, config, estimator=others[0]) if others else (None, None)
