"""Planning a run on the client: which galaxies, the store's layout and attributes, resume checks.

Also the results revision (:data:`RESULTS_REVISION`): a store is resumed only by code of its own revision.
"""

from __future__ import annotations

import json
import math
import os
import platform
from importlib import metadata
from pathlib import Path

import numpy as np

from .. import __version__
from ..catalog import BUNDLED_SAMPLES, METADATA_ONLY_SAMPLES, SAMPLE_ALIASES
from ..config import RunConfig
from ..errors import (
    ConfigError,
    SheraError,
)
from ..integrity import completed_batches, verify_store
from ..measurement.results import group_keys
from ..store import (
    CATALOG_COLUMNS,
    LAYOUT_VERSION,
    OPTIONAL_CATALOG_COLUMNS,
    STORE_MARKER,
    StoreLayout,
    batch_variables,
    completed_mask,
    measurement_group,
    measurement_groups,
    rewrite_creation_arrays,
    store_attrs,
)
from ..store_chunks import write_region
from ..streams import (
    NOISE_LEVEL_STREAM,
    POSITION_STREAM,
    PSF_STREAM,
    WCS_STREAM,
)
from ..survey import MODEL_KINDS
from ..wcs import pixel_frame
from .batch import (
    GALAXY_FLAGS,
    NOT_SIMULATED,
    group_attrs,
    measured_elsewhere,
    psf_moments,
    run_rows,
)

# ------------------------------------------------------------------ worker side


def store_layout_for(config: RunConfig, catalog, noise, groups=()):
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


def root_attrs(config: RunConfig, conditions, groups=()) -> dict:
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


def with_stored_batch_size(path, config: RunConfig) -> RunConfig:
    """A resumed run without a batch size of its own takes the store's (``--batch-size 8``, then
    ``--resume`` without it): the batch size fixes the chunks, so it must be the store's anyway."""
    if config.batch_size is not None:
        return config
    try:
        stored = json.loads(store_attrs(path)["config"]).get("batch_size")
    except (KeyError, ValueError, SheraError):
        return config  # check_resume explains
    return config.replace(batch_size=stored) if stored is not None else config


def check_resume(path, config: RunConfig, layout=None) -> None:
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


def check_results_revision(path) -> None:
    """Refuse to add galaxies to a store whose finished ones another code revision computed."""
    revision = store_attrs(path).get("results_revision", 1)  # stores written before the attribute: 1
    if revision != RESULTS_REVISION:
        changed = "; ".join(RESULTS_REVISION_CHANGES[r] for r in range(int(revision) + 1, RESULTS_REVISION + 1)
                            if r in RESULTS_REVISION_CHANGES)
        raise ConfigError(f"cannot resume {str(path)!r}: it was written by another shera-dask version (results "
                          f"revision {revision}, this one writes {RESULTS_REVISION}"
                          + (f": {changed}" if changed else "") + "), whose finished galaxies "
                          "would not match the ones computed now; rerun it with --overwrite")


def refuse_metadata_only(catalog: str) -> None:
    if SAMPLE_ALIASES.get(catalog, catalog) in METADATA_ONLY_SAMPLES:
        runnable = ", ".join(s for s in BUNDLED_SAMPLES if s not in METADATA_ONLY_SAMPLES)
        raise ConfigError(f"{catalog!r} is metadata only (its galaxy images are not bundled, so nothing can "
                          f"be simulated); use one of {runnable} or a catalogue FITS path", key="catalog")


def all_completed(store_path: str) -> bool:
    """Whether a store to resume is already complete (then no cluster is started); False if unreadable."""
    try:
        return bool(completed_mask(store_path).all())
    except Exception:  # noqa: BLE001 - the planning reports what is wrong with the store
        return False


def check_writable(build: str, shown: str) -> None:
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


def verified_inputs(build: str, plan, config: RunConfig):
    """The integrity report of a store to resume: every chunk of the root and of the run's own groups."""
    own = {measurement_group(est.name) for est in config.estimators()}
    others = {g for g in _group_dirs(build) if g not in own or measured_elsewhere(build, g)}
    return verify_store(build, deep=lambda group, array: not group.startswith("calibration"),
                        shown=plan.shown_build, skip_groups=others)




def _group_dirs(build: str) -> list[str]:
    return [measurement_group(n) for n in measurement_groups(build)]


def batches_completed(build: str, batches) -> list[bool]:
    """Per batch: all its galaxies completed (a damaged ``completed`` chunk counts as not completed)."""
    done = set(completed_batches(build))
    return [k in done for k in range(len(batches))]


def check_layout_version(path) -> None:
    """Refuse to add batches to a store of another layout (written before checksums and chunk records)."""
    version = int(store_attrs(path).get(STORE_MARKER, 1))
    if version != LAYOUT_VERSION:
        raise ConfigError(f"cannot resume {str(path)!r}: it was written by another shera-dask version (store "
                          f"layout {version}, this one writes {LAYOUT_VERSION}: checksummed chunks and chunk "
                          "records); rerun it with --overwrite")


def prepare_repair(build: str, layout, groups, batches, damaged, creation) -> None:
    """Before damaged batches are recomputed: clear their completion flags (an interrupted repair is then
    simply unfinished), and write the damaged arrays of the store's creation again."""
    for k in sorted(damaged):
        start, stop = batches[k]
        flags = {f"{measurement_group(est.name)}/completed": np.zeros(stop - start, bool) for est, _ in groups
                 if (Path(build) / measurement_group(est.name) / "completed").is_dir()
                 and not measured_elsewhere(build, measurement_group(est.name))}
        flags["completed"] = np.zeros(stop - start, bool)
        write_region(build, start, flags)
    by_group: dict = {}
    for d in creation:
        by_group.setdefault(d.group, set()).add(d.array)
    for group, names in by_group.items():
        rewrite_creation_arrays(build, layout, group, sorted(names))


def package_versions() -> dict:
    """Versions of Python and the packages that determine the numbers."""

    versions = {"shera_dask": __version__, "python": platform.python_version()}
    for name in ("numpy", "scipy", "astropy", "finufft", "dask", "distributed", "zarr", "xarray", "galsim"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return versions
