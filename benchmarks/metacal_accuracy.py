"""Accuracy of metacal_images: the threshold study, the chosen thresholds, GalSim's recipe, the grid margin.

1. Fixed pseudo-deconvolution thresholds c (the reconvolution PSF of "dilate", step 0.01, with
   and without its cut W, i.e. with the kernel's filter alone as in SHERA) on
   the analytic case of tests/test_metacal.py (41 x 41, Gaussian galaxy of covariance
   [[5, 1.2], [1.2, 3]] px^2, Gaussian effective PSF of sigma 1.5 and 2 px): the largest
   pixel error against the closed form / peak, the kernel's band-limit bound and noise gain;
   then the bound and the gain for 41 x 41 stamps of the package's analytic targets, which
   are not band-limited (Kolmogorov, Moffat with the pixel).
2. The threshold metacal_operation chooses for each PSF (the ladder), dilate and gauss.
3. GalSim's recipe (ngmix's) against the closed form, beside this package's: pixels, the
   adaptive-moment distortion and the response R11 (GalSim's hsm on all).
4. The kernel's grid margin: e and R of exponential galaxies (half-light radius 1-4 px) through
   a Kolmogorov 0.8"/0.2" stamp, against a margin of 10 FWHM.
5. Adaptive moments against fixed round Gaussian weights (sigma 1.5-6 px, at the stamp centre)
   as the metacal estimator's e: sigma(e1) / <R11> over 300 noise realisations at S/N 20 (with
   fixnoise), elliptical Gaussian galaxies of three sizes through the default 0.7"/0.2" target.

Run:  python benchmarks/metacal_accuracy.py
"""

import os
import sys

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

from analytic import gaussian_stamp  # noqa: E402

from shera_dask import kernel, metacal  # noqa: E402
from shera_dask.psf import KolmogorovPSF, MoffatPSF  # noqa: E402

STEP = 0.01
COV = np.array([[5.0, 1.2], [1.2, 3.0]])
N = 41


def shear_map(g1, g2):
    norm = 1.0 / np.sqrt(1.0 - g1 * g1 - g2 * g2)
    return norm * np.array([[1.0 + g1, g2], [g2, 1.0 - g1]])


def truth(sp, dilation=1.0 + 2.0 * STEP):
    return np.array([gaussian_stamp(N, 1.0, shear_map(*g) @ COV @ shear_map(*g).T + (dilation * sp) ** 2 * np.eye(2),
                                    1000.0) for g in metacal.metacal_shears(STEP)])


def fixed_threshold(image, psf, threshold, cut=True):
    """The kernel's five images at a fixed threshold; ``cut`` False: the reconvolution PSF without the cut W
    (only the kernel's own filter, as SHERA)."""
    s = 1.0 + 2.0 * STEP
    target = metacal.ReconvolutionPSF(psf, s, 0.0, metacal.band_edge(STEP), psf, STEP, threshold if cut else 0.0,
                                      "dilate")
    rec = kernel.reconvolve(image, psf, target, metacal._jacobians(STEP), pixel_scale=1.0, size=N,
                            threshold=threshold, wrap_margin=metacal.METACAL_WRAP_MARGIN)
    return rec


def main():
    thresholds = (0.5, 1e-2, 1e-3, 1e-4, 1e-6, 1e-8)
    print("1. fixed thresholds c, dilate, step 0.01, 41 x 41 (error: largest |image - closed form| / peak)")
    for sp in (1.5, 2.0):
        image = gaussian_stamp(N, 1.0, COV + sp ** 2 * np.eye(2), 1000.0)
        psf = gaussian_stamp(N, 1.0, sp ** 2 * np.eye(2))
        psf /= psf.sum()
        tr = truth(sp)
        for c in thresholds:
            row = []
            for cut in (False, True):
                rec = fixed_threshold(image, psf, c, cut)
                err = np.abs(rec.images - tr).max() / tr.max()
                row.append(f"error {err:.2g}, bound {rec.band_limit_excess.max():.2g}, gain {rec.noise_gain.max():.6f}")
            print(f"   Gaussian PSF sigma {sp} px, c = {c:7g}: kernel filter only: {row[0]} | with the cut W: {row[1]}")
    stamps_ = {"Kolmogorov 0.7\"/0.2\"": KolmogorovPSF(0.7, 0.2), "Kolmogorov 0.6\"/0.2\"": KolmogorovPSF(0.6, 0.2),
               "Kolmogorov 0.9\"/0.263\"": KolmogorovPSF(0.9, 0.263), "Moffat 0.7\"/0.2\" beta 3.5": MoffatPSF(0.7, 0.2),
               "Kolmogorov 1.0\"/0.396\"": KolmogorovPSF(1.0, 0.396)}
    for name, target in stamps_.items():
        psf = target.image(N)
        psf /= psf.sum()
        row = []
        for c in thresholds:
            rec = fixed_threshold(psf * 1000.0, psf, c)
            bare = fixed_threshold(psf * 1000.0, psf, c, cut=False)
            row.append(f"{c:g}: gain {rec.noise_gain.max():.3f} ({bare.noise_gain.max():.3f}, "
                       f"B {bare.band_limit_excess.max():.0e} without W)")
        print(f"   {name:28s} " + " | ".join(row))

    print("2. the thresholds chosen (THRESHOLD_LADDER), with the kernel's checks at them")
    gauss2 = gaussian_stamp(N, 1.0, 4.0 * np.eye(2))
    for name, psf in [("Gaussian sigma 2 px", gauss2 / gauss2.sum())] + [
            (k, v.image(N) / v.image(N).sum()) for k, v in stamps_.items()]:
        for kind in ("dilate", "gauss"):
            op = metacal.metacal_operation(psf, STEP, kind)
            extra = f", sigma {op.target.sigma:.3f} px" if kind == "gauss" else ""
            print(f"   {name:28s} {kind:6s}: c = {op.threshold:g}, noise gain {op.noise_gain:.7f}, "
                  f"bound {op.band_limit_excess:.1g}, passed {op.passed}{extra}")

    import galsim

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
    from test_metacal import galsim_recipe

    print("3. GalSim's recipe (ngmix's) and this package against the closed form (sigma_PSF 2 px)")
    image = gaussian_stamp(N, 1.0, COV + 4.0 * np.eye(2), 1000.0)
    psf = gauss2 / gauss2.sum()
    tr = dict(zip(metacal.METACAL_TYPES, truth(2.0)))
    ours = metacal.metacal_images(image, psf)
    theirs = galsim_recipe(image, psf)

    def shapes(images):
        out = []
        for k in metacal.METACAL_TYPES:
            m = galsim.hsm.FindAdaptiveMom(galsim.Image(np.ascontiguousarray(images[k])))
            out.append((m.observed_shape.e1, m.observed_shape.e2))
        return np.array(out)

    et = shapes(tr)
    for label, imgs in (("shera-dask", ours), ("GalSim recipe", theirs)):
        err = max(np.abs(imgs[k] - tr[k]).max() / tr[k].max() for k in tr)
        e = shapes(imgs)
        r11 = (e[1, 0] - e[2, 0]) / (2 * STEP)
        print(f"   {label:14s}: pixels {err:.2g} of the peak, |de| {np.abs(e - et).max():.2g}, "
              f"dR11 {r11 - (et[1, 0] - et[2, 0]) / (2 * STEP):+.2g}")
    diff = max(np.abs(ours[k] - theirs[k]).max() / tr[k].max() for k in tr)
    print(f"   shera-dask - GalSim recipe: {diff:.2g} of the peak")

    print("4. the grid margin (FWHM of the reconvolution PSF), against 10 FWHM")
    from scipy.signal import fftconvolve

    from shera_dask.measurement.hsm import adaptive_moment_arrays

    kpsf = KolmogorovPSF(0.8, 0.2).image(N)
    kpsf /= kpsf.sum()
    op = metacal.metacal_operation(kpsf, STEP, "dilate")

    def e_and_r(img, margin):
        rec = kernel.reconvolve(img, kpsf, op.target, metacal._jacobians(STEP), pixel_scale=1.0, size=N,
                                threshold=op.threshold, wrap_margin=margin)
        mom = adaptive_moment_arrays(rec.images, np.full(5, 20.0), np.full(5, 20.0))
        e = np.stack([mom["e1"], mom["e2"]], 1)
        return e[0], np.array([e[1] - e[2], e[3] - e[4]]) / (2 * STEP)

    for hlr in (1.0, 2.0, 3.0, 4.0):
        gal = galsim.Exponential(half_light_radius=hlr).shear(g1=0.2, g2=0.1)
        img = fftconvolve(gal.drawImage(nx=N, ny=N, scale=1.0, method="no_pixel").array, kpsf, mode="same")
        e0, r0 = e_and_r(img, 10.0)
        row = []
        for margin in (None, 0.5, 1.0, 3.0):
            e, r = e_and_r(img, margin)
            row.append(f"{margin}: |de| {np.abs(e - e0).max():.1e} |dR| {np.abs(r - r0).max():.1e}")
        print(f"   hlr {hlr} px: " + " | ".join(row))


    print("5. adaptive moments vs fixed weights: sigma(e1) / <R11> at S/N 20 (300 realisations, fixnoise)")
    psf = KolmogorovPSF(0.7, 0.2).image(N)
    psf /= psf.sum()
    op = metacal.metacal_operation(psf, STEP, "dilate")
    yy, xx = np.mgrid[:N, :N] - N // 2

    def fixed_e(ims, sw):
        w = np.exp(-0.5 * (xx * xx + yy * yy) / sw ** 2)
        f = (ims * w).sum((-2, -1))
        qxx, qyy, qxy = ((ims * w * a).sum((-2, -1)) / f for a in (xx * xx, yy * yy, xx * yy))
        return np.stack([(qxx - qyy) / (qxx + qyy), 2 * qxy / (qxx + qyy)], -1)

    rng = np.random.default_rng(2)
    for size in (1.0, 2.0, 4.0):
        img = fftconvolve(gaussian_stamp(N, 1.0, np.array([[1.3, 0.3], [0.3, 0.8]]) * size ** 2, 1000.0), psf,
                          mode="same")
        sig = adaptive_moment_arrays(img[None], np.full(1, 20.0), np.full(1, 20.0))["sigma"][0]
        var = (1000.0 / (20.0 * sig)) ** 2 / (4 * np.pi)
        mc = np.array([op.images(img + rng.standard_normal((N, N)) * np.sqrt(var))
                       + np.rot90(op.images(np.rot90(rng.standard_normal((N, N)) * np.sqrt(var))), k=-1, axes=(-2, -1))
                       for _ in range(300)])
        row = []
        for sw in ("adaptive", 1.5, 2.5, 4.0, 6.0):
            if sw == "adaptive":
                mm = adaptive_moment_arrays(mc.reshape(-1, N, N), np.full(mc.shape[0] * 5, 20.0),
                                            np.full(mc.shape[0] * 5, 20.0))
                e = np.stack([mm["e1"], mm["e2"]], -1).reshape(-1, 5, 2)
                ok = (mm["flag"].reshape(-1, 5) == 0).all(axis=1)
            else:
                e = fixed_e(mc, sw)
                ok = np.isfinite(e).all(axis=(1, 2))
            r11 = (e[ok, 1, 0] - e[ok, 2, 0]) / (2 * STEP)
            row.append(f"{sw}: {e[ok, 0, 0].std() / r11.mean():.3f} (<R11> {r11.mean():.2f})")
        print(f"   galaxy sigma ~{size * 1.0:.0f} px: " + " | ".join(row))


if __name__ == "__main__":
    main()
