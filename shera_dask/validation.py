"""The paper's technical validation of the simulations (section 8), on a real catalogue.

Each test returns a dict of per-galaxy arrays and summary numbers; :func:`run_validation`
runs them all, compares every number with the paper's and with this project's
thresholds, and writes a Markdown report, the figures and the numbers (JSON).

1. :func:`fourier_shear_accuracy` (section 8.1): the adaptive moments of the
   pseudo-deconvolved *Fourier-space* image, before and after the shear
   (0.02, 0), against the exact transformation of distortions.  In Fourier
   space the image sheared by ``A`` (observed -> intrinsic, ``x_i = A x_o``)
   is ``P(A^(-T) k)``, i.e. its moments are sheared by ``-g`` (``A`` is
   symmetric for a pure shear).  The image is the power ``|P(k)|^2``: the
   transform of the stamp's autocorrelation, band-limited on the sampling
   grid (unlike ``|P|``).  The shear error is the difference between the
   shear that maps the measured shape before onto the measured shape after
   and the applied one, to first order in the difference.
2. :func:`rotation_test` (section 8.1): final images of each galaxy rotated by
   a random angle; ``Delta e`` against ``e exp(2 i theta)`` and the change of
   the area ``det(M)^(1/2)``.  The target PSF is rotation invariant (a round
   profile *without* the square pixel, which is not invariant under
   rotation; with it the residual is the pixel's own anisotropy, also
   reported).
3. :func:`original_vs_rotated` (section 8.2.3): original vs 90-degree rotated
   shapes with an anisotropic (SDSS) PSF: offset from ``e_orig = -e_rot``
   before PSF correction, back on it after.
4. :func:`pseudo_deconvolution_comparison` (section 8.3): simulations with and
   without pseudo-deconvolution of the HST PSF: e_rms, the e1 slope, the R2
   offset at the resolution limit.
5. :func:`cosmos_noise_test` (section 8.5): shear carried by the sheared COSMOS
   noise, from :func:`shera_dask.noise.cosmos_noise_shear_validation`.
"""

from __future__ import annotations

import json
import math
import pathlib
import time

import numpy as np

from . import fourier, kernel, stamps
from .calibration import sheared_distortion
from .errors import InputError, TooFewGalaxies
from .measurement.adaptive import adaptive_moments
from .measurement.api import measure_arrays
from .psf import KolmogorovPSF, StampPSF, TargetPSF

#: the paper's numbers (section 8) for the report
PAPER = {
    "fourier_median_dg1_over_g1": 1.6e-5,
    "fourier_median_dg2": 1.5e-6,
    "fourier_68_dg1_over_g1": (-1.5e-3, 3.2e-3),
    "fourier_68_abs_dg2": 3.5e-4,
    "rotation_de1": -1.3e-6,
    "rotation_de2": 2.6e-6,
    "rotation_darea": -8e-7,
    "pd_e_rms": 0.36,
    "nopd_e_rms": 0.31,
    "nopd_e1_slope": 0.9,
    "nopd_r2_offset_at_limit": 0.15,
    "noise_dgamma_over_gamma": 0.01,
}
#: this project's acceptance thresholds for the section 8 tests (docs/interfaces.md)
THRESHOLDS = {
    "fourier_abs_median_dg1_over_g1": 1e-5,
    "fourier_68_abs_dg1_over_g1": 1e-4,
    "fourier_68_abs_dg2": 2e-5,
    "rotation_abs_de": 1e-6,
}
#: adaptive-moment convergence used by the tests (far below HSM's default 1e-6)
MOMENT_THRESHOLD = 1e-12
SDSS_PSF = "shera/147246.0_150.416558_1.998697.sdsspsf.fits"


class RoundKolmogorovPSF(KolmogorovPSF):
    """Kolmogorov profile point-sampled on the target grid, without the square pixel response.

    Rotation invariant, so the rotation test has an exact expectation.
    """

    kind = "kolmogorov-nopixel"

    def fourier(self, kx, ky):
        return self.profile_fourier(np.hypot(np.asarray(kx, float), np.asarray(ky, float))).astype(complex)


def sdss_psf():
    """The bundled SDSS i-band PSF at COSMOS 147246 (0.396"/pixel, soft bias 1000), as a StampPSF."""
    from .catalog import bundled_path, read_stamp

    return StampPSF(read_stamp(bundled_path(SDSS_PSF), bias=1000.0), 0.396)


def _catalog(catalog):
    from .catalog import open_catalog

    return open_catalog(catalog) if not hasattr(catalog, "galaxy") else catalog


def _galaxies(catalog, max_galaxies=None):
    """(ident, image, psf, pixel_scale) of the catalogue's usable galaxies (unusable ones skipped)."""
    import warnings

    cat = _catalog(catalog)
    n = len(cat) if max_galaxies is None else min(len(cat), int(max_galaxies))
    for i in range(n):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # PSF renormalisation notes of the catalogue
                g = cat.galaxy(i)
            img = stamps.validate_image(g.image, f"galaxy {g.ident}")
            psf, _ = stamps.normalised_psf(g.psf, f"PSF of galaxy {g.ident}")
        except InputError:
            continue
        if not img.sum() > 0:
            continue
        yield int(g.ident), img, psf, float(g.pixel_scale)


def adaptive_shape(images, threshold=MOMENT_THRESHOLD):
    """Adaptive moments of a stack (n, ny, nx) converged to ``threshold``.

    Returns
    -------
    e : complex ndarray (n,)
        Distortion.
    area : ndarray (n,)
        ``sqrt(det M)``, pixels^2.
    ok : bool ndarray (n,)
    """
    images = np.asarray(images, float)
    n, ny, nx = images.shape
    tot = images.sum(axis=(1, 2))
    y, x = np.mgrid[:ny, :nx]
    # unweighted second moments about the centre pixel as the starting weight (clipped to the stamp)
    with np.errstate(all="ignore"):
        s2 = np.clip(np.einsum("nyx,yx->n", images, ((x - nx // 2) ** 2 + (y - ny // 2) ** 2) / 2.0) / tot,
                     1.0, (min(nx, ny) / 4) ** 2)
    s2 = np.where(np.isfinite(s2), s2, 4.0)
    r = adaptive_moments(images, np.full(n, nx // 2, float), np.full(n, ny // 2, float), s2,
                                 np.zeros(n), s2, threshold=threshold)
    e = (r["Mxx"] - r["Myy"] + 2j * r["Mxy"]) / (r["Mxx"] + r["Myy"])
    area = np.sqrt(r["Mxx"] * r["Myy"] - r["Mxy"] ** 2)
    return e, area, (r["status"] == 0) & np.isfinite(e)


def _interval68(x):
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return (float(np.percentile(x, 16)), float(np.percentile(x, 84))) if len(x) else (np.nan, np.nan)


# ---------------------------------------------------------------------------
# 1. Fourier-space shear accuracy
# ---------------------------------------------------------------------------

class _UnitTarget(TargetPSF):
    """A 'target PSF' equal to 1 at every frequency: makes the kernel's transfer function 1/G_C."""

    kind = "unit"

    def __init__(self, scale):
        self.scale = float(scale)

    @property
    def fwhm(self):
        return 0.0

    def fourier(self, kx, ky):
        return np.ones(np.broadcast(np.asarray(kx), np.asarray(ky)).shape, complex)

    def describe(self):
        return {"kind": self.kind, "scale": self.scale}


def fourier_space_power(image, psf, jac, *, oversample=8, threshold=kernel.PD_THRESHOLD,
                        exponent=kernel.PD_EXPONENT):
    """``|P(A^(-T) q)|^2`` of the pseudo-deconvolved image on a square frequency grid.

    ``P(q) = I(q) Y(q) / G_C(q)``, evaluated through the kernel's own code: the
    frequencies ``A^(-T) k`` and ``1/G_C`` come from
    :func:`shera_dask.kernel.transfer_function` (with a unit "target PSF" on a
    fine grid), ``Y`` is the sheared filter it returns and ``I`` the exact DTFT
    of the stamp (:func:`shera_dask.fourier.dtft`).  The half plane of the real
    FFT layout is completed by ``P(-k) = conj P(k)``.

    Parameters
    ----------
    image, psf : ndarray
        Stamp and unit-sum PSF (same pixel scale).
    jac : ndarray (V, 2, 2)
        Observed -> intrinsic Jacobians.
    oversample : int
        Grid spacing ``2 pi / (oversample max(N, 64))`` rad/pixel for an N-pixel
        stamp.  ``|P|^2`` is band-limited to lags < N, so 2 is Nyquist for the
        power itself, but the adaptive weight must be sampled too: with 4, the
        32-pixel stamps of the bundled sample gave errors up to 5e-4 in
        dg1/g1, with 8 below 3e-7.

    Returns
    -------
    ndarray (V, M, M), M odd
        On the grid ``q_j = (j - M//2) dq``, zero frequency at the centre pixel.
    """
    n = max(max(image.shape), 64)
    dq = 2 * np.pi / (oversample * n)
    # radius beyond which Y < 1e-12 for every direction: |G_C| < threshold * 1e-12^(1/exponent)
    probe = np.linspace(0, np.pi, 257)
    ang = np.linspace(0, np.pi, 16, endpoint=False)
    gc = np.abs(fourier.dtft(psf, probe[None] * np.cos(ang)[:, None], probe[None] * np.sin(ang)[:, None]))
    cut = threshold * 1e-12 ** (1.0 / exponent)
    alive = (gc > cut).any(axis=0)
    qmax = float(probe[np.flatnonzero(alive)[-1]]) if alive.any() else np.pi
    qmax = min(np.pi, qmax * 1.15)
    size = 2 * int(np.ceil(qmax / dq)) + 1
    # pixel_scale 1: k (rad/"arcsec") = q (rad/input pixel); grid spacing 2 pi / (size scale) = dq
    unit = _UnitTarget(2 * np.pi / (size * dq))
    tf, qx, qy, y = kernel.transfer_function(psf, unit, np.asarray(jac, float), pixel_scale=1.0, size=size,
                                             threshold=threshold, exponent=exponent)
    half = np.abs(tf[:, 0] * y[:, 0] * fourier.dtft(image, qx[:, 0], qy[:, 0])) ** 2   # (V, size, size//2+1)
    full = np.empty(half.shape[:1] + (size, size))
    nh = half.shape[-1]
    full[:, :, :nh] = half
    rows = (-np.arange(size)) % size
    full[:, :, nh:] = half[:, rows][:, :, size - np.arange(nh, size)]
    return np.fft.fftshift(full, axes=(-2, -1))


def shear_response_inverse(e, g, h=1e-6):
    """Inverse (2, 2) of d sheared_distortion(e, s) / ds at s = g (central differences), per element."""
    e = np.asarray(e, complex)
    cols = []
    for d in (h, 1j * h):
        de = (sheared_distortion(e, g + d) - sheared_distortion(e, g - d)) / (2 * h)
        cols.append(np.stack([de.real, de.imag], -1))
    jac = np.stack(cols, -1)                      # (..., 2 [e1, e2], 2 [s1, s2])
    return np.linalg.inv(jac)


def fourier_shear_accuracy(catalog="bundled", *, gamma=(0.02, 0.0), max_galaxies=None, oversample=8):
    """Section 8.1, first test: shear of the pseudo-deconvolved Fourier-space image.

    Returns
    -------
    dict
        Per galaxy: ``ident``, ``dgamma1``, ``dgamma2`` (implied minus applied
        shear) and ``e_before`` (complex); summary ``median_dg1_over_g1``,
        ``median_dg2``, ``interval68_dg1_over_g1``, ``abs68_dg2``, ``n``.
    """
    g = complex(*gamma)
    jac = kernel.jacobians([(0.0, 0.0), gamma], [0.0])[:, 0]
    ids, dg, eb = [], [], []
    for ident, img, psf, _ in _galaxies(catalog, max_galaxies):
        power = fourier_space_power(img, psf, jac, oversample=oversample)
        e, _, ok = adaptive_shape(power)
        if not ok.all():
            continue
        # in Fourier space the shear acts as -g: expected e_after = T(e_before; -g)
        expected = sheared_distortion(e[0], -g)
        diff = e[1] - expected
        dshear = -shear_response_inverse(e[0], -g) @ np.array([diff.real, diff.imag])
        ids.append(ident)
        dg.append(dshear)
        eb.append(e[0])
    if not ids:
        raise InputError("fourier_shear_accuracy: no galaxy could be measured")
    dg = np.array(dg)
    out = {"ident": np.array(ids), "dgamma1": dg[:, 0], "dgamma2": dg[:, 1], "e_before": np.array(eb),
           "gamma": tuple(gamma), "n": len(ids)}
    r1 = dg[:, 0] / gamma[0]
    out["median_dg1_over_g1"] = float(np.median(r1))
    out["interval68_dg1_over_g1"] = _interval68(r1)
    out["median_dg2"] = float(np.median(dg[:, 1]))
    out["abs68_dg2"] = float(np.percentile(np.abs(dg[:, 1]), 68))
    return out


# ---------------------------------------------------------------------------
# 2. random-rotation test of the final images
# ---------------------------------------------------------------------------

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
    for ident, img, psf, scale in _galaxies(catalog, max_galaxies):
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


# ---------------------------------------------------------------------------
# 3. original vs rotated, before and after PSF correction
# ---------------------------------------------------------------------------

def _simulate_measure(catalog, target, *, pseudo_deconvolve=True, max_galaxies=None, rotations=(0.0, 90.0)):
    """Noiseless zero-shear images at the given rotations, measured with re-Gaussianization."""
    rows = []
    jac = kernel.jacobians([(0.0, 0.0)], rotations)
    psf_cache = {}
    for ident, img, psf, scale in _galaxies(catalog, max_galaxies):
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


# ---------------------------------------------------------------------------
# 4. with vs without pseudo-deconvolution
# ---------------------------------------------------------------------------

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


# ---------------------------------------------------------------------------
# 5. sheared COSMOS noise
# ---------------------------------------------------------------------------

def cosmos_noise_test(catalog="bundled", *, gamma_input=0.1, realizations=4, seed=0, target=None):
    """Section 8.5 (via :func:`shera_dask.noise.cosmos_noise_shear_validation`)."""
    import warnings

    from .noise import cosmos_noise_shear_validation

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # PSF renormalisation notes of the catalogue
        return cosmos_noise_shear_validation(_catalog(catalog), target, gamma_input=gamma_input,
                                             realizations=realizations, seed=seed)


# ---------------------------------------------------------------------------
# the whole suite
# ---------------------------------------------------------------------------

def format_number(x, spec=".2e"):
    if isinstance(x, (tuple, list)):
        return "[" + ", ".join(format_number(v, spec) for v in x) + "]"
    if isinstance(x, complex):
        return f"({x.real:{spec}}, {x.imag:{spec}})"
    return f"{x:{spec}}" if isinstance(x, (float, int, np.floating)) else str(x)


#: what a report row says when its number could not be computed from the galaxies given
NOT_RUN = "not run (too few galaxies)"


def _undefined(value) -> bool:
    """Whether a reported number (float, complex or a tuple of them) is NaN somewhere."""
    values = value if isinstance(value, (tuple, list)) else (value,)
    numbers = []
    for v in values:
        if isinstance(v, complex):
            numbers += [v.real, v.imag]
        elif isinstance(v, (float, int, np.floating)):
            numbers.append(float(v))
    return any(not math.isfinite(v) for v in numbers)


def checks(results) -> list[dict]:
    """Every reported number with the paper's value, the threshold and pass/fail (None: no threshold)."""
    rows = []

    def add(test, name, value, paper, threshold=None, passed=None):
        row = {"test": test, "quantity": name, "value": value, "paper": paper, "threshold": threshold,
               "passed": passed}
        if _undefined(value):  # e.g. no galaxy with R2 > 1/3 among a few: the test did not run
            row.update(passed=None, not_run=NOT_RUN)
        rows.append(row)

    f = results.get("fourier")
    if f:
        lo, hi = f["interval68_dg1_over_g1"]
        add("Fourier-space shear (8.1)", "median dg1/g1", f["median_dg1_over_g1"],
            PAPER["fourier_median_dg1_over_g1"], "abs <= 1e-5",
            abs(f["median_dg1_over_g1"]) <= THRESHOLDS["fourier_abs_median_dg1_over_g1"])
        add("Fourier-space shear (8.1)", "68% interval dg1/g1", (lo, hi), PAPER["fourier_68_dg1_over_g1"],
            "within +-1e-4", max(abs(lo), abs(hi)) <= THRESHOLDS["fourier_68_abs_dg1_over_g1"])
        add("Fourier-space shear (8.1)", "median dg2", f["median_dg2"], PAPER["fourier_median_dg2"])
        add("Fourier-space shear (8.1)", "68% of abs(dg2) below", f["abs68_dg2"], PAPER["fourier_68_abs_dg2"],
            "<= 2e-5", f["abs68_dg2"] <= THRESHOLDS["fourier_68_abs_dg2"])
    r = results.get("rotation")
    if r:
        add("random rotation (8.1)", "median de1", r["median_de1"], PAPER["rotation_de1"])
        add("random rotation (8.1)", "median de2", r["median_de2"], PAPER["rotation_de2"])
        add("random rotation (8.1)", "max abs(de)", r["max_abs_de"], None, "<= 1e-6",
            r["max_abs_de"] <= THRESHOLDS["rotation_abs_de"])
        add("random rotation (8.1)", "median d(area)/area", r["median_darea"], PAPER["rotation_darea"])
    rp = results.get("rotation_pixel")
    if rp:
        add("random rotation, square pixel in PSF", "median abs(de)", float(np.median(np.hypot(rp["de1"], rp["de2"]))),
            None)
    o = results.get("orig_rot")
    if o:
        add("original vs rotated (8.2.3)", "offset before correction", o["offset_observed"], "offset (Fig. 5)")
        add("original vs rotated (8.2.3)", "offset after correction", o["offset_corrected"], "on 1:1 (Fig. 5)",
            "smaller than before", bool(abs(o["offset_corrected"]) < abs(o["offset_observed"])))
    p = results.get("pd")
    if p:
        add("no pseudo-deconvolution (8.3)", "e_rms with / without",
            (p["e_rms_pd"], p["e_rms_nopd"]), (PAPER["pd_e_rms"], PAPER["nopd_e_rms"]), "without < with",
            bool(p["e_rms_nopd"] < p["e_rms_pd"]))
        add("no pseudo-deconvolution (8.3)", "e1 slope (without vs with)", p["e1_slope"],
            PAPER["nopd_e1_slope"], "< 1 (rounder)", bool(p["e1_slope"] < 1))
        add("no pseudo-deconvolution (8.3)", "R2 offset at R2 = 1/3", p["r2_offset_at_limit"],
            PAPER["nopd_r2_offset_at_limit"], "> 0 (larger)", bool(p["r2_offset_at_limit"] > 0))
    n = results.get("noise")
    if n:
        for kind in ("unwhitened", "whitened"):
            if kind in n:
                d = n[kind]
                for a in ("1", "2"):
                    add("sheared COSMOS noise (8.5)", f"dgamma{a}/gamma ({kind}, {d['n_used']} galaxies)",
                        f"{d[f'dgamma{a}_over_gamma']:.2e} +- {d[f'dgamma{a}_over_gamma_err']:.1e}",
                        PAPER["noise_dgamma_over_gamma"])
    for name, message in results.get("skipped", {}).items():  # a whole test that could not run
        rows.append({"test": STAGE_NAMES.get(name, name), "quantity": message.removeprefix(f"{NOT_RUN}: "),
                     "value": "-", "paper": None, "threshold": None, "passed": None, "not_run": NOT_RUN})
    return rows


def report_markdown(results, figures=()) -> str:
    """The Markdown report: one table of every number next to the paper's, then the figures."""
    lines = ["# shera-dask validation (paper section 8)", "",
             f"Catalogue: `{results.get('catalog')}`; {results.get('elapsed_s', float('nan')):.0f} s.", "",
             "| test | quantity | shera-dask | paper | threshold | pass |",
             "|---|---|---|---|---|---|"]
    for row in checks(results):
        paper = "-" if row["paper"] is None else format_number(row["paper"])
        thr = row["threshold"] or "-"
        ok = row.get("not_run") or {True: "yes", False: "**NO**", None: "-"}[row["passed"]]
        lines.append(f"| {row['test']} | {row['quantity']} | {format_number(row['value'])} | {paper} | {thr} | {ok} |")
    lines.append("")
    notes = {
        "fourier": "Fourier-space test: adaptive moments (converged to 1e-12) of |P(k)|^2 of the "
                   "pseudo-deconvolved image before/after g = {gamma}, {n} galaxies.",
        "rotation": "Rotation test: {n} galaxies, random angles, target {target} (no square pixel).",
        "orig_rot": "Original vs rotated: {n} galaxies with R2 > 1/3, SDSS PSF (e = {psf_e}).",
        "pd": "Pseudo-deconvolution: {n} galaxies measured in both, {n_resolved} with R2 > 1/3.",
    }
    for key, text in notes.items():
        if key in results and results[key]:
            r = results[key]
            lines.append("- " + text.format(**{k: (format_number(v, '.3f') if isinstance(v, complex) else v)
                                              for k, v in r.items() if not isinstance(v, np.ndarray)}))
    for name, msg in results.get("skipped", {}).items():
        lines.append(f"- {name}: {msg}")
    for name, msg in results.get("errors", {}).items():
        lines.append(f"- {name}: error: {msg}")
    lines.append("")
    for fig in figures:
        lines.append(f"![{pathlib.Path(fig).stem}]({pathlib.Path(fig).name})")
    return "\n".join(lines) + "\n"


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, complex):
        return [obj.real, obj.imag]
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    return obj


#: what each test is, for the stage lines of ``shera-dask validate``
STAGE_NAMES = {"fourier": "Fourier-space shear test (8.1)", "rotation": "random-rotation test (8.1)",
               "rotation_pixel": "random-rotation test with the pixel in the PSF",
               "orig_rot": "original vs rotated shapes (8.2.3)", "pd": "with / without pseudo-deconvolution (8.3)",
               "noise": "sheared COSMOS noise (8.5)"}
#: the tests ``run_validation(tests=...)`` and ``shera-dask validate --tests`` accept
VALIDATION_TESTS = ("fourier", "rotation", "orig_rot", "pd", "noise")


def run_validation(out_dir, *, catalog="bundled", max_galaxies=None, tests=None, figures=True,
                   noise_realizations=4, seed=0, stage=None):
    """Run the section 8 tests, write ``report.md``, ``results.json`` and the PNG figures.

    Parameters
    ----------
    out_dir : path
    catalog : str or Catalog
    max_galaxies : int, optional
        Use only the first galaxies of the catalogue.
    tests : iterable of str, optional
        Subset of ``fourier, rotation, orig_rot, pd, noise`` (default all).
    stage : callable, optional
        Called with a one-line message as each test starts (the command line prints them).

    Returns
    -------
    dict
        The per-test results, plus ``checks`` (the report's rows) and ``passed`` (all thresholds met).
    """
    if max_galaxies is not None and max_galaxies < 1:
        raise InputError(f"--galaxies {max_galaxies}: give at least 1 galaxy (or leave it out for all)")
    if isinstance(catalog, str):
        from .workflow import refuse_metadata_only

        refuse_metadata_only(catalog)
    if stage is not None:
        stage(f"opening the catalogue {str(catalog)!r}")
    cat = _catalog(catalog)  # inputs first: a bad catalogue leaves no report folder behind
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tests = tuple(tests or VALIDATION_TESTS)
    unknown = [t for t in tests if t not in VALIDATION_TESTS]
    if unknown:
        raise InputError(f"unknown validation test(s) {', '.join(map(repr, unknown))}; "
                         f"known: {', '.join(VALIDATION_TESTS)}")
    t0 = time.perf_counter()
    results = {"catalog": str(catalog), "errors": {}, "skipped": {}}
    runners = {
        "fourier": lambda: fourier_shear_accuracy(cat, max_galaxies=max_galaxies),
        "rotation": lambda: rotation_test(cat, max_galaxies=max_galaxies, seed=seed),
        "rotation_pixel": lambda: rotation_test(cat, target=KolmogorovPSF(1.4, 0.396), max_galaxies=max_galaxies,
                                                seed=seed),
        "orig_rot": lambda: original_vs_rotated(cat, max_galaxies=max_galaxies),
        "pd": lambda: pseudo_deconvolution_comparison(cat, max_galaxies=max_galaxies),
        "noise": lambda: cosmos_noise_test(cat if max_galaxies is None else _subset(cat, max_galaxies),
                                           realizations=noise_realizations, seed=seed),
    }
    for name in tests + (("rotation_pixel",) if "rotation" in tests else ()):
        if name not in runners:
            raise InputError(f"unknown validation test {name!r}; known: {sorted(runners)}")
        if stage is not None:
            stage(f"{STAGE_NAMES.get(name, name)} ({time.perf_counter() - t0:.0f} s so far)")
        try:
            results[name] = runners[name]()
        except TooFewGalaxies as exc:  # a test that cannot run on these galaxies: not a failure
            results["skipped"][name] = f"{NOT_RUN}: {exc}"
        except InputError as exc:
            results["errors"][name] = str(exc)
    results["elapsed_s"] = time.perf_counter() - t0
    figs = []
    if figures:
        from . import plots

        if stage is not None:
            stage("drawing the figures")

        makers = {"fourier": plots.plot_fourier_accuracy, "rotation": plots.plot_rotation_test,
                  "orig_rot": plots.plot_orig_vs_rot, "pd": plots.plot_pd_comparison}
        for name, maker in makers.items():
            if results.get(name) and results[name].get("n", 1) > 0:  # no figure of zero galaxies
                p = out / f"validation_{name}.png"
                maker(results[name], p)
                figs.append(p)
    results["checks"] = checks(results)
    results["passed"] = all(r["passed"] is not False for r in results["checks"]) and not results["errors"]
    (out / "report.md").write_text(report_markdown(results, figs))
    (out / "results.json").write_text(json.dumps(_jsonable(results), indent=1))
    results["figures"] = figs
    return results


def _subset(cat, n):
    """The first ``n`` galaxies of a catalogue (for the noise test, which takes a whole Catalog)."""
    return cat.subset(np.arange(min(int(n), len(cat))))
