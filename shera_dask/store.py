"""The run's Zarr store: layout, creation, estimator groups, completion, opening as xarray.

One Zarr v3 store per run (docs/interfaces.md).  The whole layout is created
up front by :func:`create_store` (metadata, coordinates and the per-galaxy
catalogue columns), with every array chunked one galaxy batch long along
``galaxy`` and whole along the other axes.  Each batch task then writes exactly
its own chunks with :func:`shera_dask.store_chunks.write_region`, so no two tasks ever touch the same
chunk (one *process* writes a store at a time: :mod:`shera_dask.lock`).  Every
chunk ends in its CRC-32C checksum, and after its chunks a batch writes its row
of the group's ``chunk_records`` (:func:`shera_dask.store_chunks.create_chunk_records`), so that a
missing or damaged chunk is found (:mod:`shera_dask.integrity`).  The last thing
a batch writes is its ``completed`` flags: a rerun (``resume``) skips batches
whose galaxies are all completed (:func:`completed_mask`).  Metadata are
consolidated when the store is created (batch writes never change them) and
again by :func:`finalize`, so the store opens quietly at every stage.

``xarray.open_zarr(STORE)`` (or :func:`open_results`) then gives one Dataset:

===============================  ==========================================  =========
variable                         dims                                        dtype
===============================  ==========================================  =========
``noiseless``                    galaxy, shear, rotation, y, x               float32
``noisy``                        galaxy, shear, rotation, realization, y, x  float32
measurements (``e1``, ``R2``...) galaxy, shear, rotation                     float64
``<name>_noisy``                 galaxy, shear, rotation, realization        float64
``band_limit_excess``,           galaxy, shear, rotation                     float64
``noise_gain``, ``edge_ratio``
``target_psf``                   galaxy, psf_y, psf_x                        float64
``psf_fwhm, psf_e1, psf_e2``,    galaxy                                      float64
``psf_sigma, sky_variance``
``wcs_jacobian``                 galaxy, wcs_i, wcs_j                        float64
``position_x, position_y``       galaxy (PSF models with positions only)     float64
``mag, weight, noise_variance``  galaxy (catalogue columns)                  float64
``sersic_n`` (optional)          galaxy (catalogue column, see below)        float64
``r_half, counts, ideal_size``,  galaxy (written by the batch)
``galaxy_flag``, ``completed``
===============================  ==========================================  =========

(``noisy`` only with the run's ``store: {images: all}``, the default; ``noiseless`` also
with ``images: noiseless``; with ``images: none`` neither: measurements only), with
coordinates ``galaxy`` (catalogue IDENT), ``catalog_index(galaxy)``,
``shear`` with ``g1(shear)``, ``g2(shear)``, ``rotation`` (degrees),
``realization``, ``y``, ``x``, ``psf_y``, ``psf_x``.  ``target_psf`` is the image of each
galaxy's target PSF on the output grid (pixel included, sum 1), as used for the
reconvolution and the measurement; ``psf_*`` are its adaptive moments (``psf_sigma``
in pixels, ``psf_e1, psf_e2`` the distortion, ``psf_fwhm`` = 2.3548 psf_sigma x pixel
scale in arcsec); ``sky_variance`` is the background variance per pixel the galaxy's
noise had and its measurement assumed (0 without noise).  ``wcs_jacobian`` is each galaxy's
local WCS ``[[dudx, dudy], [dvdx, dvdy]]`` (arcsec per pixel; ``s I`` for square pixels of
``s``) and ``position_x, position_y`` its position on a PSF model's chip (PSFEx, Piff).  The measurement flag is uint32
(:data:`shera_dask.measurement.FLAGS`); ``galaxy_flag`` bits are listed in the
root attribute ``galaxy_flag_bits``.  ``sersic_n`` is stored when the catalogue has
parametric Sérsic fits (``Catalog.table["sersic_n"]``: its ``*_fits.fits`` companion's
``sersicfit[:, 2]`` where ``viable_sersic``, matched by IDENT; NaN for the other galaxies).

xarray (with pandas, ~40 MB of every process that imports it) is imported inside the functions
that build or open a Dataset, which run on the client: a worker, which imports this module for
the layout's names and writes raw chunks, does not carry it.
"""

from __future__ import annotations

import json
import shutil
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import dask.array as da
import numpy as np
import zarr
from zarr.codecs import BloscCodec, Crc32cCodec, ZstdCodec

from . import store_chunks
from .errors import DataError
from .variables import attributes, current_group_names

#: per-image measurement names (docs/interfaces.md, shera_dask.measurement.measure_arrays)
MEASUREMENT_KEYS = ("flux", "x0", "y0", "Mxx", "Myy", "Mxy", "sigma", "e1", "e2", "e1_corr", "e2_corr",
                    "R2", "sigma_e", "snr", "flag")
#: per-galaxy columns copied from the catalogue when the store is created
CATALOG_COLUMNS = ("mag", "weight", "noise_variance")
#: ... and those copied only when the catalogue has them (``sersic_n``: parametric Sérsic fits)
OPTIONAL_CATALOG_COLUMNS = ("sersic_n",)
#: per-galaxy variables of the target PSF (its adaptive moments) and of the noise each galaxy was given
PSF_VARIABLES = ("psf_fwhm", "psf_e1", "psf_e2", "psf_sigma", "sky_variance")
#: per-galaxy position on a PSF model's chip (pixels), stored where the PSF source uses positions
POSITION_VARIABLES = ("position_x", "position_y")
#: root attribute marking a shera-dask store (and its layout version)
STORE_MARKER = "shera_dask_store"
#: 2: every chunk ends in its CRC-32C (zarr's ``crc32c`` codec), every group with batch arrays has
#: ``chunk_records``, and the root attribute ``input_digests`` records the inputs' content digests.
#: Layout-1 stores stay readable (their codecs are in their metadata) but are verified only as far
#: as their chunks decode, and are not resumed (:mod:`shera_dask.integrity`).
LAYOUT_VERSION = 2


@dataclass(frozen=True)
class StoreLayout:
    """Shapes, chunking and coordinates of a run's store.

    Attributes
    ----------
    ids : ndarray (G,) int64
        Catalogue IDENT of each galaxy, in run order.
    shears : ndarray (S, 2)
        (g1, g2) of each shear index.
    rotations : ndarray (R,)
        Rotation angles, degrees.
    realizations : int
        Noise realisations per image (0: no ``noisy`` arrays).
    stamp_size : int
        Output stamp side, target pixels.
    batch_size : int
        Galaxies per batch = chunk length along ``galaxy``.
    catalog : dict of ndarray (G,)
        Per-galaxy catalogue columns (:data:`CATALOG_COLUMNS`, and those of
        :data:`OPTIONAL_CATALOG_COLUMNS` it has).
    catalog_index : ndarray (G,) int64
        Row of each galaxy in its catalogue.
    groups : tuple of (name, keys, attrs)
        Estimator groups ``measurements/<name>`` created with the store
        (:func:`create_measurement_group`).
    images : {"all", "noiseless", "none"}
        Which image arrays the store has (``store.images`` of the run): ``noiseless`` and
        ``noisy``, only ``noiseless``, or none (measurements and records only).
    positions : bool
        The store records each galaxy's position on a PSF model's chip (:data:`POSITION_VARIABLES`).
    """

    ids: np.ndarray
    shears: np.ndarray
    rotations: np.ndarray
    realizations: int
    stamp_size: int
    batch_size: int
    catalog: Mapping[str, np.ndarray] = field(default_factory=dict)
    catalog_index: np.ndarray | None = None
    groups: tuple = ()
    images: str = "all"
    positions: bool = False

    @property
    def n_galaxies(self) -> int:
        return int(len(self.ids))

    def batches(self) -> list[tuple[int, int]]:
        """(start, stop) galaxy ranges of the batches, i.e. of the chunks along ``galaxy``."""
        n, b = self.n_galaxies, self.batch_size
        return [(start, min(start + b, n)) for start in range(0, n, b)]


def _variables(layout: StoreLayout) -> dict[str, tuple[tuple[str, ...], np.dtype]]:
    """name -> (dims, dtype) of every array a batch writes."""
    img = ("galaxy", "shear", "rotation")
    out: dict[str, tuple[tuple[str, ...], np.dtype]] = {}
    if layout.images in ("all", "noiseless"):
        out["noiseless"] = (img + ("y", "x"), np.dtype("float32"))
    for key in MEASUREMENT_KEYS:
        out[key] = (img, np.dtype("uint32") if key == "flag" else np.dtype("float64"))
    if layout.realizations > 0:
        if layout.images == "all":
            out["noisy"] = (img + ("realization", "y", "x"), np.dtype("float32"))
        for key in MEASUREMENT_KEYS:
            out[f"{key}_noisy"] = (img + ("realization",),
                                   np.dtype("uint32") if key == "flag" else np.dtype("float64"))
    out["band_limit_excess"] = (img, np.dtype("float64"))
    out["noise_gain"] = (img, np.dtype("float64"))
    out["edge_ratio"] = (img, np.dtype("float64"))
    out["propagated_noise_variance"] = (img, np.dtype("float64"))
    out["propagated_noise_power_max"] = (img, np.dtype("float64"))
    out["symmetrized_noise_variance"] = (img, np.dtype("float64"))
    out["target_psf"] = (("galaxy", "psf_y", "psf_x"), np.dtype("float64"))
    for name in PSF_VARIABLES:
        out[name] = (("galaxy",), np.dtype("float64"))
    out["wcs_jacobian"] = (("galaxy", "wcs_i", "wcs_j"), np.dtype("float64"))
    if layout.positions:
        for name in POSITION_VARIABLES:
            out[name] = (("galaxy",), np.dtype("float64"))
    out["r_half"] = (("galaxy",), np.dtype("float64"))
    out["counts"] = (("galaxy",), np.dtype("float64"))
    out["ideal_size"] = (("galaxy",), np.dtype("int32"))
    out["galaxy_flag"] = (("galaxy",), np.dtype("uint32"))
    out["completed"] = (("galaxy",), np.dtype("bool"))
    return out


def batch_variables(layout: StoreLayout) -> dict[str, tuple[tuple[str, ...], np.dtype]]:
    """The arrays a batch task must write: name -> (dims, dtype)."""
    return _variables(layout)


def layout_dataset(layout: StoreLayout, attrs: Mapping | None = None):
    """The store's contents as a lazy :class:`xarray.Dataset` (batch arrays are dask zeros, one chunk each).

    Writing it with ``to_zarr(compute=False)`` creates every array's metadata
    and writes only the coordinates and catalogue columns.
    """
    import xarray as xr  # on the client only (see the module docstring)

    g, s, r = layout.n_galaxies, len(layout.shears), len(layout.rotations)
    n, nr = layout.stamp_size, layout.realizations
    sizes = {"galaxy": g, "shear": s, "rotation": r, "realization": nr, "y": n, "x": n, "psf_y": n, "psf_x": n,
             "wcs_i": 2, "wcs_j": 2}
    coords = {
        "galaxy": ("galaxy", np.asarray(layout.ids, np.int64)),
        "catalog_index": ("galaxy", np.asarray(
            layout.catalog_index if layout.catalog_index is not None else np.arange(g), np.int64)),
        "shear": ("shear", np.arange(s, dtype=np.int64)),
        "g1": ("shear", np.asarray(layout.shears, float)[:, 0]),
        "g2": ("shear", np.asarray(layout.shears, float)[:, 1]),
        "rotation": ("rotation", np.asarray(layout.rotations, float)),
        "y": ("y", np.arange(n, dtype=np.int64)),
        "x": ("x", np.arange(n, dtype=np.int64)),
        "psf_y": ("psf_y", np.arange(n, dtype=np.int64)),
        "psf_x": ("psf_x", np.arange(n, dtype=np.int64)),
    }
    if nr > 0:
        coords["realization"] = ("realization", np.arange(nr, dtype=np.int64))
    data_vars = {}
    for name, (dims, dtype) in _variables(layout).items():
        shape = tuple(sizes[d] for d in dims)
        # one dask chunk per array: the store's chunks come from the encoding (one batch long),
        # and a graph of one task per array, not per batch, keeps planning ~O(1) in the run size
        data_vars[name] = (dims, da.zeros(shape, dtype=dtype, chunks=shape), attributes(name))
    for name in CATALOG_COLUMNS + tuple(n for n in OPTIONAL_CATALOG_COLUMNS if n in layout.catalog):
        values = np.asarray(layout.catalog.get(name, np.full(g, np.nan)), float)
        data_vars[name] = ("galaxy", values, attributes(name))
    ds = xr.Dataset(data_vars, coords=coords, attrs=dict(attrs or {}))
    return ds


def _compressors(name: str, batch_names) -> list:
    """Codecs of an array after its ``bytes`` serializer: a compressor (or none), then ``crc32c``.

    Measured on the bundled run: zstd stores noiseless float32 stamps at 91% of
    their size for 4.5 ms/MB; Blosc-LZ4 with byte shuffling at 73% for 2.2 ms/MB.
    Noisy stamps do not compress (93% at best).  The other arrays a batch writes
    are small (a 64-galaxy chunk of a measurement is 14 kB).  Both are stored
    raw, so that :func:`~shera_dask.store_chunks.write_region` can write their chunks directly.  The
    coordinates and catalogue columns get zarr's default, zstd.  Every chunk
    ends in the CRC-32C of its encoded bytes (zarr's ``crc32c`` codec), so a
    damaged chunk is an error on reading, never data (:mod:`shera_dask.integrity`).
    """
    if name in ("noiseless", "target_psf"):  # a shared target PSF repeats in every galaxy: compresses away
        return [BloscCodec(cname="lz4", clevel=5, shuffle="shuffle"), Crc32cCodec()]
    if name in batch_names:
        return [Crc32cCodec()]
    return [ZstdCodec(), Crc32cCodec()]


def _encoding(ds, layout: StoreLayout) -> dict:
    enc = {}
    batch_names = set(_variables(layout))
    for name, var in ds.variables.items():
        chunks = tuple(layout.batch_size if d == "galaxy" else ds.sizes[d] for d in var.dims)
        e: dict = {"chunks": chunks, "compressors": _compressors(name, batch_names)}
        if var.dtype.kind == "f":
            e["_FillValue"] = np.nan
        elif var.dtype.kind in "iub" and name not in ds.coords:
            e["_FillValue"] = None
        enc[name] = e
    return enc


def is_store(path: str | Path) -> bool:
    """Whether ``path`` is a shera-dask Zarr store (root attribute :data:`STORE_MARKER`)."""
    meta = Path(path) / "zarr.json"
    if not meta.is_file():
        return False
    try:
        attrs = json.loads(meta.read_text()).get("attributes", {})
    except (OSError, ValueError):
        return False
    return STORE_MARKER in attrs


def create_store(path: str | Path, layout: StoreLayout, attrs: Mapping | None = None) -> None:
    """Create the store with its full layout (no image data are written), metadata consolidated.

    The batch writes change chunks only, never metadata, so the consolidated
    metadata written here stay true: ``xarray.open_zarr`` opens the store
    quietly at any stage of the run (interrupted, resumed, finished).

    Parameters
    ----------
    path : str or Path
        New store (must not exist, or be an empty folder; see
        :func:`shera_dask.replacement.prepare_output`).  It is built in the hidden
        folder ``.<name>.creating`` beside it and renamed into place, so that an
        interruption never leaves half a layout.
    layout : StoreLayout
    attrs : mapping
        Root attributes (JSON-serialisable); :data:`STORE_MARKER` is added.
    """
    path = Path(path)
    # built in a folder of its own and renamed into place: a store is there whole or not at all
    staging = path.with_name(f".{path.name}.creating")
    if staging.exists():  # left by a process killed while creating
        shutil.rmtree(staging)
    try:
        attrs = {**dict(attrs or {}), STORE_MARKER: LAYOUT_VERSION}
        ds = layout_dataset(layout, attrs)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ds.to_zarr(str(staging), mode="w", compute=False, consolidated=False, zarr_format=3,
                       encoding=_encoding(ds, layout))
        store_chunks.create_chunk_records(staging, "", sorted(_variables(layout)), len(layout.batches()))
        for name, keys, group_attrs in layout.groups:
            create_measurement_group(staging, layout, name, keys, group_attrs, consolidate=False)
        finalize(staging)
        if path.is_dir() and not any(path.iterdir()):
            path.rmdir()
        staging.rename(path)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


#: parent group of the per-estimator results ``measurements/<name>``
MEASUREMENTS_GROUP = "measurements"


def measurement_group(name: str) -> str:
    """Store group of estimator ``name``."""
    return f"{MEASUREMENTS_GROUP}/{name}"


def _group_variables(layout: StoreLayout, keys) -> dict:
    img = ("galaxy", "shear", "rotation")

    def dtype(key):
        return np.dtype("uint32") if key == "flag" else np.dtype("int64") if key == "plugin_flag" \
            else np.dtype("float64")

    out = {key: (img, dtype(key)) for key in keys}
    if layout.realizations > 0:
        out.update({f"{key}_noisy": (img + ("realization",), dtype(key)) for key in keys})
    out["completed"] = (("galaxy",), np.dtype("bool"))
    return out


def create_measurement_group(path: str | Path, layout: StoreLayout, name: str, keys, attrs=None, *,
                             consolidate: bool = True) -> None:
    """Create (empty) the estimator group ``measurements/<name>`` of a store.

    Its per-image variables ``keys`` (and ``<key>_noisy`` with noise) are
    chunked one batch long along ``galaxy`` like the root's, stored raw (with
    their checksum) so that batches write whole chunks directly; ``completed
    (galaxy)`` records which galaxies a batch has measured, and the group's
    ``chunk_records`` what each batch wrote (:func:`~shera_dask.store_chunks.create_chunk_records`).
    Coordinates: ``galaxy``, ``shear`` with ``g1, g2``, ``rotation``,
    ``realization``.  An existing group of that name is replaced.  Metadata
    are reconsolidated unless ``consolidate`` is False.
    """
    import xarray as xr  # on the client only (see the module docstring)

    g, s, r, nr = layout.n_galaxies, len(layout.shears), len(layout.rotations), layout.realizations
    sizes = {"galaxy": g, "shear": s, "rotation": r, "realization": nr}
    coords = _group_coords(layout)
    data_vars, enc = {}, {}
    variables = _group_variables(layout, keys)
    for key, (dims, dtype) in variables.items():
        shape = tuple(sizes[d] for d in dims)
        chunks = tuple(layout.batch_size if d == "galaxy" else sizes[d] for d in dims)
        data_vars[key] = (dims, da.zeros(shape, dtype=dtype, chunks=chunks), attributes(key, in_group=True))
        enc[key] = {"chunks": chunks, "compressors": _compressors(key, variables),
                    "_FillValue": np.nan if dtype.kind == "f" else None}
    for key, (dim, _) in coords.items():
        enc[key] = {"chunks": (layout.batch_size if dim == "galaxy" else sizes[dim],),
                    "compressors": _compressors(key, variables)}
    ds = xr.Dataset(data_vars, coords=coords, attrs=dict(attrs or {}))
    group_path = Path(path) / measurement_group(name)
    if group_path.exists():
        shutil.rmtree(group_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds.to_zarr(str(path), group=measurement_group(name), mode="w", compute=False, consolidated=False,
                   zarr_format=3, encoding=enc)
    store_chunks.create_chunk_records(path, measurement_group(name), sorted(variables), len(layout.batches()))
    if consolidate:
        finalize(path)


def _group_coords(layout: StoreLayout) -> dict:
    """Coordinates of a ``measurements/<name>`` group: name -> (dim, values)."""
    s, nr = len(layout.shears), layout.realizations
    coords = {
        "galaxy": ("galaxy", np.asarray(layout.ids, np.int64)),
        "shear": ("shear", np.arange(s, dtype=np.int64)),
        "g1": ("shear", np.asarray(layout.shears, float)[:, 0]),
        "g2": ("shear", np.asarray(layout.shears, float)[:, 1]),
        "rotation": ("rotation", np.asarray(layout.rotations, float)),
    }
    if nr > 0:
        coords["realization"] = ("realization", np.arange(nr, dtype=np.int64))
    return coords


def creation_values(layout: StoreLayout, group: str = "") -> dict:
    """The arrays of ``group`` (``""``: the root) written when it is created: name -> values."""
    if group:
        return {name: values for name, (_, values) in _group_coords(layout).items()}
    ds = layout_dataset(layout)
    batch = _variables(layout)
    return {name: np.asarray(ds[name].values) for name in ds.variables if name not in batch}


def rewrite_creation_arrays(path: str | Path, layout: StoreLayout, group: str, names) -> None:
    """Write arrays of ``group`` that its creation wrote (coordinates, catalogue columns) again, as then
    (the repair of a damaged one: the same values through the same codecs give the same chunks)."""
    values = creation_values(layout, group)
    for name in names:
        if name not in values:
            raise DataError(f"store {str(path)!r}: {name!r} of group {group or '/'!r} is not written at creation")
        arr = zarr.open_array(str(Path(path) / group / name), mode="r+")
        arr[...] = values[name]


def measurement_groups(path: str | Path) -> list[str]:
    """Names of the estimator groups of a store, in creation order when recorded (root attribute
    ``estimators``), else alphabetical."""
    root = Path(path) / MEASUREMENTS_GROUP
    found = sorted(p.name for p in root.iterdir() if (p / "zarr.json").is_file()) if root.is_dir() else []
    try:
        recorded = [e["name"] for e in json.loads(store_attrs(path).get("estimators", "[]"))]
    except (ValueError, TypeError, KeyError, DataError):
        recorded = []
    return [n for n in recorded if n in found] + [n for n in found if n not in recorded]


def open_measurement_group(path: str | Path, name: str):
    """The group ``measurements/<name>`` as an :class:`xarray.Dataset` (lazy), in the current names.

    A group written before results revision 5 (estimate ``e1, e2``, observed ``e1_observed,
    e2_observed``) is returned renamed to today's ``e1_corr, e2_corr`` (``g1_corr, g2_corr`` for a
    shear estimator) and ``e1, e2`` (:func:`shera_dask.variables.current_group_names`); the store
    itself is not changed.
    """
    import xarray as xr  # on the client only (see the module docstring)

    if not (Path(path) / measurement_group(name) / "zarr.json").is_file():
        have = measurement_groups(path)
        raise DataError(f"store {str(path)!r} has no estimator group {measurement_group(name)!r}; "
                        f"it has {', '.join(have) if have else 'none'}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", category=RuntimeWarning)
        grp = xr.open_zarr(str(path), group=measurement_group(name), consolidated=False)
    rename = current_group_names(list(grp.data_vars), grp.attrs.get("kind", "distortion"))
    return grp.rename_vars(rename) if rename else grp


def layout_of_store(path: str | Path) -> StoreLayout:
    """The :class:`StoreLayout` (ids, shears, rotations, realizations, batch size) of an existing store."""
    root = zarr.open_group(str(path), mode="r")
    g = np.asarray(root["galaxy"][:], np.int64)
    shears = np.stack([np.asarray(root["g1"][:], float), np.asarray(root["g2"][:], float)], -1)
    nr = int(root["realization"].shape[0]) if "realization" in root else 0
    size = int(root["noiseless"].shape[-1]) if "noiseless" in root else int(root["y"].shape[0])
    return StoreLayout(ids=g, shears=shears, rotations=np.asarray(root["rotation"][:], float), realizations=nr,
                       stamp_size=size, batch_size=int(root["flag"].chunks[0]))


#: group of the store holding the ``shera-dask fit`` results
CALIBRATION_GROUP = "calibration"


def clear_calibration(path: str | Path) -> list[str]:
    """Delete the ``calibration/*`` groups of a store (fits of an earlier state of the run).

    A resumed run changes the measurements, so a fit stored before it is
    stale.  The metadata are reconsolidated at once.

    Returns
    -------
    list of str, the deleted group names (``calibration/noiseless``, ...).
    """
    group = Path(path) / CALIBRATION_GROUP
    if not group.is_dir():
        return []
    names = sorted(f"{CALIBRATION_GROUP}/{p.name}" for p in group.iterdir() if p.is_dir())
    shutil.rmtree(group)
    finalize(path)
    return names


def completion(path: str | Path) -> tuple[int, int]:
    """(completed galaxies, galaxies) of a store."""
    done = completed_mask(path)
    return int(done.sum()), int(done.size)


def store_attrs(path: str | Path) -> dict:
    """Root attributes of a store."""
    try:
        return dict(zarr.open_group(str(path), mode="r").attrs)
    except Exception as exc:  # zarr raises several types for a missing/invalid store
        raise DataError(f"{str(path)!r} is not a readable Zarr store: {exc}") from None


def completed_mask(path: str | Path) -> np.ndarray:
    """Per-galaxy completion flags, bool (G,)."""
    return np.asarray(zarr.open_group(str(path), mode="r")["completed"][:], bool)


def checksummed_encoding(ds) -> dict:
    """``to_zarr`` encoding giving every variable of ``ds`` zarr's default compressor (zstd) and a ``crc32c``
    checksum (the ``calibration/*`` groups ``shera-dask fit`` writes)."""
    return {name: {"compressors": [ZstdCodec(), Crc32cCodec()]} for name in ds.variables}


def finalize(path: str | Path) -> None:
    """Consolidate the store's metadata (once, at the end of a run)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        zarr.consolidate_metadata(str(path))


def open_results(path: str | Path):
    """Open a run's store as an :class:`xarray.Dataset` (lazy, dask-backed).

    Everything the store's root holds, as written: images, measurements of the first
    estimator, per-galaxy metadata and the root attributes (``config`` as JSON, ``seed``,
    ``versions``, ...); nothing is checked or converted (:func:`shera_dask.results.open_measurements`
    is the checked view that calibration reads).

    Parameters
    ----------
    path : str or Path
        The run's Zarr store.

    Returns
    -------
    xarray.Dataset
        Dims ``galaxy, shear, rotation[, realization], y, x, ...`` (docs/interfaces.md, "Store layout").

    Raises
    ------
    DataError
        If ``path`` is not a shera-dask store.
    """
    import xarray as xr  # on the client only (see the module docstring)

    if not is_store(path):
        raise DataError(f"{str(path)!r} is not a shera-dask Zarr store")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", category=RuntimeWarning)
        return xr.open_zarr(str(path))
