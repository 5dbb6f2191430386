"""Speed of the metacal estimator against GalSim's recipe (ngmix's) + galsim.hsm, same process.

Per object on 41 x 41 stamps (single thread, warm, best of ``--repeat``): this package's
five metacal images and their measurement (``measure_arrays(images, psf,
estimator="metacal")``: the kernel's five images, adaptive moments of each, R, R2,
sigma_e) against GalSim's recipe -- lanczos15 ``InterpolatedImage`` of the image and the
PSF, ``Deconvolve``, ``shear``, ``Convolve`` with the dilated PSF, ``drawImage(method=
"no_pixel")`` for each of the five -- plus ``galsim.hsm.FindAdaptiveMom`` of each.  The
objects are GalSim-drawn Sersic galaxies (n 0.5-4, half-light radius 0.5-1.5", |e| < 0.6)
through the package's default target (Kolmogorov 0.7" seeing, 0.2" pixels), one PSF
stamp for all (the PSF of a coadd cell or a run); the targets are ``noiseless`` (no
fixnoise) and ``noisy`` (fixnoise on: a second pass of a noise field through the
operation, on both sides).  ``--per-object-psf`` gives every object its own PSF, one never
seen before in the process (the PSF's set-up -- reconvolution PSF, threshold, frequency plan,
wrap-around correction -- is then paid per object).

Target (the issue's): this package >= 10x faster per object.

Run:  python benchmarks/metacal_vs_galsim.py [--objects 40] [--repeat 5] [--per-object-psf]
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

_clock = time.process_time
SIZE = 41
STEP = 0.01
SCALE = 0.2


def objects(galsim, n, rng, per_object_psf):
    """n images (n, 41, 41) and their PSF stamps (n, 41, 41) (the same one unless per_object_psf)."""
    images, psfs = [], []
    psf = None
    for _ in range(n):
        if psf is None or per_object_psf:
            fwhm = 0.7 * rng.uniform(0.9, 1.1) if per_object_psf else 0.7
            psf = galsim.Kolmogorov(fwhm=fwhm).shear(g1=rng.uniform(-0.03, 0.03) if per_object_psf else 0.0,
                                                     g2=0.0)
            psf_image = psf.drawImage(nx=SIZE, ny=SIZE, scale=SCALE).array
        gal = galsim.Sersic(n=rng.uniform(0.5, 4.0), half_light_radius=rng.uniform(0.5, 1.5), flux=1e4)
        gal = gal.shear(e=rng.uniform(0, 0.6), beta=rng.uniform(0, np.pi) * galsim.radians)
        images.append(galsim.Convolve(gal, psf).drawImage(nx=SIZE, ny=SIZE, scale=SCALE).array)
        psfs.append(psf_image / psf_image.sum())
    return np.array(images), np.array(psfs)


def galsim_recipe(galsim, image, psf, noise=None):
    """ngmix's metacal images (five) and galsim.hsm adaptive moments of each; with ``noise``, fixnoise."""
    def interpolated(a):
        return galsim.InterpolatedImage(galsim.Image(a, scale=1.0), x_interpolant="lanczos15")

    psf_int = interpolated(psf)
    target = psf_int.dilate(1.0 + 2.0 * STEP)
    inputs = [image] if noise is None else [image, np.rot90(noise)]
    drawn = []
    for k, arr in enumerate(inputs):
        deconvolved = galsim.Convolve(interpolated(arr), galsim.Deconvolve(psf_int))
        out = []
        for g1, g2 in ((0, 0), (STEP, 0), (-STEP, 0), (0, STEP), (0, -STEP)):
            im = galsim.Convolve(deconvolved.shear(g1=g1, g2=g2), target).drawImage(
                nx=SIZE, ny=SIZE, scale=1.0, method="no_pixel").array
            out.append(im if k == 0 else np.rot90(im, k=-1))
        drawn.append(out)
    images = drawn[0] if noise is None else [a + b for a, b in zip(*drawn)]
    return [galsim.hsm.FindAdaptiveMom(galsim.Image(im), strict=False) for im in images]


def best(fn, repeat):
    times = []
    for _ in range(repeat):
        t0 = _clock()
        fn()
        times.append(_clock() - t0)
    return min(times)


def main(argv=None):
    import galsim

    from shera_dask.measurement import measure_arrays

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--objects", type=int, default=40)
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--per-object-psf", action="store_true")
    args = p.parse_args(argv)
    rng = np.random.default_rng(3)
    images, psfs = objects(galsim, args.objects, rng, args.per_object_psf)
    sky = 1.0
    noisy = images + rng.standard_normal(images.shape) * np.sqrt(sky)
    noise = rng.standard_normal(images.shape) * np.sqrt(sky)
    n = len(images)
    print(f"{n} objects of {SIZE} x {SIZE} px, step {STEP}, "
          + ("a PSF per object" if args.per_object_psf else "one PSF") + "; CPU seconds per object, best of "
          f"{args.repeat}")
    for label, stack, variance, fix in (("noiseless", images, 0.0, False), ("noisy, fixnoise", noisy, sky, True)):
        est = {"name": "metacal", "options": {"step": STEP, "fixnoise": fix, "seed": 1}}

        fresh = iter([objects(galsim, n, np.random.default_rng(100 + r), True)[1] for r in range(args.repeat)])

        def ours():
            if args.per_object_psf:
                # PSFs never seen before (every cache of the package misses), one per object
                new_psfs = next(fresh)
                for i in range(n):
                    measure_arrays(stack[i:i + 1], new_psfs[i], sky_variance=variance, estimator=est)
            else:
                measure_arrays(stack, psfs[0], sky_variance=variance, estimator=est)

        def one_by_one():
            for i in range(n):
                measure_arrays(stack[i:i + 1], psfs[i], sky_variance=variance, estimator=est)

        def theirs():
            for i in range(n):
                galsim_recipe(galsim, stack[i], psfs[i], noise[i] if fix else None)

        if not args.per_object_psf:
            ours()       # warm: compilation, plans
        else:
            measure_arrays(stack[:1], psfs[0], sky_variance=variance, estimator=est)   # compilation
        theirs()
        t_ours = best(ours, args.repeat) / n
        t_one = best(one_by_one, args.repeat) / n if not args.per_object_psf else t_ours
        t_gs = best(theirs, max(1, args.repeat // 2)) / n
        print(f"  {label:16s} shera-dask {t_ours * 1e3:6.2f} ms (one call per object {t_one * 1e3:6.2f} ms)   "
              f"GalSim recipe + hsm {t_gs * 1e3:6.2f} ms   ratio {t_gs / t_ours:5.1f}x "
              f"({t_gs / t_one:5.1f}x one by one)")


if __name__ == "__main__":
    main()
