"""The HSM family of shape estimators on image stacks: REGAUSS, KSB, BJ and LINEAR.

A vectorised re-implementation of ``galsim.hsm.FindAdaptiveMom`` and
``galsim.hsm.EstimateShear(shear_est=...)`` with their default settings
(Hirata & Seljak 2003; Bernstein & Jarvis 2002; Kaiser, Squires & Broadhurst
1995), plus the GalSim reference backend (``method="galsim"``).

Every estimator starts as HSM does: the galaxy's adaptive moments from a
round weight of sigma 5 px at the centroid guess (default the stamp's true
centre) and the PSF's from sigma 3 px at the PSF stamp's centre.  Then

* ``regauss``: the galaxy again from a round weight of its size, the
  re-Gaussianized image ``I' = I + G_f * (G_P - P)`` measured from the
  galaxy's moments, and the Bernstein & Jarvis correction with zero PSF
  kurtosis (:mod:`.regauss`);
* ``bj`` / ``linear``: the galaxy again from a round weight of its size and
  the Bernstein & Jarvis (``bj``) or Hirata & Seljak linear (``linear``)
  correction with both kurtoses (:mod:`.corrections`);
* ``ksb``: the circular adaptive weight of the galaxy (from its adaptive
  centroid and size) and of the PSF, the shapelet moments to fourth order of
  both under the galaxy's weight, and KSB's shear estimate.

``e1_corr, e2_corr`` are distortions (``regauss``, ``bj``, ``linear``);
KSB reports shears ``g1_corr, g2_corr``.  ``R2`` is HSM's resolution factor
(``1 - T_PSF / T_gal`` of the adaptive moments, for KSB ``1 - sigma_PSF^2 /
sigma_gal^2`` of the circular weights).  ``sigma_e`` is the per-component
error of the estimate beside it for white sky noise: with ``s = sqrt(4 pi
sky_variance) sigma / (R2 F)`` (``sigma, F`` of the last galaxy measurement:
the re-Gaussianized image's size and Gaussian-quartic flux for REGAUSS, the
second adaptive pass's for BJ/LINEAR, the circular weight's for KSB), which is
GalSim's ``corrected_shape_err``, a shear error (paper section 9.3: sigma_gamma
= sigma_e / 2 = sqrt(4 pi n) sigma_sky / f_w), ``sigma_e = 2 s`` for the
distortion estimators REGAUSS, BJ and LINEAR and ``sigma_e = s`` for KSB's shear.

Failures never raise: each image gets a bit field ``flag`` (:data:`FLAGS`)
and NaN in the quantities it could not measure.  Adaptive-moment failures set
everything to NaN; a failure of the PSF correction keeps the adaptive moments
(``flux, x0, y0, Mxx, Myy, Mxy, sigma, e1, e2, snr``).
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError
from ..variables import estimate_keys
from .adaptive import GUESS_SIGMA, GUESS_SIGMA_PSF, adaptive_moments
from .corrections import bj_correction, ksb_shear, linear_correction
from .flags import FLAGS
from .regauss import nonzero_bounds, regaussianized
from .shapelets import KSB_ORDER, circular_moments, shapelet_moments

__all__ = ["HSM_ESTIMATORS", "HSM_KINDS", "MOMENT_KEYS", "result_keys", "measure_hsm"]

#: The built-in estimators and what their corrected estimate is.
HSM_KINDS = {"regauss": "distortion", "ksb": "shear", "bj": "distortion", "linear": "distortion"}
HSM_ESTIMATORS = tuple(HSM_KINDS)
#: The adaptive-moment quantities every HSM estimator reports.
MOMENT_KEYS = ("flux", "x0", "y0", "Mxx", "Myy", "Mxy", "sigma", "e1", "e2")


def corrected_keys(estimator):
    """Names of the corrected estimate of HSM estimator ``estimator``: those of its kind
    (:func:`shera_dask.variables.estimate_keys`; KSB's are shears, ``g1_corr, g2_corr``)."""
    return estimate_keys(HSM_KINDS.get(estimator, "distortion"))


def result_keys(estimator):
    """Output variables of an HSM estimator, in order."""
    return MOMENT_KEYS + corrected_keys(estimator) + ("R2", "sigma_e", "snr", "flag")


# Repeat the galaxy's adaptive moments inside REGAUSS from a round weight, as HSM
# does.  Usually the same fixed point as the first pass, but not always on noisy
# images (where it decides whether HSM reports R2 <= 0), so it is kept.
_REPEAT_GALAXY_PASS = True
# Which adaptive-moment passes use the accelerated update (the others follow HSM's
# bounded steps exactly).  The iteration on the re-Gaussianized image never is: at
# low resolution e_corr (through rho4 of the last evaluation) depends on where it
# stops.  Following HSM's path in the PSF and second galaxy pass as well
# (_ACCELERATE_PSF = _ACCELERATE_REGAUSS_GALAXY = False; speed within noise) brings e_corr
# to within 2e-6 of GalSim's everywhere (accelerated: up to 2.5e-5 on the Sersic
# sample and 6e-4 at R2 ~ 0.02).  Failures are HSM's either way: an accelerated pass
# is redone with HSM's steps where it fails or where HSM's convergence rate at its
# result is above adaptive._RATE_MAX (see adaptive_moments), i.e. where HSM's own
# iteration may not converge (low-S/N images flagged REGAUSS_FAILED, as GalSim does);
# on realistic galaxies the check costs ~3% of the measurement time.
_ACCELERATE_GALAXY = True
_ACCELERATE_PSF = True
_ACCELERATE_REGAUSS_GALAXY = True
_ACCELERATE_REGAUSS = False


def _empty_results(n, estimator):
    out = {k: np.full(n, np.nan) for k in result_keys(estimator)[:-1]}
    out["flag"] = np.zeros(n, dtype=np.uint32)
    return out


def _finish(out, sky):
    """Fill ``snr`` (shared by both backends) from flux, sigma and the sky variance."""
    with np.errstate(invalid="ignore", divide="ignore"):
        noise = out["sigma"] * np.sqrt(4.0 * np.pi * sky)
        out["snr"] = np.where(np.isfinite(out["flux"]), out["flux"] / noise, np.nan)
    return out


def measure_hsm(stack, psfs, psf_index, sky, x_guess, y_guess, *, estimator="regauss", method="native"):
    """One HSM estimator on a validated stack.

    Parameters
    ----------
    stack : ndarray (n, ny, nx)
        Images in counts.
    psfs : ndarray (m, py, px)
        Distinct PSF images; image ``i`` uses ``psfs[psf_index[i]]``.
    psf_index : int ndarray (n,)
    sky : ndarray (n,)
        Sky variance per pixel, counts^2.
    x_guess, y_guess : ndarray (n,)
        Centroid guesses, 0-based array coordinates.
    estimator : {"regauss", "ksb", "bj", "linear"}
    method : {"native", "galsim"}

    Returns
    -------
    dict of (n,) arrays, keys :func:`result_keys` ``(estimator)``.
    """
    if estimator not in HSM_KINDS:
        raise InputError(f"estimator must be one of {', '.join(HSM_ESTIMATORS)}; got {estimator!r}")
    if method == "native":
        return _measure_native(stack, psfs, psf_index, sky, x_guess, y_guess, estimator)
    if method == "galsim":
        return _measure_galsim(stack, psfs, psf_index, sky, x_guess, y_guess, estimator)
    raise InputError(f"method must be 'native' or 'galsim'; got {method!r}")


# --------------------------------------------------------------------------------------
# native backend
# --------------------------------------------------------------------------------------

def _usable_images(stack, flag):
    """``(work, bounds, ok)``: the stack with non-finite images zeroed, each image's non-zero
    bounding box, and which images can be measured; sets NAN_INPUT / NO_FLUX in ``flag``."""
    n = stack.shape[0]
    # A sum is finite exactly when all its terms are (barring overflow near 1e308).
    finite = np.isfinite(stack.sum(axis=(1, 2)))
    flag[~finite] |= FLAGS["NAN_INPUT"]
    work = np.where(finite[:, None, None], stack, 0.0) if not finite.all() else stack
    bounds = np.empty((n, 4), dtype=np.int64)
    nonzero_bounds(work, bounds)
    empty = finite & (bounds[:, 1] < 0)
    flag[finite & empty] |= FLAGS["NO_FLUX"]
    return work, bounds, finite & ~empty


def _moment_results(mom, ok, out):
    """Fill ``out``'s ``flux, x0, y0, Mxx, Myy, Mxy, sigma, e1, e2`` (NaN where not ``ok``) from adaptive moments."""
    with np.errstate(invalid="ignore"):
        mxx, mxy, myy = mom["Mxx"], mom["Mxy"], mom["Myy"]
        t = mxx + myy
        sel = {"flux": 2.0 * mom["A"], "x0": mom["x0"], "y0": mom["y0"], "Mxx": mxx, "Myy": myy,
               "Mxy": mxy, "sigma": (mxx * myy - mxy * mxy) ** 0.25, "e1": (mxx - myy) / t,
               "e2": 2.0 * mxy / t}
    for k, v in sel.items():
        out[k] = np.where(ok, v, np.nan)


def _galaxy_pass(work, x_guess, y_guess, ok, want_rho4):
    """HSM's first adaptive-moment pass: a round weight of sigma ``GUESS_SIGMA`` px at the centroid guess."""
    n = work.shape[0]
    g2 = GUESS_SIGMA ** 2
    return adaptive_moments(work, x_guess, y_guess, np.full(n, g2), np.zeros(n), np.full(n, g2),
                            active=ok, want_rho4=want_rho4, accelerate=_ACCELERATE_GALAXY)


def adaptive_moment_arrays(stack, x_guess, y_guess):
    """Adaptive moments alone, without any PSF correction: exactly those of :func:`measure_hsm`.

    Parameters
    ----------
    stack : ndarray (n, ny, nx)
        Images in counts.
    x_guess, y_guess : ndarray (n,)
        Centroid guesses, 0-based array coordinates.

    Returns
    -------
    dict of (n,) arrays
        ``flux, x0, y0, Mxx, Myy, Mxy, sigma, e1, e2`` (float64, NaN where the moments
        fail) and ``flag`` (uint32: NAN_INPUT, NO_FLUX or the moments' failure bits),
        bit-identical to the same keys of :func:`measure_hsm` (whose first pass this is).
    """
    n = stack.shape[0]
    out = {k: np.full(n, np.nan) for k in ("flux", "x0", "y0", "Mxx", "Myy", "Mxy", "sigma", "e1", "e2")}
    out["flag"] = flag = np.zeros(n, dtype=np.uint32)
    if n == 0:
        return out
    work, _, ok = _usable_images(np.ascontiguousarray(stack, dtype=np.float64), flag)
    mom = _galaxy_pass(work, x_guess, y_guess, ok, want_rho4=False)
    st = np.where(ok, mom["status"], 0)
    flag |= st.astype(np.uint32)
    _moment_results(mom, ok & (st == 0), out)
    return out


def _measure_native(stack, psfs, psf_index, sky, x_guess, y_guess, estimator):
    n, ny, nx = stack.shape
    out = _empty_results(n, estimator)
    flag = out["flag"]
    if n == 0:
        return out

    stack = np.ascontiguousarray(stack, dtype=np.float64)
    work, bounds, ok = _usable_images(stack, flag)

    # PSFs: check each distinct one.
    m, py, px = psfs.shape
    psf_good = np.isfinite(psfs).all(axis=(1, 2))
    psf_flux = np.where(psf_good, np.where(psf_good[:, None, None], psfs, 0.0).sum(axis=(1, 2)), np.nan)
    psf_good &= psf_flux > 0
    bad_psf = ~psf_good[psf_index]
    flag[bad_psf] |= FLAGS["BAD_PSF"]
    psf_work = np.where(psf_good[:, None, None], psfs, 0.0)
    used = np.zeros(m, dtype=bool)
    used[psf_index[ok & ~bad_psf]] = True

    # Adaptive moments of the galaxies from a round weight of sigma 5 px at the
    # centroid guess, and of the PSFs from sigma 3 px at their stamp centre (HSM's defaults).
    xc, yc = 0.5 * (nx - 1), 0.5 * (ny - 1)
    gp2 = GUESS_SIGMA_PSF ** 2
    psf_start = (np.full(m, 0.5 * (px - 1)), np.full(m, 0.5 * (py - 1)), np.full(m, gp2),
                 np.zeros(m), np.full(m, gp2))
    want_rho4 = estimator == "regauss" and not _REPEAT_GALAXY_PASS
    # BJ and LINEAR use rho4 of the PSF's and of the second galaxy pass's last evaluation
    # directly (LINEAR amplifies it): those passes follow HSM's path (e_corr within 1e-7
    # of GalSim's instead of 9e-5 for LINEAR when accelerated).
    kurtosis = estimator in ("bj", "linear")
    mom = _galaxy_pass(work, x_guess, y_guess, ok, want_rho4)
    pm = adaptive_moments(psf_work, *psf_start, active=psf_good & used, want_rho4=kurtosis,
                          accelerate=_ACCELERATE_PSF and not kurtosis)
    st = np.where(ok, mom["status"], 0)
    flag |= st.astype(np.uint32)
    ok &= st == 0
    _moment_results(mom, ok, out)

    psf_ok = pm["status"] == 0
    failed_psf = ~psf_ok[psf_index] & ~bad_psf
    flag[ok & failed_psf] |= FLAGS["PSF_MOMENTS_FAILED"]
    corr = ok & psf_ok[psf_index] & ~bad_psf
    if not corr.any():
        return _finish(out, sky)
    if estimator == "ksb":
        return _finish(_ksb(out, work, psf_work, psf_index, sky, mom, pm, corr), sky)

    # REGAUSS, BJ and LINEAR measure the galaxy again from a round weight of the measured
    # size at the measured centroid.
    fail_bit = FLAGS["REGAUSS_FAILED"] if estimator == "regauss" else FLAGS["CORRECTION_FAILED"]
    if _REPEAT_GALAXY_PASS or estimator != "regauss":
        sig2 = np.where(corr, out["sigma"] ** 2, 1.0)
        gal = adaptive_moments(work, np.where(corr, mom["x0"], xc), np.where(corr, mom["y0"], yc),
                               sig2, np.zeros(n), sig2, want_rho4=True, active=corr,
                               accelerate=_ACCELERATE_REGAUSS_GALAXY and not kurtosis)
        bad = corr & (gal["status"] != 0)
        flag[bad] |= fail_bit
        corr &= ~bad
        if not corr.any():
            return _finish(out, sky)
    else:
        gal = mom
    idx = np.flatnonzero(corr)
    if estimator == "regauss":
        e1c, e2c, r2, sig_e, good = _regauss(work, bounds, psf_work, psf_flux, psf_index, sky, gal, pm, idx)
    else:
        j = psf_index[idx]
        gxx, gxy, gyy = gal["Mxx"][idx], gal["Mxy"][idx], gal["Myy"][idx]
        pxx, pxy, pyy = pm["Mxx"][j], pm["Mxy"][j], pm["Myy"][j]
        with np.errstate(invalid="ignore", divide="ignore"):
            tg, tp = gxx + gyy, pxx + pyy
            correction = bj_correction if estimator == "bj" else linear_correction
            e1c, e2c = correction(tp / tg, (pxx - pyy) / tp, 2.0 * pxy / tp, 0.5 * pm["rho4"][j] - 1.0,
                                  (gxx - gyy) / tg, 2.0 * gxy / tg, 0.5 * gal["rho4"][idx] - 1.0)
            r2 = 1.0 - tp / tg
            sig = (gxx * gyy - gxy * gxy) ** 0.25
            # a distortion's error: twice GalSim's corrected_shape_err (a shear's, section 9.3)
            sig_e = 2.0 * np.sqrt(4.0 * np.pi * sky[idx]) * sig / (r2 * 2.0 * gal["A"][idx])
        good = np.ones(idx.size, dtype=bool)
    good &= np.isfinite(e1c) & np.isfinite(e2c)
    small = good & ~(r2 > 0)
    f = np.zeros(idx.size, dtype=np.uint32)
    f[~good] = fail_bit
    f[small] = FLAGS["SMALLER_THAN_PSF"]
    flag[idx] |= f
    fine = f == 0
    k1, k2 = corrected_keys(estimator)
    for k, v in ((k1, e1c), (k2, e2c), ("R2", r2), ("sigma_e", sig_e)):
        out[k][idx] = np.where(fine, v, np.nan)
    return _finish(out, sky)


def _regauss(work, bounds, psf_work, psf_flux, psf_index, sky, gal, pm, idx):
    """Re-Gaussianization of the images ``idx``: ``(e1_corr, e2_corr, R2, sigma_e, measured)``."""
    names = ("x0", "y0", "Mxx", "Mxy", "Myy")
    galsub = np.stack([gal[k][idx] for k in names] + [gal["rho4"][idx] * gal["A"][idx]], axis=1)
    # Only the distinct PSFs that are used go into the residual computation.
    if psf_work.shape[0] == 1:
        uniq, inv = np.zeros(1, dtype=np.int64), np.zeros(idx.size, dtype=np.int64)
    else:
        uniq, inv = np.unique(psf_index[idx], return_inverse=True)
        inv = inv.reshape(-1)
    psfd = np.stack([pm[k][uniq] for k in names] + [psf_flux[uniq]], axis=1)
    prime = regaussianized(work[idx], bounds[idx], psf_work[uniq], inv, galsub, psfd)

    rg = adaptive_moments(prime, *galsub[:, :5].T, want_rho4=True, accelerate=_ACCELERATE_REGAUSS)
    with np.errstate(invalid="ignore", divide="ignore"):
        gxx, gxy, gyy = rg["Mxx"], rg["Mxy"], rg["Myy"]
        good = (rg["status"] == 0) & (gxx > 0) & (gyy > 0) & (gxx * gyy > gxy * gxy)
        tg = gxx + gyy
        pxx, pxy, pyy = psfd[inv, 2], psfd[inv, 3], psfd[inv, 4]
        tp = pxx + pyy
        e1c, e2c = bj_correction(tp / tg, (pxx - pyy) / tp, 2.0 * pxy / tp, 0.0,
                                 (gxx - gyy) / tg, 2.0 * gxy / tg, 0.5 * rg["rho4"] - 1.0)
        r2 = 1.0 - tp / tg
        sig_prime = (gxx * gyy - gxy * gxy) ** 0.25
        # a distortion's error: twice GalSim's corrected_shape_err (a shear's, section 9.3)
        sig_e = 2.0 * np.sqrt(4.0 * np.pi * sky[idx]) * sig_prime / (r2 * galsub[:, 5])
    return e1c, e2c, r2, sig_e, good


def _ksb(out, work, psf_work, psf_index, sky, mom, pm, corr):
    """KSB on the images ``corr``: circular adaptive weights, fourth-order shapelet moments,
    KSB's shear; fills ``g1_corr, g2_corr, R2, sigma_e`` and flags in ``out``."""
    flag = out["flag"]
    # The PSF's circular weight starts from its elliptical adaptive centroid and size.
    uniq = np.unique(psf_index[corr])
    psig = np.full(psf_work.shape[0], np.nan)
    with np.errstate(invalid="ignore"):
        psig[uniq] = (pm["Mxx"][uniq] * pm["Myy"][uniq] - pm["Mxy"][uniq] ** 2) ** 0.25
    active = np.zeros(psf_work.shape[0], dtype=bool)
    active[uniq] = True
    pc = circular_moments(psf_work, pm["x0"], pm["y0"], psig, order=2, active=active)
    gc = circular_moments(work, np.where(corr, mom["x0"], 0.0), np.where(corr, mom["y0"], 0.0),
                          np.where(corr, out["sigma"], 1.0), order=KSB_ORDER, active=corr)
    good = corr & (gc["status"] == 0) & (pc["status"][psf_index] == 0)
    flag[corr & ~good] |= FLAGS["CORRECTION_FAILED"]
    idx = np.flatnonzero(good)
    if idx.size == 0:
        return out
    j = psf_index[idx]
    sg = gc["sigma"][idx]
    # the PSF's moments under the galaxy's weight, at the PSF's own centre
    pmom = shapelet_moments(psf_work[j], pc["x0"][j], pc["y0"][j], sg, KSB_ORDER)
    gmom = gc["moments"][idx]
    with np.errstate(invalid="ignore", divide="ignore"):
        g1, g2 = ksb_shear(gmom, pmom)
        r2 = 1.0 - pc["sigma"][j] ** 2 / sg ** 2
        flux = math.sqrt(4.0 * math.pi) * sg * gmom[:, 0, 0]
        sig_e = np.sqrt(4.0 * np.pi * sky[idx]) * sg / (r2 * flux)
    fine = np.isfinite(g1) & np.isfinite(g2)
    small = fine & ~(r2 > 0)
    f = np.zeros(idx.size, dtype=np.uint32)
    f[~fine] = FLAGS["CORRECTION_FAILED"]
    f[small] = FLAGS["SMALLER_THAN_PSF"]
    flag[idx] |= f
    fine = f == 0
    for k, v in (("g1_corr", g1), ("g2_corr", g2), ("R2", r2), ("sigma_e", sig_e)):
        out[k][idx] = np.where(fine, v, np.nan)
    return out


# --------------------------------------------------------------------------------------
# galsim backend (reference)
# --------------------------------------------------------------------------------------

def _galsim_flag(message, stage, estimator):
    msg = message.lower()
    if "all 0" in msg:
        return FLAGS["NO_FLUX"]
    if stage == "moments":
        if "too many iterations" in msg:
            return FLAGS["NOT_CONVERGED"]
        if "positive definite" in msg or "positive-definite" in msg or "singular" in msg:
            return FLAGS["NON_POSITIVE_DEFINITE"]
        if ("adaptive moment failed" in msg or "bounds" in msg or "nan" in msg
                or "min/max" in msg):
            return FLAGS["MOMENTS_FAILED"]
        return FLAGS["GALSIM_ERROR"]
    if "unphysical" in msg:
        return FLAGS["SMALLER_THAN_PSF"]
    return FLAGS["REGAUSS_FAILED"] if estimator == "regauss" else FLAGS["CORRECTION_FAILED"]


def _measure_galsim(stack, psfs, psf_index, sky, x_guess, y_guess, estimator):
    try:
        import galsim
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise InputError("method='galsim' needs GalSim: pip install 'shera-dask[galsim]'") from err
    n = stack.shape[0]
    out = _empty_results(n, estimator)
    flag = out["flag"]
    k1, k2 = corrected_keys(estimator)
    psf_images = {}
    psf_status = {}
    for i in range(n):
        img = stack[i]
        if not np.all(np.isfinite(img)):
            flag[i] |= FLAGS["NAN_INPUT"]
            continue
        gimg = galsim.Image(np.ascontiguousarray(img, dtype=float))
        # GalSim's pixel centres are at integers starting from the image's xmin, ymin (1)
        guess = galsim.PositionD(float(x_guess[i]) + gimg.xmin, float(y_guess[i]) + gimg.ymin)
        res = galsim.hsm.FindAdaptiveMom(gimg, strict=False, guess_centroid=guess)
        if res.error_message:
            flag[i] |= _galsim_flag(res.error_message, "moments", estimator)
            continue
        # Recover M from sigma and the distortion: T = 2 sigma^2 / sqrt(1 - e^2).
        e1, e2 = res.observed_shape.e1, res.observed_shape.e2
        tr = 2.0 * res.moments_sigma ** 2 / math.sqrt(1.0 - e1 * e1 - e2 * e2)
        mxx, myy, mxy = 0.5 * tr * (1.0 + e1), 0.5 * tr * (1.0 - e1), 0.5 * tr * e2
        out["flux"][i] = res.moments_amp
        out["x0"][i] = res.moments_centroid.x - gimg.xmin
        out["y0"][i] = res.moments_centroid.y - gimg.ymin
        out["Mxx"][i], out["Myy"][i], out["Mxy"][i] = mxx, myy, mxy
        out["sigma"][i] = res.moments_sigma
        out["e1"][i], out["e2"][i] = e1, e2

        j = int(psf_index[i])
        if j not in psf_images:
            p = psfs[j]
            good = bool(np.all(np.isfinite(p)) and p.sum() > 0)
            psf_images[j] = galsim.Image(np.ascontiguousarray(p, dtype=float)) if good else None
            if good:
                pr = galsim.hsm.FindAdaptiveMom(psf_images[j], guess_sig=GUESS_SIGMA_PSF, strict=False)
                psf_status[j] = 0 if not pr.error_message else FLAGS["PSF_MOMENTS_FAILED"]
            else:
                psf_status[j] = FLAGS["BAD_PSF"]
        if psf_status[j]:
            flag[i] |= psf_status[j]
            continue
        sh = galsim.hsm.EstimateShear(gimg, psf_images[j], sky_var=float(sky[i]),
                                      shear_est=estimator.upper(), strict=False, guess_centroid=guess)
        if sh.error_message:
            flag[i] |= _galsim_flag(sh.error_message, "correction", estimator)
            continue
        if estimator == "ksb":
            out[k1][i], out[k2][i] = sh.corrected_g1, sh.corrected_g2
        else:
            out[k1][i], out[k2][i] = sh.corrected_e1, sh.corrected_e2
        out["R2"][i] = sh.resolution_factor
        # corrected_shape_err is a shear's error (sigma_gamma); a distortion's is twice it
        out["sigma_e"][i] = sh.corrected_shape_err * (1.0 if estimator == "ksb" else 2.0)
    return _finish(out, sky)
