"""Cost of two per-galaxy inputs of a survey run: the target PSF's moments and a catalogue noise column.

1. ``psf_moments``: the store's ``psf_fwhm, psf_e1, psf_e2, psf_sigma`` of one target-PSF image,
   now from the adaptive-moment pass alone (``measurement.hsm.adaptive_moment_arrays``), against
   what it used to call, ``measure_arrays(psf[None], psf)`` (which also re-Gaussianizes the PSF by
   itself).  Same numbers bit for bit (tests/test_survey.py); per-galaxy PSF modes pay this once
   per galaxy.  Kolmogorov PSFs of 0.55/0.7/0.9" on 0.2" pixels, stamps of 33, 41 and 64 pixels.
2. ``Catalog.column``: reading one user column of a RealGalaxyCatalog table of ``--rows`` rows
   and 40 columns (written to a temporary folder; image paths are not read), against reading the
   whole table as :func:`open_catalog` does.

Interleaved repetitions, fastest kept; run with OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 (as Dask
nanny workers are).

    python benchmarks/per_galaxy_inputs.py [--rows 100000] [--repeat 7]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def _best(functions: dict, repeat: int, inner: int) -> dict:
    best = dict.fromkeys(functions, float("inf"))
    for _ in range(repeat):
        for name, f in functions.items():
            t = time.perf_counter()
            for _ in range(inner):
                f()
            best[name] = min(best[name], (time.perf_counter() - t) / inner)
    return best


def psf_moment_costs(repeat: int) -> None:
    from shera_dask.measurement import measure_arrays
    from shera_dask.psf import KolmogorovPSF
    from shera_dask.workflow import psf_moments

    for n in (33, 41, 64):
        images = [KolmogorovPSF(f, 0.2, g1=0.03, g2=-0.02).image(n) for f in (0.55, 0.7, 0.9)]
        best = _best({"measure_arrays": lambda: [measure_arrays(im[None], im, sky_variance=0.0) for im in images],
                      "psf_moments": lambda: [psf_moments(im, 0.2) for im in images]}, repeat, 20)
        old, new = best["measure_arrays"] / 3, best["psf_moments"] / 3
        print(f"PSF moments, {n}x{n} stamp: measure_arrays {old * 1e3:.3f} ms, psf_moments {new * 1e3:.3f} ms "
              f"per PSF ({old / new:.0f}x)")


def column_costs(rows: int, repeat: int) -> None:
    from astropy.table import Table

    from shera_dask.catalog import open_catalog, read_table

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "cat.fits"
        rng = np.random.default_rng(1)
        t = Table({"IDENT": np.arange(rows), "GAL_FILENAME": ["g.fits"] * rows, "PSF_FILENAME": ["p.fits"] * rows,
                   "GAL_HDU": np.arange(rows), "PSF_HDU": np.arange(rows),
                   **{f"C{k:02d}": rng.normal(size=rows) for k in range(35)}, "SKY_VAR": rng.uniform(0.3, 0.6, rows)})
        t.write(path, format="fits")
        cat = open_catalog(path)
        best = _best({"whole table": lambda: read_table(path),
                      "Catalog.column": lambda: cat.subset(slice(None)).column("sky_var")}, repeat, 1)
        print(f"catalogue of {rows} rows x 40 columns: whole table {best['whole table'] * 1e3:.1f} ms, "
              f"one column {best['Catalog.column'] * 1e3:.1f} ms (first read of a new Catalog object)")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=100_000)
    parser.add_argument("--repeat", type=int, default=7)
    args = parser.parse_args(argv)
    psf_moment_costs(args.repeat)
    column_costs(args.rows, args.repeat)
    import os

    print(f"load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
