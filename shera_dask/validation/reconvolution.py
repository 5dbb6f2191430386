"""Sections 8.1 (second test), 8.2.3 and 8.3: tests of the reconvolved (final) images.

:func:`rotation_test` rotates the final images by random angles, :func:`original_vs_rotated` compares
original and 90-degree rotated shapes before and after PSF correction, and
:func:`pseudo_deconvolution_comparison` compares simulations with and without pseudo-deconvolution.
"""

from __future__ import annotations

import numpy as np

from .. import kernel, stamps
from ..errors import InputError
from ..measurement.api import measure_arrays
from .galaxies import RoundKolmogorovPSF, sdss_psf, usable_galaxies
from .shapes import adaptive_shape

__all__ = ["original_vs_rotated", "pseudo_deconvolution_comparison", "rotation_test"]


def rotation_test(catalog="bundled", *, target=None, seed=0, max_galaxies=None, pad=10):
    """Section 8.1, second test: final images rotated by a random angle.

    Parameters
    ----------
    target : TargetPSF, optional
        Default :class:`RoundKolmogorovPSF` (FWHM 1.4", 0.396"/pixel).
    pad : int
        Extra target pixels on the paper's stamp size (keeps the rotated
        galaxy's wings on the stamp).

    Returns
    -------
    dict
        Per galaxy ``ident, theta`` (deg), ``de1, de2`` (measured minus
        ``e exp(2 i theta)``), ``darea`` (relative); summary ``median_de1``,
        ``median_de2``, ``median_darea``, ``max_abs_de``, ``abs68_de``, ``n``.
    """
    target = RoundKolmogorovPSF(1.4, 0.396) if target is None else target
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 81]))
    ids, th, de, da = [], [], [], []
    for ident, img, psf, scale in usable_galaxies(catalog, max_galaxies):
        theta = float(rng.uniform(0.0, 180.0))
        size = stamps.stamp_size(stamps.half_light_radius(img), target.fwhm, scale, target.scale) + pad
        jac = kernel.jacobians([(0.0, 0.0)], [0.0, theta])
        res = kernel.reconvolve(img, psf, target, jac, pixel_scale=scale, size=size, band_limit_tol=np.inf)
        e, area, ok = adaptive_shape(res.images[0])
        if not ok.all():
            continue
        d = e[1] - e[0] * np.exp(2j * np.deg2rad(theta))
        ids.append(ident)
        th.append(theta)
        de.append(d)
        da.append(area[1] / area[0] - 1.0)
    if not ids:
        raise InputError("rotation_test: no galaxy could be measured")
    de = np.array(de)
    out = {"ident": np.array(ids), "theta": np.array(th), "de1": de.real, "de2": de.imag,
           "darea": np.array(da), "n": len(ids), "target": type(target).__name__}
    out["median_de1"] = float(np.median(de.real))
    out["median_de2"] = float(np.median(de.imag))
    out["median_darea"] = float(np.median(out["darea"]))
    out["max_abs_de"] = float(np.max(np.abs(de)))
    out["abs68_de"] = float(np.percentile(np.abs(de), 68))
    return out


def _simulate_measure(catalog, target, *, pseudo_deconvolve=True, max_galaxies=None, rotations=(0.0, 90.0)):
    """Noiseless zero-shear images at the given rotations, measured with re-Gaussianization."""
    rows = []
    jac = kernel.jacobians([(0.0, 0.0)], rotations)
    psf_cache = {}
    for ident, img, psf, scale in usable_galaxies(catalog, max_galaxies):
        size = stamps.stamp_size(stamps.half_light_radius(img), target.fwhm, scale, target.scale)
        res = kernel.reconvolve(img, psf, target, jac, pixel_scale=scale, size=size,
                                pseudo_deconvolve=pseudo_deconvolve, band_limit_tol=np.inf)
        if size not in psf_cache:
            psf_cache[size] = target.image(size)
        m = measure_arrays(res.images[0], psf_cache[size])
        rows.append((ident, m))
    keys = ("e1", "e2", "e1_corr", "e2_corr", "R2", "flag")
    out = {k: np.array([m[k] for _, m in rows]) for k in keys}
    out["ident"] = np.array([i for i, _ in rows])
    return out


def original_vs_rotated(catalog="bundled", *, target=None, max_galaxies=None, r2_min=1.0 / 3.0):
    """Section 8.2.3: shapes of the original and 90-degree rotated images, before and after correction.

    Returns
    -------
    dict
        Per galaxy (R2 > r2_min in both, unflagged) ``e_orig, e_rot`` (complex,
        observed) and ``ec_orig, ec_rot`` (PSF-corrected); the target PSF's
        distortion ``psf_e``; summary ``offset_observed`` and
        ``offset_corrected`` (complex mean of ``(e_orig + e_rot) / 2``) with
        their standard errors, ``n``.
    """
    target = sdss_psf() if target is None else target
    m = _simulate_measure(catalog, target, max_galaxies=max_galaxies)
    good = (m["flag"] == 0).all(1) & (m["R2"] > r2_min).all(1)
    e = (m["e1"] + 1j * m["e2"])[good]
    ec = (m["e1_corr"] + 1j * m["e2_corr"])[good]
    pm = measure_arrays(target.image(51)[None], target.image(51))
    out = {"ident": m["ident"][good], "e_orig": e[:, 0], "e_rot": e[:, 1], "ec_orig": ec[:, 0],
           "ec_rot": ec[:, 1], "psf_e": complex(pm["e1"][0], pm["e2"][0]), "n": int(good.sum())}
    for name, arr in (("observed", e), ("corrected", ec)):
        s = 0.5 * (arr[:, 0] + arr[:, 1])
        out[f"offset_{name}"] = complex(np.mean(s)) if len(s) else complex(np.nan, np.nan)
        out[f"offset_{name}_err"] = (complex(np.std(s.real, ddof=1), np.std(s.imag, ddof=1)) / np.sqrt(len(s))
                                     if len(s) > 1 else complex(np.nan, np.nan))
    return out


def pseudo_deconvolution_comparison(catalog="bundled", *, target=None, max_galaxies=None, r2_min=1.0 / 3.0):
    """Section 8.3: SHERA vs shear-and-convolve (no pseudo-deconvolution) simulations.

    Returns
    -------
    dict
        Per galaxy (unflagged in both): ``e_pd, e_nopd`` (complex, PSF-corrected),
        ``R2_pd, R2_nopd``; summary ``e_rms_pd, e_rms_nopd`` (per component, over
        galaxies with R2_pd > r2_min), ``e1_slope`` (least squares through the
        origin of e1_nopd on e1_pd, same galaxies), ``r2_fit`` (slope,
        intercept of R2_nopd on R2_pd for R2_pd > 0.2) and
        ``r2_offset_at_limit`` (relative offset of that line at R2 = r2_min).
    """
    target = sdss_psf() if target is None else target
    a = _simulate_measure(catalog, target, max_galaxies=max_galaxies, rotations=(0.0,))
    b = _simulate_measure(catalog, target, max_galaxies=max_galaxies, rotations=(0.0,), pseudo_deconvolve=False)
    good = (a["flag"][:, 0] == 0) & (b["flag"][:, 0] == 0)
    e_pd = (a["e1_corr"] + 1j * a["e2_corr"])[good, 0]
    e_no = (b["e1_corr"] + 1j * b["e2_corr"])[good, 0]
    r_pd, r_no = a["R2"][good, 0], b["R2"][good, 0]
    out = {"ident": a["ident"][good], "e_pd": e_pd, "e_nopd": e_no, "R2_pd": r_pd, "R2_nopd": r_no,
           "n": int(good.sum())}
    res = r_pd > r2_min
    out["n_resolved"] = int(res.sum())
    out["e_rms_pd"] = float(np.sqrt(0.5 * np.mean(np.abs(e_pd[res]) ** 2))) if res.any() else np.nan
    out["e_rms_nopd"] = float(np.sqrt(0.5 * np.mean(np.abs(e_no[res]) ** 2))) if res.any() else np.nan
    x, y = e_pd[res].real, e_no[res].real
    out["e1_slope"] = float(np.sum(x * y) / np.sum(x * x)) if res.any() else np.nan
    fit = r_pd > 0.2
    if fit.sum() >= 2:
        slope, icpt = np.polyfit(r_pd[fit], r_no[fit], 1)
        out["r2_fit"] = (float(slope), float(icpt))
        out["r2_offset_at_limit"] = float((slope * r2_min + icpt) / r2_min - 1.0)
    else:
        out["r2_fit"] = (np.nan, np.nan)
        out["r2_offset_at_limit"] = np.nan
    return out
