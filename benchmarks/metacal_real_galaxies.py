"""Calibrate the metacal estimator with real galaxies: m, c of g_hat = <R>^-1 <e> per shear set.

Usage (a noiseless run of the bundled galaxies, default 0.7" target, then the estimator):

    printf 'noise: {kind: none}\\n' > noiseless.yaml
    shera-dask run noiseless.yaml --out nl.zarr
    shera-dask measure nl.zarr --estimator metacal
    python benchmarks/metacal_real_galaxies.py nl.zarr [--group metacal] [--r2-min 0.333]

Per shear set s, over the galaxies selected in it (galaxy_flag 0, measurement flag 0,
R2 > r2_min and edge/peak <= 0.01 on both members of the 0/90 pair; with
``--every-shear-set`` only galaxies selected in all shear sets), the response-calibrated
estimate is ``g_hat_s = <R>^-1 <e>`` with ``<e>``, ``<R>`` (2 x 2) the means over both
members of each pair, weighted by the catalogue weight (noiseless images: sigma_e = 0, so
the weights of E:weightfunc are w_COSMOS / e_rms^2, proportional to w_COSMOS).  Then
``g_hat - g = m g + c`` is fitted per component over the shear sets, with errors from 200
bootstrap resamplings of the galaxies.  Not a test: prints the numbers.
"""

from __future__ import annotations

import argparse

import numpy as np
import xarray as xr


def estimates(e, R, w, sel):
    """g_hat (S, 2) from e (G, S, 2 rot, 2), R (G, S, 2 rot, 2, 2), weights (G,), selection (G, S)."""
    ww = np.where(sel, w[:, None], 0.0)                         # (G, S)
    den = 2.0 * ww.sum(axis=0)
    e_mean = np.einsum("gs,gsrc->sc", ww, np.nan_to_num(e)) / den[:, None]
    r_mean = np.einsum("gs,gsrij->sij", ww, np.nan_to_num(R)) / den[:, None, None]
    return np.linalg.solve(r_mean, e_mean[..., None])[..., 0], r_mean


def fit(g, g_hat):
    """m, c per component of g_hat - g = m g + c (least squares over the shear sets)."""
    out = []
    for a in range(2):
        A = np.stack([g[:, a], np.ones(len(g))], axis=1)
        (m, c), *_ = np.linalg.lstsq(A, g_hat[:, a] - g[:, a], rcond=None)
        out.append((m, c))
    return np.array(out)   # (2, 2): [component, (m, c)]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("store")
    p.add_argument("--group", default="metacal")
    p.add_argument("--r2-min", type=float, default=1.0 / 3.0)
    p.add_argument("--every-shear-set", action="store_true")
    p.add_argument("--bootstrap", type=int, default=200)
    args = p.parse_args(argv)

    top = xr.open_zarr(args.store)
    grp = xr.open_zarr(args.store, group=f"measurements/{args.group}")
    g = np.stack([top.g1.values, top.g2.values], axis=1)
    e = np.stack([grp.e1.values, grp.e2.values], axis=-1)                       # (G, S, R, 2)
    R = np.stack([np.stack([grp.R11.values, grp.R12.values], -1),
                  np.stack([grp.R21.values, grp.R22.values], -1)], -2)          # (G, S, R, 2, 2)
    ok = (grp.flag.values == 0) & (grp.R2.values > args.r2_min) & np.isfinite(e).all(-1)
    ok &= ~(top.edge_ratio.values > 0.01)
    sel = ok.all(axis=2) & (top.galaxy_flag.values == 0)[:, None]
    if args.every_shear_set:
        sel = sel.all(axis=1, keepdims=True) & np.ones_like(sel)
    w = np.asarray(top.weight.values, float)
    g_hat, r_mean = estimates(e, R, w, sel)
    mc = fit(g, g_hat)
    rng = np.random.default_rng(1)
    boot = []
    for _ in range(args.bootstrap):
        idx = rng.integers(0, len(w), len(w))
        boot.append(fit(g, estimates(e[idx], R[idx], w[idx], sel[idx])[0]))
    err = np.std(boot, axis=0)
    print(f"{args.store} group {args.group}: {int(sel.any(axis=1).sum())} galaxies selected "
          f"({int(sel.sum())} galaxy x shear-set pairs), R2 > {args.r2_min:.3g}"
          + (", every-shear-set selection" if args.every_shear_set else ", per-shear-set selection"))
    print(f"  mean R = [[{r_mean[:, 0, 0].mean():.4f}, {r_mean[:, 0, 1].mean():.2e}], "
          f"[{r_mean[:, 1, 0].mean():.2e}, {r_mean[:, 1, 1].mean():.4f}]]")
    for a in range(2):
        print(f"  m{a + 1} = {mc[a, 0]:+.2e} +- {err[a, 0]:.1e}   c{a + 1} = {mc[a, 1]:+.2e} +- {err[a, 1]:.1e}")
    resid = g_hat - g - (mc[:, 0] * g + mc[:, 1])
    print(f"  largest residual of the linear fit: {np.abs(resid).max():.2e}")


if __name__ == "__main__":
    main()
