"""Kernel speed against GalSim's RealGalaxy on the same 28 images per galaxy, single thread.

For every bundled galaxy (100 COSMOS 26-extension galaxies, the bright galaxy 100533, the 5
AEGIS galaxies and the 543x543 SHERA galaxy 147246) both codes produce the same 14 shears x 2
rotations: the galaxy pseudo-deconvolved of its HST PSF, rotated, sheared, convolved with a
Kolmogorov target PSF (0.8" FWHM at 0.2"/pixel) and sampled on the target grid.  GalSim:
``galsim.RealGalaxy`` + ``Convolve`` + ``drawImage`` per variant (its standard use).  shera-dask:
one ``kernel.reconvolve`` call per galaxy.  Both run in this process, one thread.

Prints ms/galaxy for both and the ratio, per stamp-size class and overall, and the agreement of
the two codes' images (GalSim's interpolation of the stamp limits that comparison).

    python benchmarks/kernel_vs_galsim.py [--galaxies N] [--repeat R]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "FINUFFT_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402

from shera_dask import kernel, stamps  # noqa: E402
from shera_dask.catalog import open_catalog  # noqa: E402
from shera_dask.psf import KolmogorovPSF  # noqa: E402

SHEARS = [(0.05 * np.cos(a), 0.05 * np.sin(a)) for a in np.linspace(0, 2 * np.pi, 15)[:-1]]
ROTATIONS = [0.0, 90.0]
FWHM, SCALE = 0.8, 0.2


def output_size(gal) -> int:
    r_half = stamps.half_light_radius(gal.image)
    return stamps.stamp_size(r_half, FWHM, gal.pixel_scale, SCALE)


def time_shera(gal, size, repeat, wrap_margin=kernel.WRAP_MARGIN_FWHM):
    target = KolmogorovPSF(FWHM, SCALE)
    jac = kernel.jacobians(SHEARS, ROTATIONS)
    kw = dict(pixel_scale=gal.pixel_scale, size=size, wrap_margin=wrap_margin)
    kernel.reconvolve(gal.image, gal.psf, target, jac, **kw)  # warm-up
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        images = kernel.reconvolve(gal.image, gal.psf, target, jac, **kw).images
        best = min(best, time.perf_counter() - t0)
    return best, images


def galsim_images(gal, size, target, scale=SCALE, method="auto"):
    """GalSim's 28 images of ``gal``: RealGalaxy, rotated, sheared, convolved with ``target``, drawn."""
    import galsim

    real = galsim.RealGalaxy.makeFromImage(galsim.Image(gal.image, scale=gal.pixel_scale),
                                           galsim.InterpolatedImage(galsim.Image(gal.psf, scale=gal.pixel_scale)),
                                           xi=galsim.UncorrelatedNoise(1e-30, scale=gal.pixel_scale))
    images = np.empty((len(SHEARS), len(ROTATIONS), size, size))
    for s, g in enumerate(SHEARS):
        for r, rot in enumerate(ROTATIONS):
            obj = galsim.Convolve(real.rotate(rot * galsim.degrees).shear(g1=g[0], g2=g[1]), target)
            images[s, r] = obj.drawImage(nx=size, ny=size, scale=scale, method=method).array
    return images


def time_galsim(gal, size, repeat):
    import galsim

    target = galsim.Kolmogorov(fwhm=FWHM)
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        images = galsim_images(gal, size, target)
        best = min(best, time.perf_counter() - t0)
    return best, images


def benchmark_rows(cat, n_cosmos=None) -> list[int]:
    """Catalogue rows to time: every bundled galaxy, or the first ``n_cosmos`` 26-extension
    COSMOS galaxies plus all the others (the larger stamps)."""
    indices = list(range(len(cat)))
    if n_cosmos is None:
        return indices
    cosmos = [i for i in indices if cat.table["source"][i] == "cosmos26"][:n_cosmos]
    return cosmos + [i for i in indices if cat.table["source"][i] != "cosmos26"]


def size_classes(stamp_sides):
    """``(label, mask)`` of the stamp-size classes the targets are stated for, and of all."""
    n = np.asarray(stamp_sides)
    return [("stamps <= 64 px", n <= 64), ("65-200 px", (n > 64) & (n <= 200)),
            ("> 200 px (147246)", n > 200), ("all", np.ones(len(n), bool))]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--galaxies", type=int, default=None, help="limit the number of 26-extension galaxies")
    parser.add_argument("--repeat", type=int, default=3, help="best of R timings per galaxy")
    args = parser.parse_args(argv)

    warnings.simplefilter("ignore")
    cat = open_catalog("bundled")
    indices = benchmark_rows(cat, args.galaxies)
    rows = []
    for i in indices:
        gal = cat.galaxy(i)
        size = output_size(gal)
        t_shera, ours = time_shera(gal, size, args.repeat)
        t_periodic, _ = time_shera(gal, size, args.repeat, wrap_margin=None)
        t_galsim, theirs = time_galsim(gal, size, max(1, args.repeat // 2))
        diff = np.abs(ours - theirs).max() / np.abs(theirs).max()
        rows.append((gal.ident, max(gal.image.shape), size, t_shera * 1e3, t_periodic * 1e3, t_galsim * 1e3, diff))
    rows = np.array(rows)
    print(f"shera: exact (internal grid with a {kernel.WRAP_MARGIN_FWHM:g}-FWHM margin); periodic: wrap_margin=None, "
          "the output stamp is")
    print("the FFT period, as in SHERA and GalSim.  max|diff|/peak: shera exact vs GalSim's images.")
    print(f"{'ident':>8} {'stamp':>6} {'out':>4} {'shera ms':>9} {'periodic':>9} {'galsim ms':>10} {'ratio':>7} "
          f"{'ratio p.':>8} {'max|diff|/peak':>15}")
    for ident, n_in, n_out, ts, tp, tg, d in rows:
        print(f"{int(ident):8d} {int(n_in):6d} {int(n_out):4d} {ts:9.2f} {tp:9.2f} {tg:10.1f} {tg / ts:7.1f} "
              f"{tg / tp:8.1f} {d:15.2e}")
    print()
    for label, sel in size_classes(rows[:, 1]):
        if sel.any():
            ts, tp, tg = (np.median(rows[sel, c]) for c in (3, 4, 5))
            print(f"{label:>20}: {int(sel.sum()):4d} galaxies, median ms: shera {ts:7.2f}, periodic {tp:7.2f}, "
                  f"galsim {tg:8.1f}; ratio {tg / ts:6.1f}x exact (min {np.min(rows[sel, 5] / rows[sel, 3]):.1f}x), "
                  f"{tg / tp:6.1f}x periodic")
    print("28 images per galaxy; targets: >= 45x on stamps <= 64 px, >= 35x on 65-200 px, >= 20x on 147246")


if __name__ == "__main__":
    main()
