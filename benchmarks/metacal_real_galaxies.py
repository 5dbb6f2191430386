"""Calibrate the metacal estimator with real galaxies through `shera-dask fit --estimator metacal`.

Usage:

    python benchmarks/metacal_real_galaxies.py OUT_DIR [--shear-scale 0.2] [--realizations 40] [--paired]

1. ``shera-dask run`` of the bundled galaxies without noise (the default 0.7"/0.2" Kolmogorov target,
   41 x 41 stamps, the 14 default shears |g| <= 0.05), then ``shera-dask measure STORE --estimator
   metacal``; ``fit --estimator metacal --json`` and ``fit --json`` (REGAUSS, the run's first estimator)
   at R2 > 1/3 (the default) and R2 > 0; from the stored per-shear-set estimates (group
   ``calibration/metacal/noiseless``), the fit ``g_hat - g = m0 g + c + k |g|^2 g`` per component: m at
   g -> 0 and the cubic response k of ``e / R(g)``.
2. ``--shear-scale S``: the same with the shears times S (what the estimator's own O(g^2) response does).
3. ``--realizations N``: a run with the default noise (white, variance 0.52: median S/N ~ 50 of the galaxies
   the metacal R2 > 1/3 cut keeps) and N realisations, metacal measured in the run (fixnoise on, images not
   kept), ``fit --noisy --estimator metacal --json``: the noisy m beside the noiseless m of the same
   galaxies (the noise bias ``dm_noise``, paired bootstrap).  ``--paired``: ``noise: {paired: true}``.

Existing stores in OUT_DIR are reused (a run is resumed, a measurement group kept).  Not a test: prints
the numbers (the docs quote them, with the machine and date).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import pathlib
import time

import numpy as np

from shera_dask.cli import main as cli
from shera_dask.config import default_shears


def _cli_json(*argv) -> dict:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = cli(list(argv))
    if code != 0:
        raise SystemExit(f"shera-dask {' '.join(argv)} exited {code}")
    return json.loads(buf.getvalue())


def _run(path: pathlib.Path, config: dict, workers: int) -> None:
    import yaml

    cfg = path.with_suffix(".yaml")
    cfg.write_text(yaml.safe_dump({**config, "cluster": {"kind": "local", "workers": workers, "dashboard": False}}))
    argv = ["run", str(cfg), "--out", str(path)] + (["--resume"] if path.exists() else [])
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        code = cli(argv)
    if code != 0:
        raise SystemExit(f"shera-dask {' '.join(argv)} exited {code}")
    print(f"  {path.name}: run in {time.perf_counter() - t0:.0f} s")


def _measure_metacal(path: pathlib.Path, workers: int) -> None:
    if (path / "measurements" / "metacal" / "zarr.json").is_file():
        return
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        code = cli(["measure", str(path), "--estimator", "metacal", "--workers", str(workers), "--quiet"])
    if code != 0:
        raise SystemExit(f"shera-dask measure {path} exited {code}")
    print(f"  {path.name}: measure --estimator metacal in {time.perf_counter() - t0:.0f} s")


def _row(label: str, d: dict) -> str:
    def pm(k):
        return f"{d[k]:+.2e} +- {d[k + '_err']:.1e}" if d.get(k) is not None else "null"

    c = max(abs(d["c1"]), abs(d["c2"]))
    extra = f"  R = [[{d['R11']:.4f}, {d['R12']:+.4f}], [{d['R21']:+.4f}, {d['R22']:.4f}]]" if "R11" in d else \
        f"  S_sh = {d['responsivity']:.4f}"
    return f"  {label:34s} {d['n_galaxies']:4d}  m1 {pm('m1')}  m2 {pm('m2')}  max|c| {c:.1e}{extra}"


def cubic_fit(path: pathlib.Path) -> str:
    """m0, k of ``g_hat - g = m0 g + c + k |g|^2 g`` per component from the stored metacal fit."""
    import xarray as xr

    r = xr.open_zarr(str(path), group="calibration/metacal/noiseless")
    gh, g = r["gamma_hat"].values, r["gamma"].values
    g2 = (g ** 2).sum(axis=1)
    out = []
    for a in (0, 1):
        design = np.stack([g[:, a], np.ones(len(g)), g[:, a] * g2], 1)
        m0, _, k = np.linalg.lstsq(design, gh[:, a] - g[:, a], rcond=None)[0]
        out.append(f"m{a + 1}(g->0) {m0:+.2e}, k{a + 1} {k:+.3f}")
    return "; ".join(out)


def noiseless(out: pathlib.Path, scale: float, workers: int) -> None:
    name = "noiseless.zarr" if scale == 1 else f"noiseless_shears_x{scale:g}.zarr"
    path = out / name
    config = {"noise": {"kind": "none"}}
    if scale != 1:
        config["shears"] = (np.asarray(default_shears()) * scale).tolist()
    _run(path, config, workers)
    _measure_metacal(path, workers)
    print(f"{path}: bundled galaxies, no noise, shears x {scale:g} (fit --json, 500 bootstrap resamples)")
    for r2 in (None, 0.0):
        cut = [] if r2 is None else ["--r2-min", str(r2)]
        label = "R2 > 1/3" if r2 is None else f"R2 > {r2:g}"
        print(_row(f"metacal, {label}", _cli_json("fit", str(path), "--estimator", "metacal", "--json", *cut)))
        print("  " + " " * 34 + "  with a k |g|^2 g term: " + cubic_fit(path))
        print(_row(f"REGAUSS, {label}", _cli_json("fit", str(path), "--json", "--no-save", *cut)))


def noisy(out: pathlib.Path, realizations: int, paired: bool, workers: int) -> None:
    path = out / f"noisy_{realizations}{'_paired' if paired else ''}.zarr"
    noise = {"kind": "white", "variance": 0.52, "realizations": realizations, **({"paired": True} if paired else {})}
    _run(path, {"noise": noise, "measurement": {"estimators": ["metacal"]}, "store": {"images": "none"}}, workers)
    print(f"{path}: default noise (variance 0.52), {realizations} realisations{', paired' if paired else ''}, "
          "fixnoise (fit --noisy --estimator metacal --json)")
    for r2 in (None, 0.0):
        cut = [] if r2 is None else ["--r2-min", str(r2)]
        d = _cli_json("fit", str(path), "--estimator", "metacal", "--noisy", "--json", "--no-save", *cut)
        label = "R2 > 1/3" if r2 is None else f"R2 > {r2:g}"
        print(_row(f"metacal noisy, {label}", d))
        print("  " + " " * 34 + "  noiseless m of the same images: " + ", ".join(
            f"m{a} {d[f'm{a}_noiseless']:+.2e} +- {d[f'm{a}_noiseless_err']:.1e}" for a in (1, 2)))
        print("  " + " " * 34 + "  dm_noise: " + ", ".join(
            f"dm{a} {d[f'dm{a}_noise']:+.2e} +- {d[f'dm{a}_noise_err']:.1e}" for a in (1, 2))
              + f"; from <R>: {d['m1_responsivity']:+.1e} +- {d['m1_responsivity_err']:.1e}, "
              f"{d['m2_responsivity']:+.1e} +- {d['m2_responsivity_err']:.1e}; "
              f"(R11 + R22)/2 noisy {d['responsivity']:.4f}, noiseless {d['responsivity_noiseless']:.4f}; "
              f"sigma_e scatter ratio {d['sigma_e_scatter_ratio']:.3f}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", help="folder for the stores (reused when present)")
    p.add_argument("--shear-scale", type=float, default=None, help="also a run with the shears times this")
    p.add_argument("--realizations", type=int, default=0, help="also a noisy run with this many realisations")
    p.add_argument("--paired", action="store_true", help="the noisy run with noise: {paired: true}")
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    noiseless(out, 1.0, args.workers)
    if args.shear_scale:
        noiseless(out, args.shear_scale, args.workers)
    if args.realizations:
        noisy(out, args.realizations, args.paired, args.workers)


if __name__ == "__main__":
    main()
