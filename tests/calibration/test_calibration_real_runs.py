"""fit_shear_bias on real runs of the bundled sample (native and galsim backends)."""

import numpy as np
import pytest
import xarray as xr
from extras import require

from shera_dask import calibration as cal

REAL_RUN = {
    "catalog": "bundled",
    "target": {"psf": {"kind": "kolmogorov", "fwhm": 0.8, "scale": 0.2}, "zeropoint": 30.0,
               "mag_offset": -0.03, "stamp_size": 41},
    "noise": {"kind": "none"},
    "seed": 3,
    "batch_size": 16,
}
#: R2 > 0.15 keeps ~38 of the 107 bundled galaxies for the 0.8" target (R2 > 1/3 keeps ~11)
REAL_CUTS = cal.Cuts.noiseless(r2_min=0.15)


@pytest.fixture(scope="module")
def real_runs(tmp_path_factory):
    """Noiseless runs of all 107 bundled galaxies, measured by the native and by the galsim backend."""
    require("galsim")
    from shera_dask import workflow
    from shera_dask.cluster import open_client
    from shera_dask.config import ClusterConfig, RunConfig

    tmp = tmp_path_factory.mktemp("real")
    out = {}
    with open_client(ClusterConfig(workers=2, dashboard=False), quiet=True) as client:
        for method in ("native", "galsim"):
            cfg = RunConfig.from_dict(dict(REAL_RUN, measurement={"method": method}, out=str(tmp / f"{method}.zarr")))
            workflow.run(cfg, client=client, progress=False)
            out[method] = xr.open_zarr(cfg.out).load()
    return out


def test_real_run_fit_is_the_same_with_the_galsim_backend(real_runs):
    native = cal.fit_shear_bias(real_runs["native"], cuts=REAL_CUTS, n_bootstrap=300)
    ref = cal.fit_shear_bias(real_runs["galsim"], cuts=REAL_CUTS, n_bootstrap=300)
    assert int(native["n_galaxies"]) == int(ref["n_galaxies"]) >= 30
    for a in (1, 2):
        # the backends' e_corr agree to ~1e-7 here: m to far below its statistical error
        assert abs(float(native[f"m{a}"]) - float(ref[f"m{a}"])) < 1e-3 * float(ref[f"m{a}_err"])
        assert abs(float(native[f"c{a}"]) - float(ref[f"c{a}"])) < 1e-8


def test_real_run_errors_shrink_with_galaxy_number(real_runs):
    """Random halves of the real sample: the bootstrap error grows by ~sqrt(2) (median over 60 halves).

    The sample is small and heterogeneous (a few poorly resolved galaxies dominate the scatter), so
    single halves vary by a factor ~2; the median over halves is within ~12% of sqrt(2) here.
    """
    ds = real_runs["native"]
    full = cal.fit_shear_bias(ds, cuts=REAL_CUTS, n_bootstrap=300)
    rng = np.random.default_rng(1)
    G = ds.sizes["galaxy"]
    ratios, sizes = [], []
    for _ in range(60):
        half = cal.fit_shear_bias(ds.isel(galaxy=np.sort(rng.choice(G, G // 2, replace=False))), cuts=REAL_CUTS,
                                  n_bootstrap=300)
        ratios.append([float(half[f"m{a}_err"]) / float(full[f"m{a}_err"]) for a in (1, 2)])
        sizes.append(float(full["n_galaxies"]) / float(half["n_galaxies"]))
    expected = np.sqrt(np.median(sizes))
    median = np.median(ratios, axis=0)
    assert np.all(np.abs(median / expected - 1) < 0.25), (median, expected)
