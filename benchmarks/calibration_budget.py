"""The calibration numbers the README and docs/interfaces.md quote, measured.

1. The bundled sample's default run (``shera-dask run`` defaults: 107 galaxies, Kolmogorov 0.7"/0.2",
   14 shears x 2 rotations) with 2 noise realisations, once with independent noise and once with
   ``noise: {paired: true}`` (same seed): noiseless and noisy m, c with errors, e_rms, the responsivity,
   the noise bias dm_noise with its responsivity part, the selection bias (``--selection per-shear``),
   the sigma_e scatter ratio, and the ratio of the dm_noise errors (independent / paired).  Fitted with
   the default cuts (R2 > 1/3) and with ``--r2-min 0.2`` (more of the small bundled galaxies).
2. Synthetic measurements (``shera_dask.testing.synthetic_measurements``, exactly sheared, Gaussian noise of
   known rms): the noisy m when the stored sigma_e is half the distortion's error (what stores of
   results revision < 4 held for REGAUSS/BJ/LINEAR) against the right sigma_e; the noiseless m with
   e_rms taken on the sheared estimates against the shear removed.

Run:  python benchmarks/calibration_budget.py [--out DIR] [--seed 20121] [--bootstrap 500]
Prints one JSON object per result line and a summary table.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np


def default_run(out: Path, paired: bool, seed: int):
    from shera_dask import workflow
    from shera_dask.config import load_config

    cfg = load_config(None, out=str(out), seed=seed, **{"cluster.workers": 2})
    noise = dict(cfg.noise, realizations=2, paired=paired)
    cfg = cfg.replace(noise=noise)
    workflow.run(cfg, overwrite=out.exists(), progress=False)
    return out


def fits(path: Path, bootstrap: int, r2_min=None):
    from shera_dask import calibration as cal
    from shera_dask.results import open_measurements

    ds = open_measurements(path)
    out = {}
    for noisy in (False, True):
        for selection in ("every-shear", "per-shear"):
            base = cal.Cuts.noisy() if noisy else cal.Cuts.noiseless()
            cuts = cal.Cuts.from_dict({**base.to_dict(), "all_shears": selection == "every-shear",
                                       **({"r2_min": r2_min} if r2_min is not None else {})})
            res = cal.fit_shear_bias(ds, noisy=noisy, cuts=cuts, n_bootstrap=bootstrap)
            out[("noisy" if noisy else "noiseless", selection)] = cal.shear_bias_dict(res)
    return out


def synthetic(bootstrap: int):
    from shera_dask import calibration as cal
    from shera_dask.config import default_shears
    from shera_dask.testing import synthetic_measurements

    rows = {}
    # the distortion noise sigma_d per galaxy in [0.05, 0.3] (sigma_gamma = sigma_d / 2 in [0.025, 0.15]) and
    # in [0.05, 0.84] (sigma_gamma up to 0.42, no sigma_gamma cut); the same noise both ways, stored as
    # sigma_e = sigma_d (this version) or sigma_d / 2 (GalSim's corrected_shape_err: stores before revision 4)
    for label, hi, cuts in (("sigma_gamma 0.025-0.15", 0.3, cal.Cuts.noisy()),
                            ("sigma_gamma 0.025-0.42", 0.84, cal.Cuts.noisy(sigma_gamma_max=None))):
        sigma_d = np.random.default_rng(7).uniform(0.05, hi, 3000)
        for convention, stored in (("stored sigma_e = sigma_gamma (before revision 4)", 0.5),
                                   ("stored sigma_e = sigma_d (the estimate's error)", 1.0)):
            ds = synthetic_measurements(3000, m=(0.0, 0.0), n_realizations=2, seed=3,
                                            sigma_e=stored * sigma_d, noise_scale=1.0 / stored)
            d = cal.shear_bias_dict(cal.fit_shear_bias(ds, noisy=True, cuts=cuts, n_bootstrap=bootstrap))
            rows[(label, convention)] = d
    ds = synthetic_measurements(3000, shears=np.asarray(default_shears()), m=(0.0, 0.0), seed=45)
    for erms in ("kept", "removed"):
        rows[("noiseless, 14 default shears, truth m = 0", f"e_rms with the applied shear {erms}")] = \
            cal.shear_bias_dict(cal.fit_shear_bias(ds, n_bootstrap=bootstrap, erms_shear=erms))
    return rows


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=None, help="folder for the two stores (default: a temporary one)")
    p.add_argument("--seed", type=int, default=20121)
    p.add_argument("--bootstrap", type=int, default=500)
    p.add_argument("--no-synthetic", action="store_true", help="only the two runs")
    args = p.parse_args()
    tmp = Path(args.out or tempfile.mkdtemp(prefix="shera-budget-"))
    tmp.mkdir(parents=True, exist_ok=True)

    keys = ("n_galaxies", "m1", "m1_err", "m2", "m2_err", "c1", "c1_err", "c2", "c2_err", "e_rms", "responsivity",
            "e_rms_noiseless", "responsivity_noiseless", "dm1_noise", "dm1_noise_err", "dm2_noise", "dm2_noise_err",
            "m1_responsivity", "m1_responsivity_err", "m2_responsivity", "m2_responsivity_err",
            "m1_rest", "m1_rest_err", "m2_rest", "m2_rest_err",
            "m1_selection", "m1_selection_err", "m2_selection", "m2_selection_err", "sigma_e_scatter_ratio",
            "n_bootstrap_dropped")
    results = {}
    for paired in (False, True):
        path = default_run(tmp / f"default_{'paired' if paired else 'independent'}.zarr", paired, args.seed)
        for r2 in (None, 0.2):
            for (kind, selection), d in fits(path, args.bootstrap, r2).items():
                row = {k: d.get(k) for k in keys if k in d}
                tag = dict(noise="paired" if paired else "independent", r2_min=r2 or 1 / 3, fit=kind,
                           selection=selection)
                results[tuple(tag.values())] = row
                print(json.dumps({**tag, **row}))
    print()
    for r2 in (1 / 3, 0.2):
        ind = results[("independent", r2, "noisy", "every-shear")]
        par = results[("paired", r2, "noisy", "every-shear")]
        for a in ("1", "2"):
            print(f"R2 > {r2:.3g}: dm{a}_noise independent {ind[f'dm{a}_noise']:+.4f} +- "
                  f"{ind[f'dm{a}_noise_err']:.4f}, "
                  f"paired {par[f'dm{a}_noise']:+.4f} +- {par[f'dm{a}_noise_err']:.4f}: error ratio "
                  f"{ind[f'dm{a}_noise_err'] / par[f'dm{a}_noise_err']:.1f}; its responsivity part's error "
                  f"{ind[f'm{a}_responsivity_err']:.4f} -> {par[f'm{a}_responsivity_err']:.4f}, the rest's "
                  f"{ind[f'm{a}_rest_err']:.4f} -> {par[f'm{a}_rest_err']:.4f} (ratio "
                  f"{ind[f'm{a}_rest_err'] / par[f'm{a}_rest_err']:.1f}); noisy m{a} {ind[f'm{a}']:+.4f} +- "
                  f"{ind[f'm{a}_err']:.4f} / {par[f'm{a}']:+.4f} +- {par[f'm{a}_err']:.4f} "
                  f"({ind['n_galaxies']} / {par['n_galaxies']} galaxies)")
    print()
    for (label, convention), d in ({} if args.no_synthetic else synthetic(args.bootstrap)).items():
        print(f"synthetic {label}, {convention}: m1 = {d['m1']:+.4f} +- {d['m1_err']:.4f}, "
              f"m2 = {d['m2']:+.4f} +- {d['m2_err']:.4f}, e_rms^2 = {d['e_rms'] ** 2:.5f}")


if __name__ == "__main__":
    main()
