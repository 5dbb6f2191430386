"""The response-calibrated metacal ensemble estimator written out for tests (never the package's helpers).

Sheldon & Huff (2017): the mean of a metacal estimate ``e`` over a population sheared by ``g`` is
``<e> = <R> g``, with ``R_ij = d e_i / d g_j`` measured per image, so ``g_hat = <R>^-1 <e>``.  Here, per
shear set, ``<e>`` and ``<R>`` are the same weighted means over both members of each 0/90 pair (the
rotation turns ``e`` into ``-e`` and leaves ``R`` as it is, so the intrinsic shape cancels in ``<e>``), with
the paper's (Mandelbaum et al. 2012, section 9) selection, weights ``w_COSMOS / (sigma_e^2 + e_rms^2)``
(E:weightfunc, sigma_e = 0 without noise) and ``e_rms^2 = 1/2 sum w (|e - R g|^2 [- 2 sigma_e^2]) / sum w``
(E:erms-nonoise / E:erms-noisy on the estimates with the applied shear taken out by each image's own
response), and the least-squares fit ``g_hat - g = m g + c`` per component (E:calibbias).  The
sigma_gamma cut of a metacal image is ``sigma_e / ((R11 + R22) / 2)``: the error of ``g = R^-1 e``.
"""

import numpy as np


def _get(ds, name, noisy):
    sfx = "_noisy" if noisy else ""
    dims = ("galaxy", "shear", "rotation", "realization") if noisy else ("galaxy", "shear", "rotation")
    v = ds[name + sfx].transpose(*dims).values.astype(float)
    return v if noisy else v[..., None]


def metacal_selection(ds, noisy, r2_min=1 / 3, sigma_gamma_max=0.21):
    """R2 > r2_min, |e| < 2, flag 0, finite e and R, (noisy) sigma_e / ((R11 + R22)/2) < sigma_gamma_max,
    edge/peak <= 0.01, on both rotations and every shear set; galaxy_flag 0.  Returns (G, S, N) bool."""
    e1, e2 = _get(ds, "e1_corr", noisy), _get(ds, "e2_corr", noisy)
    r11, r12, r21, r22 = (_get(ds, k, noisy) for k in ("R11", "R12", "R21", "R22"))
    ok = np.isfinite(e1 + e2 + r11 + r12 + r21 + r22)
    with np.errstate(invalid="ignore"):
        if r2_min is not None:
            ok &= _get(ds, "R2", noisy) > r2_min
        ok &= np.hypot(e1, e2) < 2
        ok &= _get(ds, "flag", noisy) == 0
        if noisy and sigma_gamma_max is not None:
            trace = (r11 + r22) / 2
            ok &= (trace > 0) & (_get(ds, "sigma_e", noisy) / trace < sigma_gamma_max)
    if "edge_ratio" in ds:
        ok &= ~(ds["edge_ratio"].transpose("galaxy", "shear", "rotation").values[..., None] > 0.01)
    ok = ok.all(axis=2)
    ok = ok.all(axis=1, keepdims=True) & ok
    if "galaxy_flag" in ds:
        ok &= (ds["galaxy_flag"].values == 0)[:, None, None]
    return ok


def metacal_fit(ds, noisy, *, erms_shear="removed", r2_min=1 / 3, sigma_gamma_max=0.21, sel=None):
    """m, c, the per-shear-set <R> and e_rms^2 of ``g_hat = <R>^-1 <e>`` (see the module docstring).

    ``sel`` (G, S, N) replaces the selection.  Returns a dict: ``m1, m2, c1, c2, e_rms2, n_galaxies,
    R (S, 2, 2), g_hat (S, 2), responsivity`` (mean over shear sets of (R11 + R22)/2), ``R11 .. R22``
    (means over the shear sets).
    """
    if sel is None:
        sel = metacal_selection(ds, noisy, r2_min, sigma_gamma_max)
    e = np.stack([_get(ds, "e1_corr", noisy), _get(ds, "e2_corr", noisy)], -1)           # (G, S, R, N, 2)
    R = np.stack([np.stack([_get(ds, "R11", noisy), _get(ds, "R12", noisy)], -1),
                  np.stack([_get(ds, "R21", noisy), _get(ds, "R22", noisy)], -1)], -2)    # (G, S, R, N, 2, 2)
    sig = np.nan_to_num(_get(ds, "sigma_e", noisy)) if noisy else np.zeros(e.shape[:-1])
    g = np.stack([ds["g1"].values, ds["g2"].values], -1).astype(float)                   # (S, 2)
    keep = sel[:, :, None, :]
    e = np.where(keep[..., None], e, 0.0)
    R = np.where(keep[..., None, None], R, 0.0)
    # e - R g, component by component
    shifted = e.copy()
    if erms_shear == "removed":
        for i in range(2):
            shifted[..., i] = e[..., i] - (R[..., i, 0] * g[None, :, None, None, 0]
                                           + R[..., i, 1] * g[None, :, None, None, 1])
    w_cosmos = ds["weight"].values.astype(float)[:, None, None]
    rms2 = 0.09
    for _ in range(200):   # weights and e_rms depend on each other
        w = np.where(sel, w_cosmos / ((sig ** 2).mean(axis=2) + rms2), 0.0)              # (G, S, N)
        sq = (shifted ** 2).sum(-1) - 2 * sig ** 2
        new = 0.5 * np.sum(w[:, :, None, :] * np.where(keep, sq, 0.0)) / (e.shape[2] * w.sum())
        if abs(new - rms2) < 1e-15:
            break
        rms2 = new
    n_rot = e.shape[2]
    den = n_rot * w.sum(axis=(0, 2))                                                       # (S,)
    e_mean = np.einsum("gsn,gsrnc->sc", w, e) / den[:, None]
    R_mean = np.einsum("gsn,gsrnij->sij", w, R) / den[:, None, None]
    g_hat = np.array([np.linalg.solve(R_mean[s], e_mean[s]) for s in range(len(g))])
    out = {"e_rms2": rms2, "n_galaxies": int(sel.any(axis=(1, 2)).sum()), "R": R_mean, "g_hat": g_hat,
           "responsivity": float(np.mean((R_mean[:, 0, 0] + R_mean[:, 1, 1]) / 2))}
    for i in range(2):
        for j in range(2):
            out[f"R{i + 1}{j + 1}"] = float(R_mean[:, i, j].mean())
    for a in range(2):
        out[f"m{a + 1}"], out[f"c{a + 1}"] = np.polyfit(g[:, a], g_hat[:, a] - g[:, a], 1)
    return out
