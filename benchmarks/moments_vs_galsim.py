"""Speed and accuracy of the native batched HSM measurement against galsim.hsm, same process.

Stacks of 28-56 images of 24-64 pixels (one Sersic galaxy per stack in its
shear x rotation variants, as the workflow measures them, plus a noisy copy),
single thread.  For each stack the native call ``measure_arrays(stack, psf)``
is timed against ``galsim.hsm.FindAdaptiveMom`` + ``galsim.hsm.EstimateShear
(shear_est="REGAUSS")`` on every image of the stack.  Prints both per-image
times and their ratio (target: native >= 3x faster), then the same for
workflow-like batches of 56 images of 25-45 pixels.

``--accuracy N`` instead compares the numbers on N GalSim-drawn Sersic
galaxies (sizes giving R2 ~ 0.2-0.95, distortions up to 0.7, S/N 10 to
noiseless, per-image elliptical Moffat PSFs, stamps of 24-64 pixels) plus
the kernel's own outputs (``shera_dask.simulate``) on bundled COSMOS
galaxies, and prints the distribution of the differences.

The first table times every built-in estimator (regauss, ksb, bj, linear)
*through the public* ``shera_dask.measure()`` (Dataset returned; warm,
steady state, best of ``--repeat``) against ``galsim.hsm.FindAdaptiveMom``
+ ``EstimateShear(shear_est=...)`` on stacks of 20 GalSim-drawn galaxies of
32-64 px, noiseless and noisy (``--estimators-only`` stops after it).

Run:  python benchmarks/moments_vs_galsim.py [--repeat 5] [--estimators-only]
      python benchmarks/moments_vs_galsim.py --accuracy 600
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def make_stack(rng, n_images, size, galsim):
    """One Sersic galaxy sheared / rotated n_images ways, convolved with a Moffat PSF."""
    fwhm = rng.uniform(2.5, 4.0)
    psf = galsim.Moffat(beta=3.0, fwhm=fwhm).shear(e1=0.03, e2=-0.02)
    hlr = rng.uniform(0.4, 1.2) * fwhm
    hlr = min(hlr, size / 10)
    gal = galsim.Sersic(n=rng.uniform(0.5, 4.0), half_light_radius=hlr, flux=1e4)
    gal = gal.shear(e=rng.uniform(0.0, 0.6), beta=rng.uniform(0, np.pi) * galsim.radians)
    images = []
    for k in range(n_images):
        g1, g2 = rng.uniform(-0.05, 0.05, 2)
        variant = gal.rotate((90.0 * (k % 2)) * galsim.degrees).shear(g1=g1, g2=g2)
        images.append(galsim.Convolve(variant, psf).drawImage(nx=size, ny=size, scale=1.0).array)
    psf_image = psf.drawImage(nx=size, ny=size, scale=1.0).array
    return np.array(images), psf_image


# CPU time of this (single-threaded) process: less sensitive than wall time to other
# processes sharing the machine.
_clock = time.process_time


def time_galsim(stack, psf_image, galsim):
    psf_im = galsim.Image(psf_image)
    t0 = _clock()
    for img in stack:
        im = galsim.Image(img)
        galsim.hsm.FindAdaptiveMom(im, strict=False)
        galsim.hsm.EstimateShear(im, psf_im, shear_est="REGAUSS", strict=False)
    return _clock() - t0


def time_galsim_estimator(stack, psf_image, galsim, shear_est):
    psf_im = galsim.Image(psf_image)
    t0 = _clock()
    for img in stack:
        im = galsim.Image(img)
        galsim.hsm.FindAdaptiveMom(im, strict=False)
        galsim.hsm.EstimateShear(im, psf_im, shear_est=shear_est, strict=False)
    return _clock() - t0


def time_measure(stack, psf_image, measure, estimator):
    t0 = _clock()
    measure(stack, psf_image, estimator=estimator)
    return _clock() - t0


def estimator_speed(rng, repeat, galsim):
    """Per-image time of each built-in estimator through measure() vs galsim.hsm."""
    from shera_dask import measure

    estimators = ("regauss", "ksb", "bj", "linear")
    stacks = []
    for size in (32, 48, 64):
        stack, psf_image = make_stack(rng, 20, size, galsim)
        stacks.append((size, "none", stack, psf_image))
        noisy = stack + rng.normal(0.0, stack.max() / 30.0, stack.shape)
        stacks.append((size, "S/N~", noisy, psf_image))
    print("built-in estimators through shera_dask.measure() (Dataset), stacks of 20 images:")
    print(f"{'estimator':>9} {'size':>4} {'noise':>6} {'measure ms/img':>15} {'galsim ms/img':>14} {'ratio':>6}")
    summary = {}
    for est in estimators:
        ratios = []
        for size, label, data, psf_image in stacks:
            measure(data[:2], psf_image, estimator=est)          # warm-up (compilation)
            tn, tg = np.inf, np.inf
            for _ in range(repeat):                               # interleaved, best of
                tn = min(tn, time_measure(data, psf_image, measure, est))
                tg = min(tg, time_galsim_estimator(data, psf_image, galsim, est.upper()))
            ratios.append(tg / tn)
            print(f"{est:>9} {size:4d} {label:>6} {1e3 * tn / len(data):15.3f} {1e3 * tg / len(data):14.3f} "
                  f"{tg / tn:6.2f}")
        summary[est] = ratios
    for est, ratios in summary.items():
        print(f"{est}: galsim/measure median {np.median(ratios):.2f} (min {np.min(ratios):.2f}); target >= 3")
    print()


def time_native(stack, psf_image, measure_arrays):
    t0 = _clock()
    measure_arrays(stack, psf_image)
    return _clock() - t0


def sersic_sample(rng, n_images, galsim):
    """GalSim-drawn test images: list of (images (k, s, s), psfs (k, s, s), sky_variance (k,))."""
    groups = []
    sizes = (24, 32, 48, 64)
    per = -(-n_images // len(sizes))
    for size in sizes:
        imgs, psfs, skys = [], [], []
        for _ in range(per):
            fwhm = rng.uniform(2.0, 4.0)
            psf = galsim.Moffat(beta=rng.uniform(2.5, 4.5), fwhm=fwhm).shear(
                e1=rng.uniform(-0.08, 0.08), e2=rng.uniform(-0.08, 0.08))
            # galaxy size relative to the PSF spans R2 ~ 0.2 ... 0.95
            hlr = fwhm * np.exp(rng.uniform(np.log(0.25), np.log(2.5)))
            hlr = min(hlr, size / 9.0)
            n = rng.uniform(0.5, 4.0)
            gal = galsim.Sersic(n=n, half_light_radius=hlr, flux=1e4).shear(
                e=rng.uniform(0.0, 0.7), beta=rng.uniform(0, np.pi) * galsim.radians)
            obj = galsim.Convolve(gal, psf).shift(*rng.uniform(-1.0, 1.0, 2))
            img = obj.drawImage(nx=size, ny=size, scale=1.0).array
            sky = 0.0
            if rng.uniform() > 0.25:             # 75% noisy, S/N 10 ... 300
                snr = np.exp(rng.uniform(np.log(10.0), np.log(300.0)))
                sig_obs = np.sqrt((fwhm / 2.355) ** 2 + (hlr / 1.18) ** 2)
                sky = (1e4 / (snr * sig_obs * np.sqrt(4 * np.pi))) ** 2
                img = img + rng.normal(0.0, np.sqrt(sky), img.shape)
            imgs.append(img)
            psfs.append(psf.drawImage(nx=size, ny=size, scale=1.0).array)
            skys.append(sky)
        groups.append((np.array(imgs), np.array(psfs), np.array(skys)))
    return groups


def kernel_sample(n_galaxies, fwhm=1.2, scale=0.396):
    """The kernel's outputs: bundled COSMOS galaxies, 4 shears x 2 rotations, a Moffat target PSF."""
    from shera_dask import simulate
    from shera_dask.catalog import open_catalog
    from shera_dask.psf import MoffatPSF

    cat = open_catalog("bundled")
    target = MoffatPSF(fwhm=fwhm, beta=3.0, scale=scale)
    groups = []
    for i in range(min(n_galaxies, len(cat))):
        g = cat.galaxy(i)
        try:
            ims = simulate(g.image, g.psf, target, pixel_scale=g.pixel_scale, target_scale=scale,
                           shears=((0, 0), (0.02, 0), (0, 0.02), (-0.03, 0.01)), rotations=(0, 90),
                           flux=1e4, band_limit="ignore")
        except Exception as err:  # a galaxy the kernel refuses is not a measurement test
            print(f"  kernel sample: galaxy {g.ident} skipped ({type(err).__name__}: {err})")
            continue
        ims = ims.reshape((-1,) + ims.shape[-2:])
        groups.append((ims, target.image(ims.shape[-1]), np.zeros(len(ims))))
    return groups


def compare(groups, measure_arrays):
    """Native vs galsim numbers over all groups: dict name -> concatenated arrays."""
    nat, ref = [], []
    for imgs, psfs, sky in groups:
        nat.append(measure_arrays(imgs, psfs, sky_variance=sky))
        ref.append(measure_arrays(imgs, psfs, sky_variance=sky, method="galsim"))
    cat = lambda rs: {k: np.concatenate([r[k].reshape(-1) for r in rs]) for k in rs[0]}
    return cat(nat), cat(ref)


def report(nat, ref, label):
    """Print the difference distributions and the pass fractions against the issue's tolerances."""
    n = len(ref["flag"])
    g_ok = ref["flag"] == 0
    n_ok = nat["flag"] == 0
    print(f"\n{label}: {n} images; galsim measures {g_ok.sum()}, native {n_ok.sum()}; "
          f"flag disagreements {np.sum(g_ok != n_ok)} ({100 * np.mean(g_ok != n_ok):.2f}%)")
    for i in np.flatnonzero(g_ok != n_ok)[:10]:
        print(f"   image {i}: galsim flag {ref['flag'][i]}, native flag {nat['flag'][i]}")
    both = g_ok & n_ok
    tol = {"e1": (1e-5, "abs"), "e2": (1e-5, "abs"), "sigma": (1e-5, "rel"), "e1_corr": (1e-4, "abs"),
           "e2_corr": (1e-4, "abs"), "R2": (1e-4, "abs"), "x0": (1e-5, "abs"), "y0": (1e-5, "abs"),
           "flux": (1e-5, "rel"), "sigma_e": (1e-4, "rel")}
    print(f"   {'quantity':9s} {'median':>10s} {'99th pct':>10s} {'max':>10s} {'tol':>7s} {'within':>8s}")
    for k, (t, kind) in tol.items():
        d = np.abs(nat[k][both] - ref[k][both])
        if kind == "rel":
            with np.errstate(invalid="ignore", divide="ignore"):
                d = np.where(ref[k][both] != 0, d / np.abs(ref[k][both]), d)
        if d.size == 0:
            continue
        within = np.mean(d <= t) * both.sum() / max(g_ok.sum(), 1)
        print(f"   {k + (' (rel)' if kind == 'rel' else ''):9s} {np.median(d):10.2e} "
              f"{np.percentile(d, 99):10.2e} {d.max():10.2e} {t:7.0e} {100 * within:7.2f}%")
    r2 = ref["R2"][g_ok]
    if r2.size:
        print(f"   R2 range (galsim) {np.min(r2):.3f} .. {np.max(r2):.3f}; "
              f"|e| up to {np.max(np.hypot(ref['e1'][g_ok], ref['e2'][g_ok])):.3f}")


def accuracy(n_images, seed, n_kernel):
    import galsim

    from shera_dask.measurement import measure_arrays

    rng = np.random.default_rng(seed)
    report(*compare(sersic_sample(rng, n_images, galsim), measure_arrays), "GalSim Sersic sample")
    for fwhm, scale in ((1.2, 0.396), (0.5, 0.15)):
        groups = kernel_sample(n_kernel, fwhm, scale)
        if groups:
            report(*compare(groups, measure_arrays),
                   f"kernel outputs ({len(groups)} bundled galaxies, Moffat FWHM {fwhm}\", {scale}\"/px)")


def main(argv=None):
    import galsim

    from shera_dask.measurement import measure_arrays

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5, help="timings per stack (best of)")
    parser.add_argument("--seed", type=int, default=2024)
    parser.add_argument("--accuracy", type=int, default=0, metavar="N",
                        help="compare the numbers on N Sersic images (+ kernel outputs) instead")
    parser.add_argument("--kernel-galaxies", type=int, default=12)
    parser.add_argument("--estimators-only", action="store_true",
                        help="only the per-estimator table through measure()")
    args = parser.parse_args(argv)
    if args.accuracy:
        accuracy(args.accuracy, args.seed, args.kernel_galaxies)
        return
    rng = np.random.default_rng(args.seed)
    estimator_speed(rng, args.repeat, galsim)
    if args.estimators_only:
        return

    print(f"{'images':>6} {'size':>4} {'noise':>6} {'native ms/img':>14} {'galsim ms/img':>14} {'ratio':>6}")
    ratios = []
    for n_images in (28, 56):
        for size in (24, 32, 48, 64):
            stack, psf_image = make_stack(rng, n_images, size, galsim)
            sigma = stack.max() / 30.0
            noisy = stack + rng.normal(0.0, sigma, stack.shape)
            for label, data in (("none", stack), ("S/N~", noisy)):
                measure_arrays(data[:2], psf_image)          # warm-up
                tn, tg = np.inf, np.inf
                for _ in range(args.repeat):          # interleaved, best of
                    tn = min(tn, time_native(data, psf_image, measure_arrays))
                    tg = min(tg, time_galsim(data, psf_image, galsim))
                ratio = tg / tn
                ratios.append(ratio)
                print(f"{n_images:6d} {size:4d} {label:>6} {1e3 * tn / n_images:14.3f} "
                      f"{1e3 * tg / n_images:14.3f} {ratio:6.2f}")
    print(f"median ratio galsim/native: {np.median(ratios):.2f} (min {np.min(ratios):.2f}, "
          f"max {np.max(ratios):.2f}); target >= 3")

    # The workflow's batches: 56 variants of a galaxy on the target grid (25-45 px).
    print("\nworkflow-like batches, 56 images:")
    print(f"{'images':>6} {'size':>4} {'noise':>6} {'native ms/img':>14} {'galsim ms/img':>14} {'ratio':>6}")
    per_image = []
    for size in (25, 29, 33, 37, 41, 45):
        stack, psf_image = make_stack(rng, 56, size, galsim)
        noisy = stack + rng.normal(0.0, stack.max() / 30.0, stack.shape)
        for label, data in (("none", stack), ("S/N~", noisy)):
            measure_arrays(data[:2], psf_image)
            tn, tg = np.inf, np.inf
            for _ in range(args.repeat):
                tn = min(tn, time_native(data, psf_image, measure_arrays))
                tg = min(tg, time_galsim(data, psf_image, galsim))
            per_image.append(tn / 56)
            print(f"{56:6d} {size:4d} {label:>6} {1e3 * tn / 56:14.3f} {1e3 * tg / 56:14.3f} {tg / tn:6.2f}")
    print(f"native per image, 56 images of 25-45 px: median {1e3 * np.median(per_image):.3f} ms "
          f"(max {1e3 * np.max(per_image):.3f} ms)")


if __name__ == "__main__":
    main()
