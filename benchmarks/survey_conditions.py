"""Cost of per-galaxy observing conditions: one global PSF vs a drawn population vs a stamp per galaxy.

Runs the workflow in this process (one in-process Dask worker, one thread) on the first
``--galaxies`` bundled galaxies (default 48) with the default 14 shears x 2 rotations and one noise
realisation, for each target-PSF mode:

* ``shared``: the default Kolmogorov 0.8" / 0.2" for every galaxy (the kernel's frequency
  plans and the PSF image are reused);
* ``population``: Kolmogorov with FWHM uniform in [0.75, 0.9]" and PSF shears of a few per cent,
  drawn per galaxy (every galaxy rebuilds its plans, PSF image and PSF moments);
* ``per_galaxy``: the population's PSF images written as a FITS cube and read back as stamps.

Printed: the batch computation time per galaxy (``RunSummary.timings['compute']``), the
fastest of ``--repeat`` interleaved repetitions, and the ratio to ``shared``.  Run with
``--modes shared`` on another checkout (``PYTHONPATH=...``) to compare the shared case
across versions in the same session.

    python benchmarks/survey_conditions.py [--galaxies 48] [--repeat 3] [--modes shared,population,per_galaxy]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

POPULATION = {"kind": "population", "profile": "kolmogorov", "scale": 0.2, "fwhm": {"uniform": [0.75, 0.9]},
              "g1": {"normal": [0.0, 0.02]}, "g2": {"normal": [0.0, 0.02]}}


def _config(mode: str, galaxies: int, out: Path, cube: Path):
    from shera_dask.config import RunConfig

    psf = {"shared": {"kind": "kolmogorov", "fwhm": 0.8, "scale": 0.2}, "population": POPULATION,
           "per_galaxy": {"kind": "per_galaxy", "path": str(cube), "scale": 0.2}}[mode]
    return RunConfig.from_dict({"galaxies": galaxies, "batch_size": 16, "out": str(out),
                                "target": {"psf": psf}})


def _write_cube(path: Path, galaxies: int, stamp: int) -> None:
    import numpy as np
    from astropy.io import fits

    from shera_dask.catalog import open_catalog
    from shera_dask.config import psf_source_from_config

    source = psf_source_from_config(POPULATION)
    ids = open_catalog("bundled").ids
    cube = np.array([source.psf_for(int(ids[i]), 20121).image(stamp) for i in range(len(ids))])
    fits.PrimaryHDU(cube).writeto(path, overwrite=True)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--galaxies", type=int, default=48)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--modes", default="shared,population,per_galaxy")
    args = parser.parse_args(argv)
    from distributed import Client

    from shera_dask import workflow

    modes = args.modes.split(",")
    best: dict = {}
    with tempfile.TemporaryDirectory() as tmp, Client(processes=False, n_workers=1, threads_per_worker=1,
                                                      dashboard_address=None) as client:
        tmp = Path(tmp)
        if "per_galaxy" in modes:
            _write_cube(tmp / "psfs.fits", args.galaxies, 41)
        for mode in modes:  # warm-up: compilation, caches
            workflow.run(_config(mode, 4, tmp / f"warm-{mode}.zarr", tmp / "psfs.fits"), progress=False,
                         client=client)
        for rep in range(args.repeat):
            for mode in modes:
                cfg = _config(mode, args.galaxies, tmp / f"{mode}-{rep}.zarr", tmp / "psfs.fits")
                summary = workflow.run(cfg, progress=False, client=client)
                ms = 1e3 * summary.timings["compute"] / args.galaxies
                print(f"  rep {rep} {mode:>10}: {ms:6.1f} ms/galaxy")
                best[mode] = min(best.get(mode, float("inf")), ms)
    base = best.get("shared")
    for mode, ms in best.items():
        ratio = f"  ({ms / base:.2f}x shared)" if base else ""
        print(f"{mode:>10}: {ms:6.1f} ms/galaxy (fastest of {args.repeat}){ratio}")


if __name__ == "__main__":
    main()
