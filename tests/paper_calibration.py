"""The paper's calibration estimator written out from section 9, for tests (never the package's helpers).

``paper_fit`` applies, to a measurement Dataset in the store layout: the selection of sections 9.1/9.3
(R2 > 1/3 on both rotations, sigma_gamma < 0.21 with sigma_gamma = sigma_e / 2 for distortions and
sigma_e for shears, |e| < 2, flags, every shear set), the weights ``E:weightfunc`` (sigma_e = 0 without
noise), ``E:erms-nonoise`` / ``E:erms-noisy`` (2 sigma_e^2), ``S_sh = 1 - e_rms^2``, ``E:shearest`` (for
shear estimates ``g_hat = sum w (g_orig + g_rot) / (2 sum w)``) and the least-squares fit of
``E:calibbias``.  The applied shear is taken out of the estimates for e_rms through the moment matrix
(distortions) or the inverse reduced-shear addition (shears), unless ``erms_shear="kept"`` (the paper's
formula as printed).
"""

import numpy as np


def moment_distortion(e, g):
    """Independent truth: shear the moment matrix M' = A M A^T and read its distortion."""
    e, g = np.asarray(e, complex), np.asarray(g, complex)
    mxx, myy, mxy = (1 + e.real) / 2, (1 - e.real) / 2, e.imag / 2
    m = np.stack([np.stack([mxx, mxy], -1), np.stack([mxy, myy], -1)], -2)
    g1, g2 = np.broadcast_arrays(g.real, g.imag)
    a = np.stack([np.stack([1 + g1, g2], -1), np.stack([g2, 1 - g1], -1)], -2)  # x_obs = A x_int
    mo = a @ m @ np.swapaxes(a, -1, -2)
    tr = mo[..., 0, 0] + mo[..., 1, 1]
    with np.errstate(invalid="ignore"):   # NaN estimates (flagged images) stay NaN
        return (mo[..., 0, 0] - mo[..., 1, 1] + 2j * mo[..., 0, 1]) / tr


def unsheared(e, g, kind):
    """Each estimate with the applied shear taken out: a distortion's moment matrix sheared back by -g
    (independent of the package's BJ02 formula), a shear estimate by the inverse of (eps + g)/(1 + g* eps)."""
    if kind == "distortion":
        return moment_distortion(e, -g)
    with np.errstate(invalid="ignore"):
        return (e - g) / (1 - np.conj(g) * e)


def paper_selection(ds, noisy, kind, r2_min=1 / 3, sigma_gamma_max=0.21):
    """Section 9.1/9.3 cuts, on both rotations and every shear set: R2 > 1/3, sigma_gamma < 0.21 (noisy;
    sigma_gamma = sigma_e/2 for distortions, sigma_e for shears), |e| < 2, flags.  Returns (G, S, N)."""
    sfx = "_noisy" if noisy else ""
    dims = ("galaxy", "shear", "rotation", "realization") if noisy else ("galaxy", "shear", "rotation")

    def get(name):
        v = ds[name + sfx].transpose(*dims).values
        return v if noisy else v[..., None]

    e = get("e1_corr") + 1j * get("e2_corr")
    ok = np.isfinite(e) & (get("R2") > r2_min) & (np.abs(e) < 2) & (get("flag") == 0)
    if noisy:
        sg = get("sigma_e") / 2 if kind == "distortion" else get("sigma_e")
        ok &= sg < sigma_gamma_max
    if "edge_ratio" in ds:
        ok &= ~(ds["edge_ratio"].transpose("galaxy", "shear", "rotation").values[..., None] > 0.01)
    ok = ok.all(axis=2)                                   # both rotations
    ok = ok.all(axis=1, keepdims=True) & ok               # every shear set
    if "galaxy_flag" in ds:
        ok &= (ds["galaxy_flag"].values == 0)[:, None, None]
    return ok


def paper_fit(ds, noisy, kind, *, erms_shear="removed", responsivity=None, **cuts):
    """E:weightfunc (sigma_e = 0 without noise), E:erms-nonoise / E:erms-noisy (2 sigma_e^2), S_sh = 1 - e_rms^2,
    E:shearest (shears: g_hat = sum w (g_orig + g_rot) / (2 sum w)), E:calibbias by least squares.
    ``responsivity`` replaces the S_sh found here (to compare m, c at the fit's own)."""
    sfx = "_noisy" if noisy else ""
    dims = ("galaxy", "shear", "rotation", "realization") if noisy else ("galaxy", "shear", "rotation")

    def get(name):
        v = ds[name + sfx].transpose(*dims).values
        return v if noisy else v[..., None]

    sel = paper_selection(ds, noisy, kind, **cuts)       # (G, S, N)
    e = get("e1_corr") + 1j * get("e2_corr")                # (G, S, R, N)
    sig = np.nan_to_num(get("sigma_e")) if noisy else np.zeros(e.shape)
    g = ds["g1"].values + 1j * ds["g2"].values
    r = e if erms_shear == "kept" else unsheared(e, g[None, :, None, None], kind)
    sig_r = sig   # the error of what e_rms is measured on: unshearing scales the noise by its Jacobian J
    if erms_shear == "removed":
        h = 1e-5
        tr = sum(np.abs(unsheared(e + d, g[None, :, None, None], kind)
                        - unsheared(e - d, g[None, :, None, None], kind)) ** 2 / (2 * h) ** 2 for d in (h, 1j * h))
        sig_r = sig * np.sqrt(np.nan_to_num(tr, nan=2.0) / 2)   # E|J n|^2 = sigma^2 tr(J J^T)
    w_cosmos = ds["weight"].values[:, None, None]
    e = np.where(sel[:, :, None, :], e, 0)
    r = np.where(sel[:, :, None, :], r, 0)
    rms2 = 0.09
    for _ in range(100):   # the weights depend on e_rms and e_rms on the weights: iterate
        w = np.where(sel, w_cosmos / ((sig ** 2).mean(axis=2) + rms2), 0.0)   # (G, S, N)
        new = 0.5 * np.sum(w[:, :, None, :] * (np.abs(r) ** 2 - 2 * sig_r ** 2)) / (2 * w.sum())
        if abs(new - rms2) < 1e-15:
            break
        rms2 = new
    s_sh = 1 - rms2 if responsivity is None else responsivity
    num = np.einsum("gsn,gsrn->s", w, e)
    den = w.sum(axis=(0, 2))
    g_hat = num / (4 * s_sh * den) if kind == "distortion" else num / (2 * den)
    out = {"e_rms2": rms2, "responsivity": s_sh if kind == "distortion" else 1.0,
           "n_galaxies": int(sel.any(axis=(1, 2)).sum())}
    for a, (gt, gh) in enumerate(((g.real, g_hat.real), (g.imag, g_hat.imag)), start=1):
        out[f"m{a}"], out[f"c{a}"] = np.polyfit(gt, gh - gt, 1)
    return out
