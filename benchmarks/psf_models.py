"""Kernel cost of a survey's own PSF model at each galaxy's position, and of a local WCS.

Each galaxy gets its own target PSF (so the kernel's frequency plan and wrap terms are rebuilt per
galaxy, as in a PSFEx / Piff run), 14 default shears x 2 rotations on 41 x 41 stamps, for the first
``--galaxies`` bundled galaxies.  Three cases, interleaved, the median time per galaxy kept:

1. the workflow's PSFEx model (PSF_SAMP = 0.5, 71 x 71 samples) taken exactly as a super-sampled
   stamp (its 9 aliases on the 0.2" grid);
2. the same PSF as a stamp on the 0.2" grid (PSF_SAMP = 1: its image on the output pixels);
3. case 1 on the workflow's sheared local WCS (kernel Jacobians A B: the quarter turns of the sky frame no
   longer pair opposite shears, so more frequencies are evaluated).

Ratios are what to compare (times depend on the machine and its load); run with OMP_NUM_THREADS=1
OPENBLAS_NUM_THREADS=1 (as Dask nanny workers are).

    python benchmarks/psf_models.py [--galaxies 10] [--repeat 3]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def main() -> None:
    from shera_dask import kernel, wcs
    from shera_dask.catalog import open_catalog
    from shera_dask.config import default_shears
    from shera_dask.psf import StampPSF
    from shera_dask.psfex import read_psfex

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--galaxies", type=int, default=10)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()

    model = read_psfex(Path(__file__).resolve().parents[1] / "workflows" / "psfex_model.psf")
    catalog = open_catalog("bundled")
    galaxies = [catalog.galaxy(i) for i in range(args.galaxies)]
    jac = kernel.jacobians(default_shears(), [0.0, 90.0])
    scale, frame = wcs.pixel_frame([[0.2, 0.002], [0.002, 0.2]])
    cases = {
        "PSFEx PSF_SAMP=0.5 (exact, super-sampled)": (lambda a: StampPSF(a, 0.2, sampling=0.5), jac),
        "the same PSF on the 0.2\" grid (PSF_SAMP=1)":
            (lambda a: StampPSF(StampPSF(a, 0.2, sampling=0.5).image(41), 0.2), jac),
        "PSF_SAMP=0.5 on the sheared local WCS": (lambda a: StampPSF(a, scale, sampling=0.5),
                                                  wcs.kernel_jacobians(jac, frame)),
    }
    times = {name: [] for name in cases}
    for rep in range(args.repeat + 1):
        for name, (make, j) in cases.items():
            for i, gal in enumerate(galaxies):
                # a new position (a new PSF) for every galaxy and repetition: nothing cached carries over
                target = make(model.arrays_at([50.0 + 190.0 * i + rep], [100.0 + 370.0 * i + rep])[0])
                t0 = time.perf_counter()
                kernel.reconvolve(gal.image, gal.psf, target, j, pixel_scale=gal.pixel_scale, size=41)
                if rep:  # the first pass compiles and imports
                    times[name].append(time.perf_counter() - t0)
    base = np.median(times[list(cases)[1]])
    for name, t in times.items():
        print(f"{name:48s} {1e3 * np.median(t):7.1f} ms per galaxy (28 images)  x{np.median(t) / base:.2f}")


if __name__ == "__main__":
    main()
