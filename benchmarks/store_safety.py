"""What storage safety costs: checksums and chunk records per batch write, verification, input digests.

    python benchmarks/store_safety.py [--batches 12] [--catalog DIR_OR_FITS] [--galaxies 17706] [--workdir /tmp]

1. Batch writes (``store_chunks.write_region``, as a batch task does) of the default deep run's batch:
   64 galaxies x 14 shears x 2 rotations x (noiseless + 1 noisy) 41x41 float32 stamps with
   their measurements (one estimator group), ~26 MB per batch, into four stores:

   * ``plain``: the layout before checksums (raw and Blosc-LZ4 chunks, no records);
   * ``crc32c``: every chunk with its CRC-32C, no chunk records;
   * ``crc32c + records``: what a run writes (checksums and the per-batch chunk records);
   * ``crc32c + empty chunks``: the alternative to records (zarr writes all-fill chunks too).

   Printed per store: the median and fastest of ``--batches`` batch writes (ms) and the
   overhead against ``plain``.
2. ``integrity.verify_store`` of the ``crc32c + records`` store: deep (every byte read and
   checksummed) and shallow (a stat per chunk), per GB and per batch.
3. ``inputs.input_digests`` of the paper-scale catalogue: ``benchmarks/make_catalog.py``'s
   RealGalaxyCatalog of ``--galaxies`` galaxies is written to ``--workdir`` first (not timed;
   or give one with ``--catalog``), then hashed twice (the second from the page cache).

Timings depend on the machine and its load; the ratios are the point.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def _layout(n_batches: int):
    from shera_dask.config import default_shears
    from shera_dask.store import MEASUREMENT_KEYS, StoreLayout

    g = 64 * n_batches
    return StoreLayout(ids=np.arange(g, dtype=np.int64), shears=np.array(default_shears()),
                       rotations=np.array([0.0, 90.0]), realizations=1, stamp_size=41, batch_size=64,
                       catalog={"mag": np.linspace(20, 24, g), "weight": np.ones(g)},
                       groups=(("regauss", MEASUREMENT_KEYS, {}),))


def _batch(layout, rng):
    """One batch's arrays: smooth galaxies (compressible like real noiseless stamps), noisy copies."""
    from shera_dask.store import _group_variables, _variables, measurement_group

    n, s, r, size = layout.batch_size, len(layout.shears), len(layout.rotations), layout.stamp_size
    y, x = np.mgrid[:size, :size] - size // 2
    widths = rng.uniform(1.5, 5.0, (n, s, r, 1, 1))
    noiseless = (1000 * np.exp(-0.5 * (x * x + y * y) / widths ** 2) / (2 * np.pi * widths ** 2)).astype(np.float32)
    arrays = {}
    sizes = {"galaxy": n, "shear": s, "rotation": r, "realization": 1, "y": size, "x": size, "psf_y": size,
             "psf_x": size}
    for name, (dims, dtype) in _variables(layout).items():
        shape = tuple(sizes[d] for d in dims)
        arrays[name] = (rng.normal(size=shape) * 10).astype(dtype) if dtype.kind != "b" else np.ones(shape, bool)
    arrays["noiseless"] = noiseless
    arrays["noisy"] = (noiseless[:, :, :, None] + rng.normal(size=(n, s, r, 1, size, size))).astype(np.float32)
    for key, (dims, dtype) in _group_variables(layout, layout.groups[0][1]).items():
        shape = tuple(sizes[d] for d in dims)
        value = (rng.normal(size=shape)).astype(dtype) if dtype.kind != "b" else np.ones(shape, bool)
        arrays[f"{measurement_group('regauss')}/{key}"] = value
    return arrays


def _make(path, layout, variant):
    from zarr.codecs import BloscCodec, ZstdCodec

    from shera_dask import store, store_chunks

    real_compressors, real_records = store._compressors, store_chunks.create_chunk_records
    if variant == "plain":
        def then(name, batch_names):
            if name in ("noiseless", "target_psf"):
                return [BloscCodec(cname="lz4", clevel=5, shuffle="shuffle")]
            return [] if name in batch_names else [ZstdCodec()]

        store._compressors = then
    if variant != "crc32c + records":
        store_chunks.create_chunk_records = lambda *args, **kwargs: None
    try:
        store.create_store(path, layout)
    finally:
        store._compressors, store_chunks.create_chunk_records = real_compressors, real_records


def write_costs(workdir: Path, n_batches: int) -> dict:
    import zarr

    from shera_dask import store_chunks
    from shera_dask.store_chunks import write_region

    layout = _layout(n_batches)
    rng = np.random.default_rng(1)
    batches = [_batch(layout, rng) for _ in range(2)]
    mb = sum(a.nbytes for a in batches[0].values()) / 1e6
    out = {}
    variants = ("plain", "crc32c", "crc32c + records", "crc32c + empty chunks")
    for variant in variants:
        _make(workdir / variant.replace(" ", "_"), layout, variant)
    times = {v: [] for v in variants}
    spent = {"records": 0.0}
    real_record = store_chunks._write_record

    def timed_record(*args):
        t0 = time.perf_counter()
        real_record(*args)
        spent["records"] += time.perf_counter() - t0

    store_chunks._write_record = timed_record
    try:
        for b in range(n_batches):  # interleaved, in a rotating order, so that load and order affect all alike
            for k in range(len(variants)):
                variant = variants[(b + k) % len(variants)]
                path = workdir / variant.replace(" ", "_")
                t0 = time.perf_counter()
                if variant == "crc32c + empty chunks":
                    with zarr.config.set({"array.write_empty_chunks": True}):
                        write_region(path, b * 64, batches[b % 2])
                else:
                    write_region(path, b * 64, batches[b % 2], record=(variant == "crc32c + records"))
                times[variant].append(time.perf_counter() - t0)
    finally:
        store_chunks._write_record = real_record
    base = statistics.median(times["plain"])
    print(f"batch writes: {n_batches} batches of {mb:.1f} MB (64 galaxies x 56 images of 41x41 + measurements)")
    for variant in variants:
        med, best = statistics.median(times[variant]), min(times[variant])
        out[variant] = med
        print(f"  {variant:24s} median {1e3 * med:7.1f} ms  fastest {1e3 * best:7.1f} ms  "
              f"({med / base - 1:+.1%} against plain)")
    print(f"  of which writing the chunk records (2 groups): {1e3 * spent['records'] / n_batches:.2f} ms per batch")
    return out


def verify_costs(workdir: Path) -> None:
    from shera_dask.integrity import verify_store

    path = workdir / "crc32c_+_records"
    for deep in (True, False):
        t0 = time.perf_counter()
        report = verify_store(path, deep=deep)
        dt = time.perf_counter() - t0
        assert not report.damage, report.line()
        size = sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 1e9
        print(f"verify_store deep={deep}: {report.chunks} chunks, {size:.2f} GB in {dt:.2f} s "
              f"({size / dt:.2f} GB/s, {1e3 * dt / report.batches:.1f} ms per batch)")


def digest_costs(catalog: Path, n: int) -> None:
    from shera_dask.catalog import open_catalog
    from shera_dask.config import RunConfig
    from shera_dask.inputs import input_digests

    config = RunConfig.from_dict({"catalog": str(catalog)})
    cat = open_catalog(str(catalog))
    rows = np.arange(min(n, len(cat)))
    for attempt in ("first", "again"):
        t0 = time.perf_counter()
        digests = input_digests(config, cat, rows)
        dt = time.perf_counter() - t0
        size = sum(d["bytes"] for d in digests.values()) / 1e9
        print(f"input_digests ({attempt}): {len(digests)} files, {size:.2f} GB of {len(rows)} galaxies in {dt:.2f} s "
              f"({size / dt:.2f} GB/s)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, default=12)
    ap.add_argument("--catalog", type=Path, default=None, help="a RealGalaxyCatalog FITS file (else one is written)")
    ap.add_argument("--galaxies", type=int, default=17_706)
    ap.add_argument("--workdir", default=None)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="shera-store-safety-", dir=args.workdir))
    try:
        write_costs(tmp, args.batches)
        verify_costs(tmp)
        catalog = args.catalog
        if catalog is None:
            from make_catalog import write_catalog

            print(f"writing the catalogue of {args.galaxies} galaxies (not timed) ...", flush=True)
            catalog = write_catalog(args.galaxies, tmp / "catalog")
        elif catalog.is_dir():
            catalog = next(catalog.glob("real_galaxy_catalog_*[0-9].fits"))
        digest_costs(catalog, args.galaxies)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
