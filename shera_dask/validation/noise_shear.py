"""The paper's section 8.5 test: the shear that sheared COSMOS noise carries into the estimates.

:func:`cosmos_noise_shear_test` measures the coherent shear shift that adding sheared
noise fields to shear-free simulations causes; :func:`cosmos_noise_shear_validation`
runs it on a catalogue with unwhitened and whitened COSMOS noise, and
:func:`cosmos_noise_test` on a validation catalogue (what ``shera-dask validate`` reports).
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from .. import kernel, stamps
from ..catalog import open_catalog
from ..errors import InputError, TooFewGalaxies
from ..measurement.api import measure_arrays
from ..noise.correlated import correlated_noise, cosmos_correlation
from ..noise.kinds import PADDING_KINDS
from ..noise.propagation import (
    noise_field_through_transfer,
    noise_summary,
    propagated_noise_power,
)
from ..noise.shaping import whitening_noise
from ..psf import KolmogorovPSF
from ..streams import NOISE_STAMP_STREAM, rng_for
from .galaxies import as_catalog

__all__ = ["cosmos_noise_shear_test", "cosmos_noise_shear_validation", "cosmos_noise_test"]


def cosmos_noise_shear_test(noiseless, noise_fields, psf_images, *, gamma_input: float,
                            noise_fields_opposite=None, measure=None, n_boot: int = 200,
                            seed: int = 0, r2_min: float = 1.0 / 3.0, e_max: float = 2.0,
                            antithetic: bool = True) -> dict:
    """The paper's section 8.5 statistic: shear shift from adding sheared COSMOS noise.

    Pure COSMOS noise stamps, run through the kernel with a shear
    ``(gamma_input, 0)`` at the galaxies' flux normalisation, are added to
    shear-free simulations; the change of the PSF-corrected shear estimate
    (``E:shearest`` with unit weights),
    ``dgamma = mean_g mean_rot(de_corr) / (2 (1 - e_rms^2))``, divided by
    ``gamma_input``, is the coherent part the sheared noise carries
    (paper: ~0.01).  With ``noise_fields_opposite`` (the same input noise
    sheared by ``-gamma_input``) the estimator is the antisymmetric
    ``(e(+) - e(-)) / 2``, which cancels the part of the noise-induced shape
    change that does not depend on the shear and so has a much smaller
    error.  With ``antithetic`` every field ``f`` is also added as ``-f``
    (same distribution for Gaussian noise); averaging the two cancels the
    shape change linear in the noise, whose mean is zero but whose scatter
    would otherwise swamp the second-order, coherent part being measured.

    Parameters
    ----------
    noiseless : sequence over galaxies of ndarray (2, M, M)
        Shear-free simulated images at rotations 0 and 90 degrees (M may
        differ between galaxies).
    noise_fields : sequence over galaxies of ndarray (K, 2, M, M)
        K noise realisations per galaxy, matching ``noiseless`` (whitened or not).
    psf_images : sequence over galaxies of ndarray (P, P), or one ndarray
        Target PSF image for the measurement.
    gamma_input : float
    noise_fields_opposite : like ``noise_fields``, optional
    measure : callable, optional
        ``measure(images, psf) -> dict`` with ``e1_corr, e2_corr, flag``
        (default :func:`shera_dask.measurement.measure_arrays`).
    n_boot : int
        Bootstrap resamplings of the galaxies for the errors.
    r2_min, e_max : float
        Selection on the noiseless images, both rotations (paper section 9):
        resolution ``R2 > r2_min`` and ``|e_corr| < e_max``.  Galaxies with any
        flagged measurement, or any noisy image with ``|e_corr| >= e_max``,
        are dropped too.

    Returns
    -------
    dict
        ``dgamma1_over_gamma``, ``dgamma2_over_gamma`` and their ``_err``,
        ``e_rms`` (noiseless sample), ``n_galaxies``, ``n_used`` (galaxies with
        no flagged measurement).
    """
    if measure is None:
        measure = measure_arrays
    G = len(noiseless)
    if len(noise_fields) != G or (noise_fields_opposite is not None and len(noise_fields_opposite) != G):
        raise InputError("cosmos_noise_shear_test: noiseless and noise fields must list the same galaxies")
    if isinstance(psf_images, np.ndarray) and psf_images.ndim == 2:
        psf_images = [psf_images] * G
    e0_all, de_all = [], []
    for g in range(G):
        base = np.asarray(noiseless[g], dtype=np.float64)
        plus = np.asarray(noise_fields[g], dtype=np.float64)
        if base.ndim != 3 or base.shape[0] != 2 or plus.ndim != 4 or plus.shape[1:] != base.shape:
            raise InputError(f"cosmos_noise_shear_test: galaxy {g}: noiseless {base.shape} must be (2, M, M) and "
                             f"noise fields {plus.shape} (K, 2, M, M)")
        m0 = measure(base, psf_images[g])
        e0 = np.stack([m0["e1_corr"], m0["e2_corr"]])              # (2 comp, 2 rot)
        flags = [m0["flag"] != 0]

        def shift(fields):
            # mean over realisations of e(base + f) - e(base), or with the antithetic
            # field -f the average of both, which cancels the first-order term
            signs = (1.0, -1.0) if antithetic else (1.0,)
            total = 0.0
            for sign in signs:
                m = measure(base[None] + sign * fields, psf_images[g])
                # the paper's e_tot < 2 cut applies to every measured image
                flags.append((m["flag"] != 0) | ~(np.hypot(m["e1_corr"], m["e2_corr"]) < e_max))
                total = total + np.stack([m["e1_corr"], m["e2_corr"]])   # (2 comp, K, 2 rot)
            return total / len(signs) - e0[:, None, :]

        de = shift(plus)
        if noise_fields_opposite is not None:
            de = 0.5 * (de - shift(np.asarray(noise_fields_opposite[g], dtype=np.float64)))
        if any(np.any(f) for f in flags):
            continue
        if not (np.all(m0["R2"] > r2_min) and np.all(np.hypot(m0["e1_corr"], m0["e2_corr"]) < e_max)):
            continue
        e0_all.append(e0)
        de_all.append(de.mean(axis=(1, 2)))                       # (2 comp,)
    n_used = len(de_all)
    result = {"n_galaxies": G, "n_used": n_used, "gamma_input": float(gamma_input)}
    if n_used < 2:
        raise TooFewGalaxies(f"cosmos_noise_shear_test: only {n_used} of {G} galaxies measured without flags "
                             "(it needs 2)")
    e0 = np.stack(e0_all)                                          # (G', 2, 2)
    e_rms2 = 0.5 * np.mean(np.sum(e0 ** 2, axis=1))
    per_gal = np.stack(de_all) / (2.0 * (1.0 - e_rms2)) / gamma_input  # (G', 2)
    boot = np.random.default_rng(np.random.SeedSequence((int(seed), 85))).integers(0, n_used, (n_boot, n_used))
    est, err = per_gal.mean(axis=0), per_gal[boot].mean(axis=1).std(axis=0)
    result["e_rms"] = float(np.sqrt(e_rms2))
    for a in (0, 1):
        result[f"dgamma{a + 1}_over_gamma"] = float(est[a])
        result[f"dgamma{a + 1}_over_gamma_err"] = float(err[a])
    return result


def cosmos_noise_shear_validation(catalog=None, target=None, *, gamma_input: float = 0.1,
                                  realizations: int = 4, seed: int = 0, mag_max: float | None = None,
                                  whiten_factor: float = 1.001, measure=None, r2_min: float = 1.0 / 3.0,
                                  e_max: float = 2.0, padding: str = "noise") -> dict:
    """Run the section 8.5 test on a catalogue: unwhitened and whitened sheared COSMOS noise.

    For each galaxy: the shear-free images at rotations 0/90; ``realizations``
    pure-noise stamps of the galaxy's stamp shape drawn from the COSMOS
    correlation function scaled to its NOISE_VARIANCE (the paper's "galaxy
    masked out" stamp), run through the same kernel with shears
    ``(+gamma_input, 0)`` and ``(-gamma_input, 0)`` (no flux
    renormalisation is applied to either, so the galaxy/noise ratio is the
    COSMOS one); and the same fields whitened to ``whiten_factor`` times the
    largest propagated spectral density of that galaxy (same whitening seeds
    for both signs).  The antisymmetric estimator of
    :func:`cosmos_noise_shear_test` is used.

    Parameters
    ----------
    catalog : Catalog or str, optional
        Default: ``open_catalog("cosmos26")`` (100 real COSMOS galaxies, F814W
        20.2-26).  Galaxies without a finite NOISE_VARIANCE are skipped.
    target : TargetPSF, optional
        Default: Kolmogorov PSF of FWHM 1.4" on 0.396" pixels (SDSS-like).
    mag_max : float, optional
        Keep galaxies brighter than this (the paper's sample: F814W < 22.5).
    padding : {"noise", "zero"}
        ``"noise"``: the noise stamp covers the preimage of the output stamp
        and the kernel's reach (as with noise padding of the input), so the
        output noise is stationary and whitening makes it white.  ``"zero"``: the noise stamp has the
        galaxy stamp's own shape (the paper's test; the sheared noise then
        covers only the stamp's footprint and whitening, which acts on the
        power spectrum, cannot remove its non-stationary part).

    Returns
    -------
    dict
        ``unwhitened`` and ``whitened``: the dicts of
        :func:`cosmos_noise_shear_test`; ``gamma_input``; ``idents`` used.
    """
    # the kernel, stamps and catalogue import numba (~0.3 s each), kept off `import shera_dask.noise`
    if padding not in PADDING_KINDS:
        raise InputError(f"cosmos_noise_shear_validation: padding must be one of {PADDING_KINDS}, got {padding!r}")
    cat = open_catalog("cosmos26" if catalog is None else catalog) if not hasattr(catalog, "galaxy") else catalog
    target = KolmogorovPSF(fwhm=1.4, scale=0.396) if target is None else target
    jac0 = kernel.jacobians([(0.0, 0.0)], [0.0, 90.0])
    jac = kernel.jacobians([(gamma_input, 0.0), (-gamma_input, 0.0)], [0.0, 90.0])
    noiseless, psfs, plus, minus, wplus, wminus, idents, skipped = [], [], [], [], [], [], [], []
    for i in range(len(cat)):
        g = cat.galaxy(i)
        if mag_max is not None and not (g.mag < mag_max):
            continue
        if not (np.isfinite(g.noise_variance) and g.noise_variance > 0):
            skipped.append(int(g.ident))   # no COSMOS noise level to scale the correlation to
            continue
        img = stamps.validate_image(g.image, f"galaxy {g.ident}")
        psf, _ = stamps.normalised_psf(g.psf, f"PSF of galaxy {g.ident}")
        size = stamps.stamp_size(stamps.half_light_radius(img), target.fwhm, g.pixel_scale, target.scale)
        res = kernel.reconvolve(img, psf, target, jac0, pixel_scale=g.pixel_scale, size=size)
        xi = cosmos_correlation(float(g.noise_variance))
        shape = img.shape
        if padding == "noise":
            # the preimage of the output stamp (shear <= 0.2 at rotations 0/90) plus the kernel's reach
            side = int(math.ceil(1.3 * size * target.scale / g.pixel_scale + 4 * target.fwhm / g.pixel_scale))
            shape = (max(shape[0], side), max(shape[1], side))
        # whitening level from the stationary output power on the stamp's grid
        T, qx, qy, _ = kernel.transfer_function(psf, target, jac, pixel_scale=g.pixel_scale, size=size)
        power = propagated_noise_power(xi, T, qx, qy)                   # (2 sign, 2 rot, M, M//2+1)
        level = whiten_factor * float(noise_summary(power)["noise_power_max"].max())
        # the noise stamps through the kernel as reconvolve does it (internal grid, cut to the stamp)
        grid = kernel.internal_grid_size(shape, jac, pixel_scale=g.pixel_scale, target=target, size=size)
        TG, qxG, qyG, _ = kernel.transfer_function(psf, target, jac, pixel_scale=g.pixel_scale, size=grid)
        stamps_k = np.stack([correlated_noise(shape, xi, rng_for(seed, int(g.ident), NOISE_STAMP_STREAM, k))
                             for k in range(realizations)])
        fields = noise_field_through_transfer(stamps_k, TG, qxG, qyG, size=size)   # (K, 2, 2, M, M)
        white = np.empty_like(fields)
        for k in range(realizations):
            for r in range(2):
                for sgn in range(2):
                    # the same whitening draw for both signs of the shear
                    white[k, sgn, r] = fields[k, sgn, r] + whitening_noise(
                        power[sgn, r], level, rng_for(seed, int(g.ident), NOISE_STAMP_STREAM + 1 + r, k))
        noiseless.append(res.images[0])
        psfs.append(target.image(size))
        plus.append(fields[:, 0]); minus.append(fields[:, 1])
        wplus.append(white[:, 0]); wminus.append(white[:, 1])
        idents.append(int(g.ident))
    if not idents:
        raise InputError("cosmos_noise_shear_validation: no galaxy passes the magnitude cut")
    kw = dict(gamma_input=gamma_input, measure=measure, seed=seed, r2_min=r2_min, e_max=e_max)
    return {
        "gamma_input": float(gamma_input),
        "idents": idents,
        "skipped_no_noise_variance": skipped,
        "unwhitened": cosmos_noise_shear_test(noiseless, plus, psfs, noise_fields_opposite=minus, **kw),
        "whitened": cosmos_noise_shear_test(noiseless, wplus, psfs, noise_fields_opposite=wminus, **kw),
    }


def cosmos_noise_test(catalog="bundled", *, gamma_input=0.1, realizations=4, seed=0, target=None):
    """Section 8.5 on a validation catalogue (:func:`cosmos_noise_shear_validation`)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # PSF renormalisation notes of the catalogue
        return cosmos_noise_shear_validation(as_catalog(catalog), target, gamma_input=gamma_input,
                                             realizations=realizations, seed=seed)
