"""Synthetic measurement Datasets for tests and examples: exactly sheared elliptical galaxies.

:func:`synthetic_measurements` builds what a run's store holds for the calibration
(``e1_corr, e2_corr, R2, sigma_e, flag``, their ``_noisy`` twins and the per-galaxy
columns), with a known m, c and PSF leakage, so that the fit
(:func:`shera_dask.calibration.fit_shear_bias`) can be checked against truth without
simulating images.  Not used by runs.
"""

from __future__ import annotations

import json

import numpy as np
import xarray as xr

from .calibration import sheared_distortion
from .config import default_shears
from .errors import InputError

__all__ = ["synthetic_measurements"]


def synthetic_measurements(n_galaxies=2000, *, shears=None, m=(0.0, 0.0), c=(0.0, 0.0),
                           m_of_r2=None, e_rms=0.3, sigma_e=None, n_realizations=0,
                           rotations=(0.0, 90.0), seed=0, alpha=(0.0, 0.0), psf_e=None,
                           psf_e_mean=(0.0, 0.0), kind="distortion", paired_noise=False, noise_scale=1.0):
    """A measurement Dataset (store layout) of exactly sheared elliptical galaxies.

    Intrinsic distortions are drawn per galaxy (Gaussian components of rms
    ``e_rms`` rejected above |e| = 0.95, uniform angles); image r has intrinsic
    shape ``e_int exp(2 i theta_r)`` and is sheared exactly
    (:func:`sheared_distortion`) by ``g_true = g (1 + m) + c`` per component, so
    that a perfect estimator finds the given ``m`` and ``c``.  ``m_of_r2`` (a
    function of R2) gives each galaxy its own multiplicative bias instead.  With
    ``n_realizations`` > 0 noisy versions add Gaussian noise of per-component rms
    ``noise_scale * sigma_e`` (``sigma_e`` drawn uniformly in [0.05, 0.3] per
    galaxy unless given; ``sigma_e_noisy`` holds ``sigma_e``), independent per
    image, or with ``paired_noise`` the same for every shear set of a
    (galaxy, rotation, realisation).

    ``kind="shear"``: the estimates are those of a perfect shear estimator
    instead: reduced-shear ellipticities ``eps`` (intrinsic ones drawn as the
    distortions above), sheared by ``(eps + g) / (1 + conj(g) eps)``; the
    attribute ``estimate_kind`` says so.

    PSF leakage: ``psf_e`` (a per-component rms, drawn Gaussian around
    ``psf_e_mean`` from a stream of its own, or an array (G, 2)) gives every
    galaxy a target-PSF distortion, stored as ``psf_e1, psf_e2`` (galaxy), and
    adds ``alpha * psf_e`` per component to the galaxy's applied shear
    ``g_true``, so that the fit finds ``alpha``.  Without ``psf_e`` the Dataset
    (and its random numbers) are those of earlier versions.

    The ``*_corr`` variables hold these exact shapes; ``e1, e2`` are set equal
    to them; ``R2`` is uniform in [0.2, 0.95] per galaxy; flags are zero; the
    magnitudes are uniform in [18, 22]; ``sersic_n`` uniform in [0.5, 6].

    Returns
    -------
    xarray.Dataset
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 1]))
    shears = np.asarray(default_shears() if shears is None else shears, float)
    G, S, R = int(n_galaxies), len(shears), len(rotations)
    e_int = np.empty(G, complex)
    filled = 0
    while filled < G:
        cand = rng.normal(0, e_rms, (2 * G, 2)) @ np.array([1, 1j])
        cand = cand[np.abs(cand) < 0.95][: G - filled]
        e_int[filled:filled + len(cand)] = cand
        filled += len(cand)
    r2 = rng.uniform(0.2, 0.95, G)
    if m_of_r2 is not None:
        mm = np.asarray(m_of_r2(r2), float)
        mg = np.stack([mm, mm], -1)[:, None, :]                         # (G, 1, 2)
    else:
        mg = np.asarray(m, float)[None, None, :]
    g_true = shears[None] * (1 + mg) + np.asarray(c, float)[None, None, :]  # (G, S, 2)
    if psf_e is not None:
        if np.ndim(psf_e) == 0:
            prng = np.random.default_rng(np.random.SeedSequence([int(seed), 2]))
            psf_e = np.asarray(psf_e_mean, float) + float(psf_e) * prng.standard_normal((G, 2))
        psf_e = np.asarray(psf_e, float)
        if psf_e.shape != (G, 2):
            raise InputError(f"psf_e must be a number or an array ({G}, 2), got shape {psf_e.shape}")
        g_true = g_true + (np.asarray(alpha, float) * psf_e)[:, None, :]
    elif np.any(np.asarray(alpha, float) != 0):
        raise InputError("a PSF leakage alpha needs per-galaxy PSF distortions psf_e")
    gc = g_true[..., 0] + 1j * g_true[..., 1]
    phases = np.exp(2j * np.deg2rad(np.asarray(rotations, float)))
    if kind == "shear":
        ei = e_int[:, None, None] * phases[None, None, :]
        e = (ei + gc[:, :, None]) / (1.0 + np.conj(gc[:, :, None]) * ei)
    elif kind == "distortion":
        e = sheared_distortion(e_int[:, None, None] * phases[None, None, :], gc[:, :, None])  # (G,S,R)
    else:
        raise InputError(f"kind must be 'distortion' or 'shear', got {kind!r}")
    dims3 = ("galaxy", "shear", "rotation")
    ds = xr.Dataset(
        coords={"galaxy": np.arange(100000, 100000 + G, dtype=np.int64),
                "shear": np.arange(S), "g1": ("shear", shears[:, 0]), "g2": ("shear", shears[:, 1]),
                "rotation": np.asarray(rotations, float)},
    )
    sig0 = np.full((G, S, R), 0.0)
    for k, v in (("e1", e.real), ("e2", e.imag), ("e1_corr", e.real), ("e2_corr", e.imag),
                 ("R2", np.broadcast_to(r2[:, None, None], (G, S, R)).copy()),
                 ("sigma_e", sig0), ("flag", np.zeros((G, S, R), np.uint32)),
                 ("edge_ratio", np.full((G, S, R), 1e-3))):
        ds[k] = (dims3, v)
    ds["mag"] = ("galaxy", rng.uniform(18, 22, G))
    ds["weight"] = ("galaxy", np.ones(G))
    ds["r_half"] = ("galaxy", rng.uniform(2, 20, G))
    ds["galaxy_flag"] = ("galaxy", np.zeros(G, np.int32))
    ds["sersic_n"] = ("galaxy", rng.uniform(0.5, 6, G))
    truth = {"m": [float(v) for v in np.ravel(m)], "c": [float(v) for v in np.ravel(c)], "e_rms": e_rms,
             "seed": seed}
    if psf_e is not None:
        ds["psf_e1"], ds["psf_e2"] = ("galaxy", psf_e[:, 0]), ("galaxy", psf_e[:, 1])
        truth["alpha"] = [float(v) for v in np.broadcast_to(np.asarray(alpha, float), (2,))]
    ds.attrs["truth"] = json.dumps(truth)
    if n_realizations:
        N = int(n_realizations)
        sg = (rng.uniform(0.05, 0.3, G) if sigma_e is None
              else np.broadcast_to(np.asarray(sigma_e, float), (G,)))
        sg4 = np.broadcast_to(sg[:, None, None, None], (G, S, R, N))
        if paired_noise:
            noise = np.broadcast_to(rng.normal(0, 1, (2, G, 1, R, N)), (2, G, S, R, N)) * sg4
        else:
            noise = rng.normal(0, 1, (2, G, S, R, N)) * sg4
        noise = noise * float(noise_scale)
        dims4 = ("galaxy", "shear", "rotation", "realization")
        ds = ds.assign_coords(realization=np.arange(N))
        for k, v in (("e1", e.real[..., None] + noise[0]), ("e2", e.imag[..., None] + noise[1])):
            ds[k + "_noisy"] = (dims4, v)
            ds[k + "_corr_noisy"] = (dims4, v)
        ds["R2_noisy"] = (dims4, np.broadcast_to(r2[:, None, None, None], (G, S, R, N)).copy())
        ds["sigma_e_noisy"] = (dims4, sg4.copy())
        ds["flag_noisy"] = (dims4, np.zeros((G, S, R, N), np.uint32))
    ds["e_int1"] = ("galaxy", e_int.real)
    ds["e_int2"] = ("galaxy", e_int.imag)
    if kind == "shear":
        ds.attrs["estimate_kind"] = "shear"
    return ds
