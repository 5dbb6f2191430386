"""Per-galaxy shears: the exact solution of the original/rotated pair's equations (section 9.2).

:func:`solve_pair_shears` solves the exact shear transformation of distortions (Bernstein &
Jarvis 2002, eq. 2-13) for intrinsic shape and shear; :func:`per_galaxy_shears` applies it to a
measurement Dataset and :func:`per_galaxy_bias` fits each galaxy's m, c over the shear sets.
"""

from __future__ import annotations

import numpy as np
import xarray as xr
from scipy.optimize import root

from ..errors import InputError
from .ensemble import sheared_distortion
from .selection import check_dataset, loaded_variables, shape_names

# xarray (with pandas, ~0.4 s to import) is imported where a Dataset is built, scipy.optimize
# (~0.2 s) only for the systems Newton's method leaves unconverged


def _residual(x, obs, phases):
    """Residuals (..., 2R) of unknowns x = (e_int1, e_int2, g1, g2) (..., 4) against obs (..., R) complex."""
    e_int = x[..., 0] + 1j * x[..., 1]
    g = x[..., 2] + 1j * x[..., 3]
    pred = sheared_distortion(e_int[..., None] * phases, g[..., None])
    diff = pred - obs
    return np.concatenate([diff.real, diff.imag], axis=-1)


def solve_pair_shears(obs, rotations_deg, *, tol=1e-10, max_iter=30):
    """Intrinsic distortion and reduced shear from an original/rotated pair of distortions.

    Solves ``obs_r = T(e_int exp(2 i theta_r); g)`` for r = 1, 2 (4 real
    equations, 4 unknowns), with ``T`` the exact shear transformation
    (:func:`sheared_distortion`).  All systems are iterated together with
    Newton's method (central-difference Jacobians, batched 4x4 solves) from the
    linear estimate; systems still unconverged are handed one by one to
    :func:`scipy.optimize.root` (``hybr``).

    Parameters
    ----------
    obs : complex ndarray (..., 2)
        Measured distortions of the two rotations.
    rotations_deg : sequence of 2 floats
        Rotation angles (degrees) of the two images (paper: 0 and 90).
    tol : float
        Convergence: max |residual| (in distortion) below ``tol``.  Newton's
        method converges to ~1e-15 on exact inputs of the 0/90 pair; for
        non-orthogonal pairs and |e| > 0.8 the Newton iteration can stall, and
        ``scipy.optimize.root`` takes over from the linear estimate.

    Returns
    -------
    g : complex ndarray (...)
        Reduced shear (NaN where not converged or the input is not finite).
    e_int : complex ndarray (...)
        Intrinsic distortion of the unrotated galaxy (image r had
        ``e_int exp(2 i theta_r)`` before the shear).
    converged : bool ndarray (...)
    """
    obs = np.asarray(obs, dtype=complex)
    rot = np.asarray(rotations_deg, float)
    if obs.shape[-1] != 2 or rot.shape != (2,):
        raise InputError(f"need exactly two rotations, got obs shape {obs.shape} and rotations {rot}")
    phases = np.exp(2j * np.deg2rad(rot))
    if abs(phases[1] - phases[0]) < 1e-6:
        raise InputError(f"rotations {rot.tolist()} give the same intrinsic shape twice; the pair "
                         "does not separate shape from shear")
    shape = obs.shape[:-1]
    flat = obs.reshape(-1, 2)
    finite = np.isfinite(flat).all(axis=1)
    # linear start: obs_r ~ e_int p_r + 2 g  ->  two complex linear equations
    a = np.array([[phases[0], 2.0], [phases[1], 2.0]])
    sol0 = np.linalg.solve(a, np.where(finite[:, None], flat, 0).T).T
    x = np.stack([sol0[:, 0].real, sol0[:, 0].imag, sol0[:, 1].real, sol0[:, 1].imag], -1)
    h = 1e-6
    eye = np.eye(4) * h
    active = finite.copy()
    for _ in range(max_iter):
        if not active.any():
            break
        act_idx = np.flatnonzero(active)
        xa, oa = x[act_idx], flat[act_idx]
        f = _residual(xa, oa, phases)
        norm = np.abs(f).max(axis=1)
        done = norm < tol
        jac = np.stack([(_residual(xa + eye[k], oa, phases) - _residual(xa - eye[k], oa, phases)) / (2 * h)
                        for k in range(4)], axis=-1)
        with np.errstate(all="ignore"):
            ok_jac = np.isfinite(jac).all(axis=(1, 2)) & (np.abs(np.linalg.det(np.where(
                np.isfinite(jac), jac, 0))) > 1e-300)
            step = np.zeros_like(xa)
            step[ok_jac] = np.linalg.solve(jac[ok_jac], f[ok_jac][..., None])[..., 0]
        step[done | ~np.isfinite(step).all(axis=1)] = 0.0
        # damped Newton: halve the step until the residual decreases (keeps |e|, |g| < 1)
        lam = np.ones(len(xa))
        trial = xa - step
        for _ in range(12):
            with np.errstate(all="ignore"):
                tn = np.abs(_residual(trial, oa, phases)).max(axis=1)
            worse = ~(tn < norm) & ~done & (lam > 1e-3)
            if not worse.any():
                break
            lam[worse] *= 0.5
            trial[worse] = xa[worse] - lam[worse, None] * step[worse]
        x[act_idx] = trial
        stuck = ~done & ~(lam > 1e-3)
        active[act_idx[done | stuck]] = False
    res = np.full(len(flat), np.inf)
    res[finite] = np.abs(_residual(x[finite], flat[finite], phases)).max(axis=1)
    converged = res < tol
    for i in np.flatnonzero(finite & ~converged):
        start = np.array([sol0[i, 0].real, sol0[i, 0].imag, sol0[i, 1].real, sol0[i, 1].imag])
        for x0 in (start, x[i]):
            if not np.isfinite(x0).all():
                continue
            sol = root(lambda v: _residual(v, flat[i], phases), x0, method="hybr", tol=1e-14)
            # hybr may report "no further improvement" at a residual of 1e-16: judge by the residual
            if np.isfinite(sol.x).all() and np.abs(_residual(sol.x, flat[i], phases)).max() < tol:
                x[i], converged[i] = sol.x, True
                break
    g = np.where(converged, x[:, 2] + 1j * x[:, 3], np.nan + 0j)
    e_int = np.where(converged, x[:, 0] + 1j * x[:, 1], np.nan + 0j)
    return g.reshape(shape), e_int.reshape(shape), converged.reshape(shape)


def per_galaxy_shears(ds, *, noisy: bool = False, realization: int = 0, tol=1e-10):
    """Per-galaxy shear estimates from the PSF-corrected orig/rot distortions (section 9.2).

    Parameters
    ----------
    ds : xarray.Dataset
        Measurement Dataset.
    noisy, realization :
        Use ``*_noisy`` measurements of this realisation.

    Returns
    -------
    xarray.Dataset, dims (galaxy, shear)
        ``g1_hat, g2_hat`` (reduced shear), ``e1_int, e2_int`` (intrinsic
        distortion of the original image), ``converged`` (bool).
    """
    check_dataset(ds, noisy, pairs_only=False)  # any two distinct rotations: solved per galaxy
    names = shape_names(noisy)
    small = loaded_variables(ds, [names["e1_corr"], names["e2_corr"]])
    e = small[names["e1_corr"]] + 1j * small[names["e2_corr"]]
    if noisy:
        e = e.isel(realization=realization)
    e = e.transpose("galaxy", "shear", "rotation")
    g, e_int, conv = solve_pair_shears(np.asarray(e.values), np.asarray(ds["rotation"].values, float),
                                       tol=tol)
    dims = ("galaxy", "shear")
    return xr.Dataset(
        {"g1_hat": (dims, g.real), "g2_hat": (dims, g.imag),
         "e1_int": (dims, e_int.real), "e2_int": (dims, e_int.imag), "converged": (dims, conv)},
        coords={"galaxy": ds["galaxy"].values, "shear": ds["shear"].values,
                "g1": ("shear", np.asarray(ds["g1"].values)), "g2": ("shear", np.asarray(ds["g2"].values))},
    )


def per_galaxy_bias(shears, mask=None):
    """Per-galaxy, per-component fit of ``g_hat - g = m g + c`` over the shear sets.

    Parameters
    ----------
    shears : xarray.Dataset
        Output of :func:`per_galaxy_shears`.
    mask : xarray.DataArray of bool (galaxy, shear), optional
        Extra selection (e.g. :func:`selection_mask`).

    Returns
    -------
    xarray.Dataset, dims (galaxy,)
        ``m1, m2, c1, c2``, ``m`` (mean of the components) and ``n_shears`` used.
    """
    ok = np.asarray(shears["converged"].values)
    if mask is not None:
        ok = ok & np.asarray(mask.transpose("galaxy", "shear").values)
    out = {}
    for a in (1, 2):
        g = np.asarray(shears[f"g{a}"].values, float)[None, :]
        y = np.asarray(shears[f"g{a}_hat"].values, float) - g
        wt = ok.astype(float)
        y = np.where(ok, y, 0.0)
        s0, s1, s2 = wt.sum(1), (wt * g).sum(1), (wt * g * g).sum(1)
        t0, t1 = (wt * y).sum(1), (wt * g * y).sum(1)
        det = s0 * s2 - s1 * s1
        with np.errstate(all="ignore"):
            m = np.where(det > 0, (s0 * t1 - s1 * t0) / det, np.nan)
            c = np.where(det > 0, (s2 * t0 - s1 * t1) / det, np.nan)
        out[f"m{a}"], out[f"c{a}"] = m, c
    res = xr.Dataset({k: ("galaxy", v) for k, v in out.items()},
                     coords={"galaxy": shears["galaxy"].values})
    res["m"] = 0.5 * (res["m1"] + res["m2"])
    res["n_shears"] = ("galaxy", ok.sum(1))
    return res
